"""Gaussian-splat PLY files in the standard 3DGS layout (the Inria reference code, SuperSplat, gsplat).

One ``vertex`` element of little-endian float32 properties, in this order::

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  f_rest_0 .. f_rest_{3(K-1)-1}  opacity  scale_0..2  rot_0..3

with the values in the raw (pre-activation) parameterisation a trainer optimises: ``opacity`` is a
logit, ``scale_*`` are natural logs of the standard deviations [m], ``rot_*`` is an (unnormalised)
quaternion w, x, y, z, and ``f_dc``/``f_rest`` are SH coefficients (``f_rest`` channel-major: all K-1
red coefficients, then green, then blue). ``nx ny nz`` are zeros (the reference code writes them so).

``plyfile`` (``pip install "splatkit[train]"``) is imported only by these functions.
"""

from __future__ import annotations

import io
import math
import os
from typing import Literal

import numpy as np
import torch
from torch import Tensor

__all__ = ["export_splats", "load_ply", "ply_property_names"]


def _plyfile():
    try:
        import plyfile
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError('splatkit.ply needs the plyfile package: pip install "splatkit[train]"') from e
    return plyfile


def ply_property_names(num_rest: int) -> list[str]:
    """The vertex property names, in file order, for ``num_rest`` = K-1 higher-order SH bases."""
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * num_rest)]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    return names


def _check_float(name: str, t, shape: tuple) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if not t.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {t.dtype}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = ", ".join("*" if s is None else str(s) for s in shape)
        raise ValueError(f"{name}: expected shape [{want}], got {list(t.shape)}")


def export_splats(
    means: Tensor,
    scales: Tensor,
    quats: Tensor,
    opacities: Tensor,
    sh0: Tensor,
    shN: Tensor,
    format: Literal["ply"] = "ply",
    save_to: str | os.PathLike | None = None,
) -> bytes:
    """Gaussians as a binary little-endian 3DGS PLY file (gsplat 1.5.3's ``export_splats``).

    All inputs are raw trainer parameters, any device, any float dtype (written as float32).
    Gaussians with a NaN or infinite value in any input are left out, as gsplat does.

    Args:
        means: [N, 3] centres [m].
        scales: [N, 3] log standard deviations.
        quats: [N, 4] quaternions wxyz (not necessarily unit).
        opacities: [N] opacity logits.
        sh0: [N, 1, 3] degree-0 SH coefficients.
        shN: [N, K-1, 3] higher-order SH coefficients (K-1 = 0, 3, 8 or 15; 0 for degree 0).
        format: only ``"ply"``; gsplat's ``"splat"`` and ``"ply_compressed"`` raise ``ValueError``.
        save_to: also write the bytes to this file.

    Returns:
        The file's bytes.
    """
    if format != "ply":
        raise ValueError(f"format: splatkit writes only 'ply' (gsplat's 'splat' and 'ply_compressed' "
                         f"are not implemented), got {format!r}")
    _check_float("means", means, (None, 3))
    N = means.shape[0]
    _check_float("scales", scales, (N, 3))
    _check_float("quats", quats, (N, 4))
    _check_float("opacities", opacities, (N,))
    _check_float("sh0", sh0, (N, 1, 3))
    _check_float("shN", shN, (N, None, 3))
    R = shN.shape[1]
    if int(math.isqrt(R + 1)) ** 2 != R + 1:
        raise ValueError(f"shN: expected K-1 bases with K a perfect square (0, 3, 8, 15, ...), got {R}")
    cols = [
        means,
        torch.zeros_like(means),  # nx ny nz
        sh0.reshape(N, 3),
        shN.transpose(1, 2).reshape(N, 3 * R),  # channel-major, as the reference code
        opacities.reshape(N, 1),
        scales,
        quats,
    ]
    data = torch.cat([c.detach().to(device="cpu", dtype=torch.float32) for c in cols], dim=1)
    data = data[torch.isfinite(data).all(dim=1)]
    names = ply_property_names(R)
    rec = np.empty(data.shape[0], dtype=[(n, "<f4") for n in names])
    rec_view = rec.view("<f4").reshape(data.shape[0], len(names))
    rec_view[...] = data.numpy()
    plyfile = _plyfile()
    ply = plyfile.PlyData([plyfile.PlyElement.describe(rec, "vertex")], text=False, byte_order="<")
    buf = io.BytesIO()
    ply.write(buf)
    out = buf.getvalue()
    if save_to is not None:
        with open(save_to, "wb") as f:
            f.write(out)
    return out


def load_ply(path: str | os.PathLike, device: torch.device | str = "cpu") -> dict[str, Tensor]:
    """Read a 3DGS PLY file (as :func:`export_splats`, the Inria code or gsplat write it).

    Properties are found by name, so files without normals (gsplat's) or with extra properties
    read as well; ASCII and big-endian files too. Values are cast to float32.

    Args:
        path: the ``.ply`` file.
        device: where the returned tensors live.

    Returns:
        ``means`` [N, 3], ``scales`` [N, 3] (log), ``quats`` [N, 4] (wxyz, as stored), ``opacities``
        [N] (logit), ``sh0`` [N, 1, 3], ``shN`` [N, K-1, 3]: the raw parameters a trainer keeps.

    Raises:
        ValueError: naming the file, if it has no ``vertex`` element or lacks a required property, or
            if its ``f_rest_*`` count is not 3(K-1) for a square K.
    """
    plyfile = _plyfile()
    try:
        ply = plyfile.PlyData.read(str(path))
    except plyfile.PlyParseError as e:
        raise ValueError(f"path: {path} is not a valid PLY file ({e})") from None
    names = [e.name for e in ply.elements]
    if "vertex" not in names:
        raise ValueError(f"path: {path} has no 'vertex' element (elements: {names})")
    v = ply["vertex"]
    props = [p.name for p in v.properties]
    required = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", *(f"scale_{i}" for i in range(3)),
                *(f"rot_{i}" for i in range(4))]
    missing = [p for p in required if p not in props]
    if missing:
        raise ValueError(f"path: {path} is not a 3DGS PLY file: vertex lacks properties {missing}")
    rest = sorted((p for p in props if p.startswith("f_rest_")), key=lambda p: int(p[len("f_rest_"):]))
    if rest != [f"f_rest_{i}" for i in range(len(rest))] or len(rest) % 3:
        raise ValueError(f"path: {path}: expected f_rest_0..f_rest_(3(K-1)-1), got {len(rest)} f_rest properties")
    R = len(rest) // 3
    if int(math.isqrt(R + 1)) ** 2 != R + 1:
        raise ValueError(f"path: {path}: {len(rest)} f_rest properties is not 3(K-1) for a square K")
    N = v.count

    def cols(keys: list[str]) -> Tensor:
        if not keys:
            return torch.zeros(N, 0)
        a = np.stack([np.asarray(v[k], dtype=np.float32) for k in keys], axis=1)
        return torch.from_numpy(np.ascontiguousarray(a.astype(np.float32, copy=False)))

    out = {
        "means": cols(["x", "y", "z"]),
        "scales": cols([f"scale_{i}" for i in range(3)]),
        "quats": cols([f"rot_{i}" for i in range(4)]),
        "opacities": cols(["opacity"]).reshape(N),
        "sh0": cols(["f_dc_0", "f_dc_1", "f_dc_2"]).reshape(N, 1, 3),
        "shN": cols(rest).reshape(N, 3, R).transpose(1, 2).contiguous(),
    }
    return {k: t.to(device) for k, t in out.items()}
