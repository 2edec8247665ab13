"""gsplat 1.5.3's unscented-transform projection (``fully_fused_projection_with_ut``) with lens
distortion: OpenCV pinhole (rational radial k1..k6, tangential p1 p2, thin prism s1..s4) and OpenCV
fisheye (k1..k4), global shutter. Not differentiable to any input, as gsplat's.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Literal, Optional

import torch
import warp as wp
from torch import Tensor

from splatkit import _checks, _ops
from splatkit._host_read import check_finite
from splatkit._warp import dummy, launch_scope, launch_split
from splatkit.cameras import RollingShutterType
from splatkit.kernels import projection_ut as K
from splatkit.projection import _projection_buffers

#: camera models of the UT projection, by their kernel code (as splatkit._checks.CAMERA_MODELS)
_UT_CAMERAS = {"pinhole": 0, "fisheye": 2, "ftheta": 3}
#: radial coefficients per camera, by camera model (gsplat's kernel reads this many)
_RADIAL = {"pinhole": 6, "fisheye": 4}


@dataclass(frozen=True)
class UnscentedTransformParameters:
    """gsplat's sigma-point settings (same fields and defaults as ``gsplat.cuda._wrapper``'s).

    alpha, beta, kappa: the scaled UT's spread (lambda = alpha^2 (3 + kappa) - 3), prior
    knowledge and secondary scaling. in_image_margin_factor: a sigma point counts as valid inside
    the image grown by this fraction of its size on every side. require_all_sigma_points_valid:
    True culls a Gaussian with any invalid sigma point; False keeps it while one is valid.
    """

    alpha: float = 0.1
    beta: float = 2.0
    kappa: float = 0.0
    in_image_margin_factor: float = 0.1
    require_all_sigma_points_valid: bool = True


class FThetaPolynomialType(enum.Enum):
    """Which of the ftheta camera's two polynomials is the calibrated one (gsplat's enum); the
    other serves as the starting guess of its Newton inversion."""

    PIXELDIST_TO_ANGLE = 0
    ANGLE_TO_PIXELDIST = 1


@dataclass(frozen=True)
class FThetaCameraDistortionParameters:
    """gsplat's ftheta camera (same fields): pixel distance delta from the principal point and
    angle theta off the axis related by the degree-5 polynomials ``pixeldist_to_angle_poly``
    (theta(delta)) and ``angle_to_pixeldist_poly`` (delta(theta)), constant term first;
    ``reference_poly`` names the calibrated one. Angles beyond ``max_angle`` (radians) are
    clamped to it (as gsplat's code does; its comment says invalid too, its check cannot fire). ``linear_cde`` (c, d, e): the affine [c d; e 1] applied to the distorted
    offsets. The principal point is Ks' (cx, cy) + 0.5: ftheta's pixel origin is the first
    pixel's centre. One set for all cameras, as in gsplat."""

    reference_poly: FThetaPolynomialType
    pixeldist_to_angle_poly: tuple
    angle_to_pixeldist_poly: tuple
    max_angle: float
    linear_cde: tuple


def ftheta_table(ftheta_coeffs: Any, device: torch.device) -> Tensor:
    """The kernels' 17 floats of splatkit's or gsplat's ftheta parameters (kernels.projection_ut's
    FT_* layout), validated."""
    try:
        ref = ftheta_coeffs.reference_poly
        p2a, a2p = ftheta_coeffs.pixeldist_to_angle_poly, ftheta_coeffs.angle_to_pixeldist_poly
        max_angle, cde = ftheta_coeffs.max_angle, ftheta_coeffs.linear_cde
    except AttributeError:
        raise ValueError("ftheta_coeffs: expected an FThetaCameraDistortionParameters (reference_poly, "
                         "pixeldist_to_angle_poly, angle_to_pixeldist_poly, max_angle, linear_cde), got "
                         f"{type(ftheta_coeffs).__name__}") from None
    name = getattr(ref, "name", None)
    if name not in FThetaPolynomialType.__members__:
        raise ValueError(f"ftheta_coeffs.reference_poly: expected an FThetaPolynomialType, got {ref!r}")
    values = []
    for field, v, n in (("pixeldist_to_angle_poly", p2a, 6), ("angle_to_pixeldist_poly", a2p, 6),
                        ("max_angle", [max_angle], 1), ("linear_cde", cde, 3)):
        try:
            v = [float(x) for x in v]
        except (TypeError, ValueError):
            raise ValueError(f"ftheta_coeffs.{field}: expected {n} numbers, got {v!r}") from None
        if len(v) != n or not all(math.isfinite(x) for x in v):
            raise ValueError(f"ftheta_coeffs.{field}: expected {n} finite numbers, got {v!r}")
        values += v
    c, d, e = values[-3:]
    if c - e * d == 0.0:
        raise ValueError(f"ftheta_coeffs.linear_cde: the affine [c d; e 1] must be invertible, got {tuple(cde)!r}")
    return torch.tensor([float(FThetaPolynomialType[name].value)] + values, dtype=torch.float32, device=device)


def _ut_settings(ut_params: Any) -> tuple[float, float, float, float, bool]:
    """(alpha, beta, kappa, margin, require_all) of splatkit's or gsplat's parameters object."""
    try:
        alpha, beta, kappa = ut_params.alpha, ut_params.beta, ut_params.kappa
        margin, require_all = ut_params.in_image_margin_factor, ut_params.require_all_sigma_points_valid
    except AttributeError:
        raise ValueError("ut_params: expected an UnscentedTransformParameters (alpha, beta, kappa, "
                         f"in_image_margin_factor, require_all_sigma_points_valid), got {type(ut_params).__name__}") from None
    alpha = _checks.number("ut_params.alpha", alpha)
    beta = _checks.number("ut_params.beta", beta)
    kappa = _checks.number("ut_params.kappa", kappa)
    margin = _checks.number("ut_params.in_image_margin_factor", margin)
    if not alpha * alpha * (3.0 + kappa) > 0.0:  # 3 + lambda, under a square root and divided by
        raise ValueError(f"ut_params: expected alpha^2 (3 + kappa) > 0, got alpha={alpha!r}, kappa={kappa!r}")
    if not isinstance(require_all, (bool, int)):
        raise ValueError(f"ut_params.require_all_sigma_points_valid: expected a bool, got {require_all!r}")
    return alpha, beta, kappa, margin, bool(require_all)


def shutter_code(rolling_shutter: Any) -> int:
    """The kernels' code of a rolling-shutter type (splatkit's or gsplat's enum, by name)."""
    name = getattr(rolling_shutter, "name", None)
    if name not in RollingShutterType.__members__:
        raise ValueError(f"rolling_shutter: expected a RollingShutterType ({', '.join(RollingShutterType.__members__)}), "
                         f"got {rolling_shutter!r}")
    return RollingShutterType[name].value


def check_shutter_axis(rolling_shutter: Any, width: int, height: int) -> None:
    """A rolling shutter reads its rows (columns) over the frame: it needs two of them."""
    name = getattr(rolling_shutter, "name", "")
    if name in ("ROLLING_TOP_TO_BOTTOM", "ROLLING_BOTTOM_TO_TOP") and height < 2:
        raise ValueError(f"height: a rolling shutter reading rows ({name}) needs at least 2, got {height}")
    if name in ("ROLLING_LEFT_TO_RIGHT", "ROLLING_RIGHT_TO_LEFT") and width < 2:
        raise ValueError(f"width: a rolling shutter reading columns ({name}) needs at least 2, got {width}")


def check_ut_options(camera_model: Any, lead: tuple, C: int, radial_coeffs: Any, tangential_coeffs: Any,
                     thin_prism_coeffs: Any, ftheta_coeffs: Any, rolling_shutter: Any, viewmats_rs: Any,
                     finite: bool = True) -> int:
    """Validates the UT projection's camera model and distortion for batch dims ``lead`` and C
    cameras; returns the camera's kernel code."""
    if shutter_code(rolling_shutter) == RollingShutterType.GLOBAL.value:
        if viewmats_rs is not None:
            raise ValueError("viewmats_rs: only for a rolling shutter (pass None with RollingShutterType.GLOBAL)")
    elif viewmats_rs is None:
        raise ValueError(f"viewmats_rs: a rolling shutter ({rolling_shutter!r}) needs the end-of-frame viewmats")
    else:
        _checks.tensor("viewmats_rs", viewmats_rs, lead + (C, 4, 4), finite=False)
    if camera_model not in _UT_CAMERAS:
        raise ValueError(f"camera_model: the UT projection supports {tuple(_UT_CAMERAS)}, got {camera_model!r}")
    if camera_model == "ftheta":
        if ftheta_coeffs is None:
            raise ValueError("ftheta_coeffs: the ftheta camera needs its FThetaCameraDistortionParameters")
        ftheta_table(ftheta_coeffs, torch.device("cpu"))  # (validates)
        for name, value in (("radial_coeffs", radial_coeffs), ("tangential_coeffs", tangential_coeffs),
                            ("thin_prism_coeffs", thin_prism_coeffs)):
            if value is not None:
                raise ValueError(f"{name}: not used by the ftheta camera model (pass None)")
    elif ftheta_coeffs is not None:
        raise ValueError(f"ftheta_coeffs: only for camera_model='ftheta' (got {camera_model!r}; pass None)")
    if radial_coeffs is not None:
        _checks.tensor("radial_coeffs", radial_coeffs, lead + (C, _RADIAL[camera_model]), finite=False)
    if camera_model == "fisheye":
        for name, value in (("tangential_coeffs", tangential_coeffs), ("thin_prism_coeffs", thin_prism_coeffs)):
            if value is not None:
                raise ValueError(f"{name}: not used by the fisheye camera model (pass None)")
    if tangential_coeffs is not None:
        _checks.tensor("tangential_coeffs", tangential_coeffs, lead + (C, 2), finite=False)
    if thin_prism_coeffs is not None:
        _checks.tensor("thin_prism_coeffs", thin_prism_coeffs, lead + (C, 4), finite=False)
    if finite:  # one host read for all of them
        check_finite({"viewmats_rs": viewmats_rs, "radial_coeffs": radial_coeffs,
                      "tangential_coeffs": tangential_coeffs, "thin_prism_coeffs": thin_prism_coeffs})
    return _UT_CAMERAS[camera_model]


def _ut_impl(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Optional[Tensor], viewmats: Tensor,
    viewmats_rs: Optional[Tensor], rs_type: int, Ks: Tensor,
    radial_coeffs: Optional[Tensor], tangential_coeffs: Optional[Tensor], thin_prism_coeffs: Optional[Tensor],
    ftheta: Optional[Tensor], width: int, height: int, eps2d: float, near_plane: float, far_plane: float, radius_clip: float,
    calc_compensations: bool, camera: int, alpha: float, beta: float, kappa: float, margin: float,
    require_all: bool, tile_size: int, tile_width: int, tile_height: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """radii, means2d, depths, conics, compensations ([0] unless asked), and with ``tile_size`` > 0
    the tiles each entry touches and its visibility ([0] else), each [..., C, N, *]; inputs
    validated and contiguous."""
    lead, C, N = means.shape[:-2], viewmats.shape[-3], means.shape[-2]
    out = _projection_buffers(lead, C, N, calc_compensations, tile_size, means)
    radii, means2d, depths, conics, comps, tiles, vis = out
    if radii.numel():
        with launch_scope(means) as dev:
            launch_split(
                K.projection_ut_kernel, radii.numel() // 2,
                [means, quats, scales, opacities if opacities is not None else dummy(float, dev), viewmats,
                 viewmats_rs if viewmats_rs is not None else dummy(wp.mat44, dev), rs_type, Ks,
                 radial_coeffs if radial_coeffs is not None else dummy(float, dev, 2),
                 tangential_coeffs if tangential_coeffs is not None else dummy(wp.vec2, dev),
                 thin_prism_coeffs if thin_prism_coeffs is not None else dummy(wp.vec4, dev),
                 ftheta if ftheta is not None else dummy(float, dev), N, C, width, height, eps2d, near_plane, far_plane, radius_clip, int(opacities is not None),
                 int(calc_compensations), camera, int(radial_coeffs is not None), int(tangential_coeffs is not None),
                 int(thin_prism_coeffs is not None), alpha, beta, kappa, margin, int(require_all), max(tile_size, 0),
                 tile_width, tile_height],
                [radii, means2d, depths, conics, comps if comps.numel() else dummy(float, dev),
                 tiles if tiles.numel() else dummy(wp.int32, dev), vis if vis.numel() else dummy(wp.int32, dev)], dev,
            )
    return out


def _ut_fake(means, quats, scales, opacities, viewmats, viewmats_rs, rs_type, Ks, radial_coeffs, tangential_coeffs, thin_prism_coeffs,
             ftheta, width, height, eps2d, near_plane, far_plane, radius_clip, calc_compensations, camera, alpha, beta, kappa,
             margin, require_all, tile_size, tile_width, tile_height):
    return _projection_buffers(means.shape[:-2], viewmats.shape[-3], means.shape[-2], calc_compensations, tile_size,
                               means)


_ut_op = _ops.define_plain("splatkit::projection_ut", _ut_impl, _ut_fake)


def project_ut(
    means: Tensor, quats: Tensor, scales: Tensor, opacities: Optional[Tensor], viewmats: Tensor, Ks: Tensor,
    width: int, height: int, eps2d: float, near_plane: float, far_plane: float, radius_clip: float,
    calc_compensations: bool, camera: int, ut_params: Any, radial_coeffs: Optional[Tensor],
    tangential_coeffs: Optional[Tensor], thin_prism_coeffs: Optional[Tensor], tile_size: int = 0,
    tile_width: int = 0, tile_height: int = 0, viewmats_rs: Optional[Tensor] = None,
    rs_type: int = RollingShutterType.GLOBAL.value, ftheta_coeffs: Any = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The UT projection of validated inputs (rasterization's entry point): as ``_ut_impl``, on
    detached contiguous copies (nothing here is differentiable)."""
    def c(t: Optional[Tensor]) -> Optional[Tensor]:
        return None if t is None else t.detach().contiguous()

    ft = None if ftheta_coeffs is None else ftheta_table(ftheta_coeffs, means.device)
    return _ut_op(c(means), c(quats), c(scales), c(opacities), c(viewmats), c(viewmats_rs), int(rs_type), c(Ks),
                  c(radial_coeffs), c(tangential_coeffs), c(thin_prism_coeffs), ft, int(width), int(height), float(eps2d), float(near_plane),
                  float(far_plane), float(radius_clip), bool(calc_compensations), int(camera), *_ut_settings(ut_params),
                  int(tile_size), int(tile_width), int(tile_height))


def fully_fused_projection_with_ut(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Optional[Tensor],
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    eps2d: float = 0.3,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    calc_compensations: bool = False,
    camera_model: Literal["pinhole", "fisheye", "ftheta"] = "pinhole",
    ut_params: UnscentedTransformParameters = UnscentedTransformParameters(),
    radial_coeffs: Optional[Tensor] = None,
    tangential_coeffs: Optional[Tensor] = None,
    thin_prism_coeffs: Optional[Tensor] = None,
    ftheta_coeffs: Any = None,
    rolling_shutter: RollingShutterType = RollingShutterType.GLOBAL,
    viewmats_rs: Optional[Tensor] = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Optional[Tensor]]:
    """Projects 3D Gaussians to 2D with the unscented transform (gsplat 1.5.3 semantics).

    The 7 sigma points of each Gaussian (its mean, and mean +- sqrt(3 + lambda) s_i times the
    i-th rotated axis) go through the camera model with its lens distortion; their weighted mean
    and covariance are the 2D Gaussian, then blurred by ``eps2d`` and culled and bounded as
    gsplat's UT kernel does. Not differentiable to any input (outputs are detached).

    Args:
        means: [..., N, 3] world positions. quats: [..., N, 4] wxyz (normalised inside).
            scales: [..., N, 3] standard deviations (world units). opacities: [..., N] or None;
            if given, radii are tightened by opacity times compensation and alpha-invisible
            Gaussians culled. viewmats: [..., C, 4, 4] world-to-camera (OpenCV axes, rigid).
            Ks: [..., C, 3, 3] intrinsics (pixels). Leading dims ``...`` are batches.
        width, height: image size (pixels). eps2d: screen-space blur (pixels^2). near_plane,
            far_plane: camera-z range of the mean kept. radius_clip: cull when both radii are
            <= this (pixels). calc_compensations: also return sqrt(det(cov2d) / det(cov2d + eps2d I)).
        camera_model: "pinhole" (OpenCV: u = fx (x' icD + dx) + cx with x' = x / z,
            icD = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3), dx = 2 p1 x' y'
            + p2 (r2 + 2 x'^2) + s1 r2 + s2 r2^2, and likewise v) or "fisheye" (OpenCV: u = fx
            x theta_d / |(x, y)| + cx, theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 +
            k4 theta^8), theta = atan2(|(x, y)|, z)) or "ftheta" (see ``ftheta_coeffs``).
        ut_params: sigma-point settings (:class:`UnscentedTransformParameters`; gsplat's own works).
        radial_coeffs: [..., C, 6] (k1..k6) for "pinhole", [..., C, 4] (k1..k4) for "fisheye".
        tangential_coeffs: [..., C, 2] (p1, p2), thin_prism_coeffs: [..., C, 4] (s1..s4):
            "pinhole" only. None means zeros.
        rolling_shutter: a :class:`~splatkit.cameras.RollingShutterType` (gsplat's enum works); with
            any but ``GLOBAL``, viewmats_rs [..., C, 4, 4] are the poses at the end of the frame
            (viewmats those at its start): a point is projected at the pose (translation linear,
            rotation slerped) of the moment its row or column is read, and the depth is the mean's
            at mid-frame, as gsplat's.
        ftheta_coeffs: with camera_model="ftheta" (no other distortion), its
            :class:`FThetaCameraDistortionParameters` (gsplat's dataclass works).

    Returns:
        (radii [..., C, N, 2] int32, means2d [..., C, N, 2], depths [..., C, N], conics
        [..., C, N, 3], compensations [..., C, N] or None). Culled entries have radii 0 and zeros
        elsewhere.
    """
    lead, C, N = _checks.projection_inputs(means, None, quats, scales, opacities, viewmats, Ks)
    camera = check_ut_options(camera_model, lead, C, radial_coeffs, tangential_coeffs, thin_prism_coeffs,
                              ftheta_coeffs, rolling_shutter, viewmats_rs)
    _checks.same_device(means=means, radial_coeffs=radial_coeffs, tangential_coeffs=tangential_coeffs,
                        thin_prism_coeffs=thin_prism_coeffs, viewmats_rs=viewmats_rs)
    width, height = _checks.image_size(width, height)
    check_shutter_axis(rolling_shutter, width, height)
    near_plane, far_plane, radius_clip, eps2d = _checks.planes(near_plane, far_plane, radius_clip, eps2d)
    radii, means2d, depths, conics, comps, _, _ = project_ut(
        means, quats, scales, opacities, viewmats, Ks, width, height, eps2d, near_plane, far_plane, radius_clip,
        calc_compensations, camera, ut_params, radial_coeffs, tangential_coeffs, thin_prism_coeffs,
        viewmats_rs=viewmats_rs, rs_type=shutter_code(rolling_shutter), ftheta_coeffs=ftheta_coeffs)
    return radii, means2d, depths, conics, comps if calc_compensations else None
