"""Real spherical harmonics colours up to degree 4 (the 3DGS / gsplat basis)."""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from splatkit import _checks

#: the highest SH degree gsplat 1.5.3 evaluates
MAX_DEGREE = 4

_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
       -0.4570457994644658, 1.445305721320277, -0.5900435899266435)
# degree 4, m = -4..4: the real SH with the Condon-Shortley phase, as gsplat's CUDA evaluates them
_C4 = (2.5033429417967046, -1.7701307697799304, 0.9461746957575601, -0.6690465435572892, 0.1057855469152043,
       -0.6690465435572892, 0.47308734787878, -1.7701307697799304, 0.6258357354491761)


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """Basis values [..., (degree+1)^2] at unit directions [..., 3]."""
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, _C0)]
    if degree >= 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [_C2[0] * x * y, _C2[1] * y * z, _C2[2] * (2 * zz - xx - yy), _C2[3] * x * z, _C2[4] * (xx - yy)]
    if degree >= 3:
        out += [
            _C3[0] * y * (3 * xx - yy), _C3[1] * x * y * z, _C3[2] * y * (4 * zz - xx - yy),
            _C3[3] * z * (2 * zz - 3 * xx - 3 * yy), _C3[4] * x * (4 * zz - xx - yy),
            _C3[5] * z * (xx - yy), _C3[6] * x * (xx - 3 * yy),
        ]
    if degree >= 4:
        out += [
            _C4[0] * x * y * (xx - yy), _C4[1] * y * z * (3 * xx - yy), _C4[2] * x * y * (7 * zz - 1),
            _C4[3] * y * z * (7 * zz - 3), _C4[4] * (35 * zz * zz - 30 * zz + 3), _C4[5] * x * z * (7 * zz - 3),
            _C4[6] * (xx - yy) * (7 * zz - 1), _C4[7] * x * z * (xx - 3 * yy),
            _C4[8] * (xx * (xx - 3 * yy) - yy * (3 * xx - yy)),
        ]
    return torch.stack(out, dim=-1)


def spherical_harmonics(degrees_to_use: int, dirs: Tensor, coeffs: Tensor, masks: Optional[Tensor] = None) -> Tensor:
    """Evaluates SH colours (gsplat 1.5.3 ``spherical_harmonics``).

    Args:
        degrees_to_use: 0..4; only the first (degree+1)^2 coefficients are used.
        dirs: [..., 3] view directions (normalised inside).
        coeffs: [..., K, 3] coefficients, K >= (degree+1)^2.
        masks: optional bool [...]; masked-out entries give 0.

    Returns:
        [..., 3] colours (without the +0.5 offset that ``rasterization`` adds).
    """
    if isinstance(degrees_to_use, bool) or not isinstance(degrees_to_use, int) or not 0 <= degrees_to_use <= MAX_DEGREE:
        raise ValueError(f"degrees_to_use: expected an integer in 0..{MAX_DEGREE}, got {degrees_to_use!r}")
    _checks.tensor("dirs", dirs, (..., 3))
    _checks.tensor("coeffs", coeffs, tuple(dirs.shape[:-1]) + (None, 3))
    k = (degrees_to_use + 1) ** 2
    if coeffs.shape[-2] < k:
        raise ValueError(f"coeffs: degree {degrees_to_use} needs at least {k} coefficients, got {coeffs.shape[-2]}")
    basis = sh_basis(degrees_to_use, F.normalize(dirs, dim=-1))
    colors = (basis[..., None] * coeffs[..., :k, :]).sum(dim=-2)
    if masks is not None:
        colors = colors * masks[..., None].to(colors.dtype)
    return colors
