"""Input validation: every public entry point raises ``ValueError`` naming the bad argument."""

from __future__ import annotations

import math
import operator
from typing import Any, Optional, Sequence

import torch
from torch import Tensor


def tensor(
    name: str,
    t: Any,
    shape: Sequence[Any],
    dtype: Optional[torch.dtype] = torch.float32,
    finite: bool = True,
) -> None:
    """Checks type, rank, fixed sizes (ints; None = any; a leading ``...`` = any batch) and dtype."""
    # fast path (this runs for every input of every call): a plain tensor that matches exactly
    if t.__class__ is torch.Tensor and (dtype is None or t.dtype is dtype) and not (finite and t.is_floating_point()):
        ts = t.shape
        if len(ts) == len(shape):
            for s, d in zip(shape, ts):
                if s is not None and s != d:
                    break
            else:
                return
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    shape = list(shape)
    batch = shape and shape[0] is Ellipsis
    if batch:
        shape = shape[1:]
        ok = t.dim() >= len(shape)
    else:
        ok = t.dim() == len(shape)
    if ok:
        tail = t.shape[t.dim() - len(shape):]
        ok = all(s is None or s == d for s, d in zip(shape, tail))
    if not ok:
        want = ", ".join("..." if s is Ellipsis else ("*" if s is None else str(s)) for s in ([...] if batch else []) + shape)
        raise ValueError(f"{name}: expected shape [{want}], got {list(t.shape)}")
    if dtype is not None and t.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {t.dtype}")
    if finite and t.is_floating_point() and t.numel() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains NaN or infinite values")


def same_device(**tensors: Optional[Tensor]) -> torch.device:
    """All given tensors are on one device (CPU or CUDA); returns it."""
    devs = {k: v.device for k, v in tensors.items() if v is not None}
    first = next(iter(devs.values()))
    for k, d in devs.items():
        if d != first:
            names = ", ".join(f"{n}={dd}" for n, dd in devs.items())
            raise ValueError(f"{k}: expected all inputs on one device, got {names}")
    if first.type not in ("cpu", "cuda"):
        raise ValueError(f"{next(iter(devs))}: expected a CPU or CUDA tensor, got device {first}")
    return first


def integer(name: str, v: Any, lo: int = 1, hi: Optional[int] = None) -> int:
    """``v`` as a Python int (numpy and torch integers too, never bools or floats) in [lo, hi]."""
    try:
        iv = operator.index(v) if not isinstance(v, bool) else None
    except TypeError:
        iv = None
    if iv is None or iv < lo or (hi is not None and iv > hi):
        want = f"in {lo}..{hi}" if hi is not None else f">= {lo}"
        raise ValueError(f"{name}: expected an integer {want}, got {v!r}")
    return iv


def number(name: str, v: Any, lo: float = -math.inf, allow_inf: bool = False) -> float:
    """``v`` as a Python float, not NaN, >= ``lo``, and finite unless ``allow_inf``."""
    try:
        fv = float(v) if not isinstance(v, (bool, str, bytes)) else None
    except (TypeError, ValueError):
        fv = None
    if fv is None or math.isnan(fv) or fv < lo or (math.isinf(fv) and not allow_inf):
        want = "a finite number" if not allow_inf else "a number"
        raise ValueError(f"{name}: expected {want}{f' >= {lo}' if lo > -math.inf else ''}, got {v!r}")
    return fv


def image_size(width: Any, height: Any) -> tuple[int, int]:
    """(width, height) as Python ints >= 1."""
    return integer("width", width), integer("height", height)


#: the kernels index flat arrays with 32-bit integers
INT32_MAX = 2**31 - 1


def int32_extent(name: str, what: str, count: int) -> None:
    """Refuses a flat buffer of ``count`` elements the kernels' int32 indices cannot reach."""
    if count > INT32_MAX:
        raise ValueError(f"{name}: {what} = {count} values exceed the kernels' int32 indexing (2^31 - 1); "
                         "render fewer images, pixels or channels per call")


def planes(near_plane: Any, far_plane: Any, radius_clip: Any, eps2d: Any) -> tuple[float, float, float, float]:
    """The projection's scalar settings as floats: near < far, radius_clip and eps2d >= 0."""
    near = number("near_plane", near_plane)
    far = number("far_plane", far_plane, allow_inf=True)
    if not far > near:
        raise ValueError(f"far_plane: expected a value above near_plane ({near}), got {far_plane!r}")
    return near, far, number("radius_clip", radius_clip, lo=0.0), number("eps2d", eps2d, lo=0.0)


#: the camera models the projection kernels take, by their code there
CAMERA_MODELS = ("pinhole", "ortho", "fisheye")


def camera_model(value: Any) -> int:
    """The kernels' code of ``camera_model`` (its index in :data:`CAMERA_MODELS`)."""
    if value not in CAMERA_MODELS:
        raise ValueError(f"camera_model: expected one of {CAMERA_MODELS}, got {value!r}")
    return CAMERA_MODELS.index(value)


def projection_inputs(means, covars, quats, scales, opacities, viewmats, Ks, covar_shape=(6,),
                      finite: bool = True) -> tuple:
    """gsplat's batched projection inputs: means [..., N, 3], the rest with the same leading dims
    (covars [..., N, *covar_shape], viewmats [..., C, 4, 4]). Returns (batch dims, C, N)."""
    tensor("means", means, (..., None, 3), finite=finite)
    lead, n = tuple(means.shape[:-2]), means.shape[-2]
    if covars is not None:
        tensor("covars", covars, lead + (n, *covar_shape), finite=finite)
    else:
        if quats is None or scales is None:
            raise ValueError("quats, scales: both are required when covars is None")
        tensor("quats", quats, lead + (n, 4), finite=finite)
        tensor("scales", scales, lead + (n, 3), finite=finite)
    if opacities is not None:
        tensor("opacities", opacities, lead + (n,), finite=finite)
    tensor("viewmats", viewmats, lead + (None, 4, 4), finite=finite)
    c = viewmats.shape[-3]
    tensor("Ks", Ks, lead + (c, 3, 3), finite=finite)
    same_device(means=means, covars=covars, quats=quats, scales=scales, opacities=opacities, viewmats=viewmats, Ks=Ks)
    return lead, c, n
