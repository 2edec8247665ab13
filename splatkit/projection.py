"""Covariances and the fused EWA projection, as differentiable torch ops over Warp kernels.

Public functions mirror gsplat 1.5.3's ``quat_scale_to_covar_preci`` and ``fully_fused_projection``
(with its leading batch dimensions). The packed path runs in two passes, as gsplat's does: tile
counts and visibility first, then each visible entry recomputed into its packed slot, so that
nothing of size [B, C, N] but those counts is allocated.
"""

from __future__ import annotations

from typing import Literal, Optional

import torch
import warp as wp
from torch import Tensor

from splatkit import _checks, _ops
from splatkit._warp import dummy, launch, launch_scope, launch_split
from splatkit.kernels import projection as K

_TRIU = ([0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2])


# --------------------------------------------------------------------------------------------
# quaternion + scale -> covariance / precision
# --------------------------------------------------------------------------------------------


def _covar_preci_impl(quats: Tensor, scales: Tensor) -> tuple[Tensor, Tensor]:
    n = quats.shape[0]
    covars, precis = _covar_preci_fake(quats, scales)  # uninitialised; the kernel writes every entry
    if n:
        with launch_scope(quats) as dev:
            launch(
                K.quat_scale_to_covar_preci_kernel, dim=n,
                inputs=[quats, scales],
                outputs=[covars, precis], device=dev,
            )
    return covars, precis


def _covar_preci_fake(quats, scales):
    n = quats.shape[0]
    return quats.new_empty((n, 3, 3)), quats.new_empty((n, 3, 3))


def _covar_preci_setup(ctx, inputs, output):
    ctx.set_materialize_grads(False)  # the backward fills in what is missing (see _projection_setup)
    ctx.save_for_backward(*inputs)  # the adjoint replays the forward into scratch outputs


def _covar_preci_backward(ctx, v_covars, v_precis):
    quats, scales = ctx.saved_tensors
    shape = (quats.shape[0], 3, 3)
    v_covars = quats.new_zeros(shape) if v_covars is None else v_covars.contiguous()
    v_precis = quats.new_zeros(shape) if v_precis is None else v_precis.contiguous()
    return _covar_preci_bwd_op(quats, scales, v_covars, v_precis)


def _covar_preci_bwd_impl(quats: Tensor, scales: Tensor, v_covars: Tensor, v_precis: Tensor) -> tuple[Tensor, Tensor]:
    v_quats = torch.zeros_like(quats)
    v_scales = torch.zeros_like(scales)
    if quats.shape[0]:
        covars, precis = _covar_preci_fake(quats, scales)  # scratch for the replay
        with launch_scope(quats) as dev:
            launch(
                K.quat_scale_to_covar_preci_kernel, dim=quats.shape[0],
                inputs=[quats, scales],
                outputs=[covars, precis],
                adj_inputs=[v_quats, v_scales],
                adj_outputs=[v_covars, v_precis],
                adjoint=True, device=dev,
            )
    return v_quats, v_scales


def _covar_preci_bwd_fake(quats, scales, v_covars, v_precis):
    return torch.empty_like(quats), torch.empty_like(scales)


_covar_preci_bwd_op = _ops.define_plain(
    "splatkit::quat_scale_to_covar_preci_backward", _covar_preci_bwd_impl, _covar_preci_bwd_fake,
)
_covar_preci_op = _ops.define(
    "splatkit::quat_scale_to_covar_preci", _covar_preci_impl, _covar_preci_fake, _covar_preci_setup, _covar_preci_backward,
)


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """[..., 3, 3] rotation matrices of unit wxyz quaternions [..., 4] (torch, differentiable)."""
    w, x, y, z = quats.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(*quats.shape[:-1], 3, 3)


def quat_scale_to_covar_preci(
    quats: Tensor,
    scales: Tensor,
    compute_covar: bool = True,
    compute_preci: bool = True,
    triu: bool = False,
) -> tuple[Optional[Tensor], Optional[Tensor]]:
    """Covariance ``R S S^T R^T`` and precision ``R S^-2 R^T`` of Gaussians.

    Args:
        quats: [..., 4] wxyz quaternions (normalised inside).
        scales: [..., 3] standard deviations along the rotated axes (world units).
        compute_covar / compute_preci: return None for the one not wanted.
        triu: return the upper triangle [..., 6] (xx, xy, xz, yy, yz, zz) instead of [..., 3, 3].

    Returns:
        (covars, precis), each [..., 3, 3] or [..., 6], or None.
    """
    _checks.tensor("quats", quats, (..., 4))
    _checks.tensor("scales", scales, (..., 3))
    _checks.same_device(quats=quats, scales=scales)
    if quats.shape[:-1] != scales.shape[:-1]:
        raise ValueError(f"scales: expected leading shape {tuple(quats.shape[:-1])} like quats, got {tuple(scales.shape)}")
    batch = quats.shape[:-1]
    covars, precis = _covar_preci_op(quats.reshape(-1, 4).contiguous(), scales.reshape(-1, 3).contiguous())
    covars, precis = covars.reshape(*batch, 3, 3), precis.reshape(*batch, 3, 3)
    if triu:
        covars = covars[..., _TRIU[0], _TRIU[1]]
        precis = precis[..., _TRIU[0], _TRIU[1]]
    return (covars if compute_covar else None), (precis if compute_preci else None)


# --------------------------------------------------------------------------------------------
# world_to_cam and proj: the fused projection's two halves on their own (gsplat's helpers)
# --------------------------------------------------------------------------------------------


def world_to_cam(means: Tensor, covars: Tensor, viewmats: Tensor) -> tuple[Tensor, Tensor]:
    """Gaussians in each camera's frame (gsplat 1.5.3's ``world_to_cam``, plain torch as there, so
    any floating dtype).

    Args:
        means: [..., N, 3] world positions. covars: [..., N, 3, 3] world covariances.
        viewmats: [..., C, 4, 4] world-to-camera (OpenCV axes); the leading dims are batches.

    Returns:
        (means [..., C, N, 3], covars [..., C, N, 3, 3]) in camera coordinates: R x + t, R S R^T.
    """
    _checks.tensor("means", means, (..., None, 3), dtype=None)
    lead, n = tuple(means.shape[:-2]), means.shape[-2]
    _checks.tensor("covars", covars, lead + (n, 3, 3), dtype=None)
    _checks.tensor("viewmats", viewmats, lead + (None, 4, 4), dtype=None)
    _checks.same_device(means=means, covars=covars, viewmats=viewmats)
    for name, t in (("means", means), ("covars", covars), ("viewmats", viewmats)):
        if not t.is_floating_point() or t.dtype != means.dtype:
            raise ValueError(f"{name}: expected a floating-point tensor of means' dtype {means.dtype}, got {t.dtype}")
    R = viewmats[..., :3, :3]  # [..., C, 3, 3]
    t = viewmats[..., :3, 3]  # [..., C, 3]
    means_c = torch.einsum("...cij,...nj->...cni", R, means) + t[..., None, :]
    covars_c = torch.einsum("...cij,...njk,...clk->...cnil", R, covars, R)
    return means_c, covars_c


def _launch_proj(means, covars, Ks, n, width, height, camera, adj_inputs=(), adj_outputs=()) -> tuple[Tensor, Tensor]:
    """The proj kernel's forward, or with ``adj_*`` its adjoint (replaying the forward into the
    outputs it returns, then scratch)."""
    means2d, covars2d = _proj_fake(means, covars, Ks, n, width, height, camera)
    if means.shape[0]:
        with launch_scope(means) as dev:
            launch(K.proj_kernel, dim=means.shape[0], inputs=[means, covars, Ks, n, float(width), float(height), camera],
                   outputs=[means2d, covars2d], adj_inputs=adj_inputs, adj_outputs=adj_outputs,
                   adjoint=bool(adj_outputs), device=dev)
    return means2d, covars2d


def _proj_impl(means: Tensor, covars: Tensor, Ks: Tensor, n: int, width: int, height: int,
               camera: int) -> tuple[Tensor, Tensor]:
    return _launch_proj(means, covars, Ks, n, width, height, camera)


def _proj_fake(means, covars, Ks, n, width, height, camera):
    return means.new_empty((means.shape[0], 2)), means.new_empty((means.shape[0], 2, 2))


def _proj_setup(ctx, inputs, output):
    ctx.set_materialize_grads(False)
    ctx.save_for_backward(*inputs[:3])  # the adjoint replays the forward into scratch outputs
    ctx.scalars = inputs[3:]


def _proj_backward(ctx, v_means2d, v_covars2d):
    means, covars, Ks = ctx.saved_tensors
    v_means2d = means.new_zeros((means.shape[0], 2)) if v_means2d is None else v_means2d.contiguous()
    v_covars2d = means.new_zeros((means.shape[0], 2, 2)) if v_covars2d is None else v_covars2d.contiguous()
    v_means, v_covars = _proj_bwd_op(means, covars, Ks, v_means2d, v_covars2d, *ctx.scalars)
    return v_means, v_covars, None, None, None, None, None


def _proj_bwd_impl(means: Tensor, covars: Tensor, Ks: Tensor, v_means2d: Tensor, v_covars2d: Tensor, n: int,
                   width: int, height: int, camera: int) -> tuple[Tensor, Tensor]:
    v_means, v_covars = torch.zeros_like(means), torch.zeros_like(covars)
    _launch_proj(means, covars, Ks, n, width, height, camera,
                 adj_inputs=[v_means, v_covars, torch.zeros_like(Ks), 0, 0.0, 0.0, 0],  # (Ks get no gradient)
                 adj_outputs=[v_means2d, v_covars2d])
    return v_means, v_covars


def _proj_bwd_fake(means, covars, Ks, v_means2d, v_covars2d, n, width, height, camera):
    return torch.empty_like(means), torch.empty_like(covars)


_proj_bwd_op = _ops.define_plain("splatkit::proj_backward", _proj_bwd_impl, _proj_bwd_fake)
_proj_op = _ops.define("splatkit::proj", _proj_impl, _proj_fake, _proj_setup, _proj_backward)


def proj(
    means: Tensor,
    covars: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    camera_model: Literal["pinhole", "ortho", "fisheye"] = "pinhole",
) -> tuple[Tensor, Tensor]:
    """Camera-space Gaussians to 2D means and covariances (gsplat 1.5.3's ``proj``): the EWA
    projection ``J cov J^T`` without dilation, culling or radii; differentiable to means and covars.

    Args:
        means: [..., C, N, 3] camera-space means (e.g. from :func:`world_to_cam`).
        covars: [..., C, N, 3, 3] camera-space covariances.
        Ks: [..., C, 3, 3] intrinsics (pixels). width, height: image size (the pinhole clamps its
        Jacobian to 1.3x the field of view, as gsplat does).
        camera_model: "pinhole", "ortho" or "fisheye" (equidistant); "ftheta" projects only through
        the unscented transform, as in gsplat. float32 (gsplat's CUDA kernel also takes float64).

    Returns:
        (means2d [..., C, N, 2] pixels, covars2d [..., C, N, 2, 2] pixels^2).
    """
    if camera_model == "ftheta":
        raise ValueError("camera_model: 'ftheta' is projected only through the unscented transform "
                         "(rasterization(..., with_ut=True)), as in gsplat")
    camera = _checks.camera_model(camera_model)
    _checks.tensor("means", means, (..., None, None, 3))
    lead, (C, N) = tuple(means.shape[:-3]), means.shape[-3:-1]
    _checks.tensor("covars", covars, lead + (C, N, 3, 3))
    _checks.tensor("Ks", Ks, lead + (C, 3, 3))
    _checks.same_device(means=means, covars=covars, Ks=Ks)
    width, height = _checks.image_size(width, height)
    _checks.int32_extent("means", "Gaussians x cameras", means.numel() // 3)
    means2d, covars2d = _proj_op(means.reshape(-1, 3).contiguous(), covars.reshape(-1, 3, 3).contiguous(),
                                 Ks.reshape(-1, 3, 3).contiguous(), max(N, 1), width, height, camera)
    return means2d.reshape(*lead, C, N, 2), covars2d.reshape(*lead, C, N, 2, 2)


# --------------------------------------------------------------------------------------------
# fused projection
# --------------------------------------------------------------------------------------------


def _projection_args(dev, means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d, near_plane,
                     far_plane, radius_clip, calc_compensations, camera) -> list:
    """The leading arguments every projection kernel shares, in its order: the inputs (placeholders
    for the unused ones), then N, C and the settings."""
    use_covars = covars is not None
    return [
        means,
        covars if use_covars else dummy(float, dev, 2),
        dummy(wp.vec4, dev) if use_covars else quats,
        dummy(wp.vec3, dev) if use_covars else scales,
        opacities if opacities is not None else dummy(float, dev),
        viewmats,
        Ks,
        means.shape[-2], viewmats.shape[-3], width, height, eps2d, near_plane, far_plane, radius_clip, int(use_covars),
        int(opacities is not None), int(calc_compensations), int(camera),
    ]


def _zeros_if_none(v: Optional[Tensor], shape: tuple, like: Tensor) -> Tensor:
    """An incoming gradient autograd left as None (``set_materialize_grads(False)``), as zeros."""
    return like.new_zeros(shape) if v is None else v.contiguous()


def _input_grads(names: tuple, covars: Optional[Tensor], g_means: Tensor, g_covars: Tensor, g_quats: Tensor,
                 g_scales: Tensor, g_viewmats: Optional[Tensor], g_opacities: Optional[Tensor] = None) -> tuple:
    """One gradient per op input in ``names`` (None for those without): means, covars or quats and
    scales, and viewmats / opacities where given."""
    grads = {"means": g_means, "viewmats": g_viewmats, "opacities": g_opacities}
    if covars is not None:
        grads["covars"] = g_covars
    else:
        grads.update(quats=g_quats, scales=g_scales)
    return tuple(grads.get(k) for k in names)


def _projection_impl(
    means: Tensor,
    covars: Optional[Tensor],
    quats: Optional[Tensor],
    scales: Optional[Tensor],
    opacities: Optional[Tensor],
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    eps2d: float,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    calc_compensations: bool,
    tile_size: int = 0,
    tile_width: int = 0,
    tile_height: int = 0,
    camera: int = 0,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The projection's outputs ([..., C, N, *] for means [..., N, 3] and viewmats [..., C, 4, 4]),
    and with ``tile_size`` > 0 the tiles each entry touches and its visibility (radii > 0)
    ([..., C, N] int32, as ``tiles_per_gauss_kernel``; else empty tensors)."""
    lead, C, N = means.shape[:-2], viewmats.shape[-3], means.shape[-2]
    radii, means2d, depths, conics, comps, tiles, vis = _projection_buffers(lead, C, N, calc_compensations, tile_size,
                                                                           means)
    if radii.numel():
        with launch_scope(means) as dev:
            launch_split(
                K.fully_fused_projection_kernel, radii.numel() // 2,
                _projection_args(dev, means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d,
                                 near_plane, far_plane, radius_clip, calc_compensations, camera)
                + [max(tile_size, 0), tile_width, tile_height, 0],
                [radii, means2d, depths, conics, comps if comps.numel() else dummy(float, dev),
                 tiles if tiles.numel() else dummy(wp.int32, dev), vis if vis.numel() else dummy(wp.int32, dev)], dev,
            )
    return radii, means2d, depths, conics, comps, tiles, vis


def _projection_buffers(lead: tuple, C: int, N: int, calc_comp: bool, tile_size: int, like: Tensor) -> tuple[Tensor, ...]:
    """Uninitialised [*lead, C, N, *] outputs (the kernel writes every entry): radii, means2d,
    depths, conics, compensations ([0] unless asked), tile counts and visibility ([0] unless
    tile_size > 0)."""
    f, i32, e = like.new_empty, torch.int32, (*lead, C, N)
    return (f((*e, 2), dtype=i32), f((*e, 2), dtype=torch.float32), f(e, dtype=torch.float32),
            f((*e, 3), dtype=torch.float32), f(e if calc_comp else (0,), dtype=torch.float32),
            f(e if tile_size > 0 else (0,), dtype=i32), f(e if tile_size > 0 else (0,), dtype=i32))


def _projection_fake(means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d, near_plane, far_plane, radius_clip,
      calc_compensations, tile_size=0, tile_width=0, tile_height=0, camera=0):
    return _projection_buffers(means.shape[:-2], viewmats.shape[-3], means.shape[-2], calc_compensations, tile_size,
                               means)


#: the projection op's inputs, in order (its backward returns one gradient per name)
_PROJECTION_INPUTS = ("means", "covars", "quats", "scales", "opacities", "viewmats", "Ks", "width", "height", "eps2d",
                      "near_plane", "far_plane", "radius_clip", "calc_compensations", "tile_size", "tile_width",
                      "tile_height", "camera")


def _projection_setup(ctx, inputs, output):
    (means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d,
     near_plane, far_plane, radius_clip, calc_compensations, _tile_size, _tile_width, _tile_height, camera) = inputs
    ctx.scalars = (width, height, eps2d, near_plane, far_plane, radius_clip, calc_compensations, camera)
    # Unused or integer outputs get None, not zero tensors autograd would allocate and fill (for
    # the int radii alone 8 B per camera and Gaussian); every backward here handles None.
    ctx.set_materialize_grads(False)
    # Only the inputs: the backward recomputes each entry's forward instead of keeping the [C, N]
    # outputs alive (about 30 MB at 100k Gaussians x 8 views).
    ctx.save_for_backward(means, covars, quats, scales, opacities, viewmats, Ks)


def _projection_backward(ctx, v_radii, v_means2d, v_depths, v_conics, v_comps, v_tiles, v_vis):
    means, covars, quats, scales, opacities, viewmats, Ks = ctx.saved_tensors
    calc_comp = ctx.scalars[-2]
    e = (*means.shape[:-2], viewmats.shape[-3], means.shape[-2])
    need_vm = ctx.needs_input_grad[_PROJECTION_INPUTS.index("viewmats")]
    _, g_means, g_covars, g_quats, g_scales, g_viewmats = _projection_bwd_op(
        means, covars, quats, scales, opacities, viewmats, Ks, _zeros_if_none(v_means2d, (*e, 2), means),
        _zeros_if_none(v_depths, e, means), _zeros_if_none(v_conics, (*e, 3), means),
        _zeros_if_none(v_comps, e if calc_comp else (0,), means), *ctx.scalars, need_vm, None, None)
    return _input_grads(_PROJECTION_INPUTS, covars, g_means, g_covars, g_quats, g_scales,
                        g_viewmats if need_vm else None)


def _projection_bwd_impl(
    means: Tensor, covars: Optional[Tensor], quats: Optional[Tensor], scales: Optional[Tensor],
    opacities: Optional[Tensor], viewmats: Tensor, Ks: Tensor, v_means2d: Tensor, v_depths: Tensor, v_conics: Tensor,
    v_comps: Tensor, width: int, height: int, eps2d: float, near_plane: float, far_plane: float, radius_clip: float,
    calc_comp: bool, camera: int, need_viewmats: bool, slot: Optional[Tensor], v_opacs: Optional[Tensor],
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients of opacities (of the packed pairs' opacities ``v_opacs``), means, covars, quats,
    scales and viewmats ([0] where not an input or not asked). With ``slot`` the incoming
    gradients are of the packed pairs ([nnz]), else of the dense entries ([..., C, N])."""
    g_opac, g_means, g_covars, g_quats, g_scales, g_viewmats = _projection_bwd_fake(
        means, covars, quats, scales, opacities, viewmats, Ks, v_means2d, v_depths, v_conics, v_comps,
        width, height, eps2d, near_plane, far_plane, radius_clip, calc_comp, camera, need_viewmats, slot, v_opacs)
    if need_viewmats:
        g_viewmats.zero_()  # accumulated over Gaussians; every other gradient is written whole
    if means.numel():
        with launch_scope(means) as dev:
            use_covars = covars is not None
            n_gauss = means.numel() // 3
            launch_split(
                K.fully_fused_projection_bwd_kernel, n_gauss,
                _projection_args(dev, means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d,
                                 near_plane, far_plane, radius_clip, calc_comp, camera)
                + [int(need_viewmats), int(slot is not None),
                   slot if slot is not None else dummy(wp.int32, dev), int(v_opacs is not None),
                   v_means2d, v_depths, v_conics, v_comps if calc_comp else dummy(float, dev),
                   v_opacs if v_opacs is not None else dummy(float, dev)],
                [g_opac if g_opac.numel() else dummy(float, dev), g_means, g_covars if use_covars else dummy(float, dev, 2),
                 dummy(wp.vec4, dev) if use_covars else g_quats, dummy(wp.vec3, dev) if use_covars else g_scales,
                 g_viewmats if need_viewmats else dummy(wp.mat44, dev)], dev,
                # every Gaussian adds into the viewmats' gradients: one piece keeps the sum's order
                min_per_thread=n_gauss if need_viewmats else 1024,
            )
    else:
        for g in (g_opac, g_means, g_covars, g_quats, g_scales, g_viewmats):
            g.zero_()
    return g_opac, g_means, g_covars, g_quats, g_scales, g_viewmats


def _projection_bwd_fake(means, covars, quats, scales, opacities, viewmats, Ks, v_means2d, v_depths, v_conics, v_comps,
                         width, height, eps2d, near_plane, far_plane, radius_clip, calc_comp, camera, need_viewmats, slot,
                         v_opacs):
    def like(t, want=True):
        return torch.empty_like(t) if t is not None and want else means.new_empty((0,))

    return (like(opacities, v_opacs is not None), like(means), like(covars), like(quats, covars is None),
            like(scales, covars is None), like(viewmats, need_viewmats))


_projection_bwd_op = _ops.define_plain(
    "splatkit::fully_fused_projection_backward", _projection_bwd_impl, _projection_bwd_fake,
)


_projection_op = _ops.define(
    "splatkit::fully_fused_projection", _projection_impl, _projection_fake, _projection_setup, _projection_backward,
)


def fully_fused_projection(
    means: Tensor,
    covars: Optional[Tensor],
    quats: Optional[Tensor],
    scales: Optional[Tensor],
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    eps2d: float = 0.3,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    packed: bool = False,
    sparse_grad: bool = False,
    calc_compensations: bool = False,
    camera_model: str = "pinhole",
    opacities: Optional[Tensor] = None,
) -> tuple[Tensor, ...]:
    """Projects 3D Gaussians to 2D conics in each camera (gsplat 1.5.3 semantics).

    Args:
        means: [..., N, 3] world positions. covars: [..., N, 6] upper-triangle covariances, or None
        to use quats [..., N, 4] (wxyz, unnormalised) and scales [..., N, 3]. viewmats:
        [..., C, 4, 4] world-to-camera (OpenCV axes). Ks: [..., C, 3, 3] pinhole intrinsics
        (pixels). The leading dims ``...`` are batches: each sees only its own Gaussians.
        width, height: image size. eps2d: screen-space dilation (pixels^2). near_plane,
        far_plane: z range kept (world units). radius_clip: drop Gaussians whose radii are both
        <= this (pixels). packed: return only the visible (camera, Gaussian) pairs.
        sparse_grad: with packed (and no batch dims), the gradients of means, covars or quats and
        scales come back as sparse COO tensors over the visible Gaussians. calc_compensations:
        antialiasing factor sqrt(det(cov2d) / det(cov2d + eps2d I)). opacities: [..., N], if
        given, tighten radii by opacity and cull alpha-invisible Gaussians. camera_model:
        "pinhole", "ortho" or "fisheye" (equidistant), as gsplat's.

    Returns:
        Unpacked: (radii [..., C, N, 2] int32, means2d [..., C, N, 2], depths [..., C, N], conics
        [..., C, N, 3], compensations [..., C, N] or None). Culled entries have radii 0 and zeros
        elsewhere. Packed: (batch_ids [nnz] (flat over the leading dims), camera_ids [nnz],
        gaussian_ids [nnz] (within the batch) int64, radii [nnz, 2], means2d [nnz, 2], depths [nnz],
        conics [nnz, 3], compensations [nnz] or None), ordered by batch, camera, Gaussian.
    """
    camera = _checks.camera_model(camera_model)
    lead, C, N = _checks.projection_inputs(means, covars, quats, scales, opacities, viewmats, Ks)
    width, height = _checks.image_size(width, height)
    near_plane, far_plane, radius_clip, eps2d = _checks.planes(near_plane, far_plane, radius_clip, eps2d)
    check_sparse_grad(sparse_grad, packed, lead)
    if sparse_grad:
        rows = SparseRows()
        means, covars, quats, scales = (rows.wrap(t) for t in (means, covars, quats, scales))
    args = (means.contiguous(), None if covars is None else covars.contiguous(),
            None if covars is not None else quats.contiguous(), None if covars is not None else scales.contiguous(),
            None if opacities is None else opacities.contiguous(), viewmats.contiguous(), Ks.contiguous(),
            int(width), int(height), float(eps2d), float(near_plane), float(far_plane), float(radius_clip),
            bool(calc_compensations))
    if packed:
        _, slot = visibility(*args, camera)
        if sparse_grad:
            rows.set_visible(slot, N)
        nnz = int(slot[-1]) if slot.numel() else 0
        image_ids, gaussian_ids, _, radii, means2d, depths, conics, comps, *_ = packed_pairs(*args, camera, slot, nnz)
        return (image_ids // C, image_ids % C, gaussian_ids, radii, means2d, depths, conics,
                comps if calc_compensations else None)
    radii, means2d, depths, conics, comps, _, _ = _projection_op(*args, 0, 0, 0, camera)
    return radii, means2d, depths, conics, comps if calc_compensations else None


# --------------------------------------------------------------------------------------------
# sparse_grad: gradients of the projection's inputs as sparse COO tensors (packed mode)
# --------------------------------------------------------------------------------------------


class SparseRows:
    """gsplat's ``sparse_grad``: projection inputs wrapped by :meth:`wrap` get their gradient back
    as a coalesced sparse COO tensor over the rows of the Gaussians visible in some camera
    (:meth:`set_visible`, once the visibility pass is done). Its dense form is the dense gradient;
    gsplat's holds one row per (camera, Gaussian) pair instead, which sums to the same tensor."""

    def __init__(self) -> None:
        self.ids: Optional[Tensor] = None

    def wrap(self, x: Optional[Tensor]) -> Optional[Tensor]:
        return _SparseRowsFn.apply(x, self) if x is not None and x.requires_grad else x

    def set_visible(self, slot: Tensor, n: int) -> None:
        """From :func:`visibility`'s inclusive scan ``slot`` over the flat [C, N] entries."""
        flat = slot.reshape(-1).to(torch.int64)
        seen = torch.diff(flat, prepend=flat.new_zeros(1)) > 0
        self.ids = seen.reshape(-1, n).any(0).nonzero()[:, 0] if n else flat.new_zeros(0)


class _SparseRowsFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, rows: SparseRows) -> Tensor:
        ctx.rows = rows
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g: Tensor):
        ids = ctx.rows.ids
        return (torch.sparse_coo_tensor(ids[None], g.index_select(0, ids), g.shape, is_coalesced=True,
                                        check_invariants=False), None)


def check_sparse_grad(sparse_grad: bool, packed: bool, lead: tuple) -> None:
    """gsplat's rules: sparse gradients only in packed mode and without batch dimensions."""
    if sparse_grad and not packed:
        raise ValueError("sparse_grad: needs packed=True, as in gsplat")
    if sparse_grad and lead:
        raise ValueError(f"sparse_grad: not supported with batch dimensions {lead}, as in gsplat")


# --------------------------------------------------------------------------------------------
# packed projection: two passes
# --------------------------------------------------------------------------------------------


def _visibility_impl(
    means: Tensor, covars: Optional[Tensor], quats: Optional[Tensor], scales: Optional[Tensor],
    opacities: Optional[Tensor], viewmats: Tensor, Ks: Tensor, width: int, height: int, eps2d: float,
    near_plane: float, far_plane: float, radius_clip: float, calc_compensations: bool, tile_size: int,
    tile_width: int, tile_height: int, camera: int,
) -> tuple[Tensor, Tensor]:
    """The first pass: int32 [..., C, N] tiles per entry ([0] without ``tile_size``) and visibility."""
    tiles, vis = _visibility_fake(means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d,
                                  near_plane, far_plane, radius_clip, calc_compensations, tile_size, tile_width,
                                  tile_height, camera)
    if vis.numel():
        with launch_scope(means) as dev:
            d = [dummy(wp.vec2i, dev), dummy(wp.vec2, dev), dummy(float, dev), dummy(wp.vec3, dev), dummy(float, dev)]
            launch_split(
                K.fully_fused_projection_kernel, vis.numel(),
                _projection_args(dev, means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d,
                                 near_plane, far_plane, radius_clip, calc_compensations, camera)
                + [max(tile_size, 0), tile_width, tile_height, 1],
                d + [tiles if tiles.numel() else dummy(wp.int32, dev), vis], dev,
            )
    return tiles, vis


def _visibility_fake(means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d, near_plane,
                     far_plane, radius_clip, calc_compensations, tile_size, tile_width, tile_height, camera):
    e = (*means.shape[:-2], viewmats.shape[-3], means.shape[-2])
    return means.new_empty(e if tile_size > 0 else (0,), dtype=torch.int32), means.new_empty(e, dtype=torch.int32)


_visibility_op = _ops.define_plain("splatkit::projection_visibility", _visibility_impl, _visibility_fake)


def _packed_impl(
    means: Tensor, covars: Optional[Tensor], quats: Optional[Tensor], scales: Optional[Tensor],
    opacities: Optional[Tensor], viewmats: Tensor, Ks: Tensor, slot: Tensor, tiles: Tensor, cum: Tensor, nnz: int,
    width: int, height: int, eps2d: float, near_plane: float, far_plane: float, radius_clip: float,
    calc_compensations: bool, camera: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    out = _packed_fake(means, covars, quats, scales, opacities, viewmats, Ks, slot, tiles, cum, nnz, width, height,
                       eps2d, near_plane, far_plane, radius_clip, calc_compensations, camera)
    if nnz:
        with launch_scope(means) as dev:
            launch_split(
                K.packed_projection_kernel, slot.shape[0],
                _projection_args(dev, means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d,
                                 near_plane, far_plane, radius_clip, calc_compensations, camera)
                + [slot, tiles if tiles.numel() else dummy(wp.int32, dev), cum if cum.numel() else dummy(wp.int32, dev),
                   int(tiles.numel() > 0)],
                [o if o.numel() else dummy(d, dev) for o, d in zip(out, _PACKED_DTYPES)], dev,
            )
    return out


#: Warp dtypes of the packed outputs (for placeholders of the ones not asked for)
_PACKED_DTYPES = (wp.int64, wp.int64, wp.int32, wp.vec2i, wp.vec2, float, wp.vec3, float, float, wp.int32, wp.int32)


def _packed_fake(means, covars, quats, scales, opacities, viewmats, Ks, slot, tiles, cum, nnz, width, height, eps2d,
                 near_plane, far_plane, radius_clip, calc_compensations, camera):
    """image_ids, gaussian_ids (int64), src (int32), radii, means2d, depths, conics, compensations
    ([0] unless asked), opacities times compensations ([0] without opacities), tile counts and
    their inclusive scan (int32, [0] without tiles), each [nnz], uninitialised."""
    f, i32, i64, f32 = means.new_empty, torch.int32, torch.int64, torch.float32
    tiled = nnz if tiles.numel() else 0
    return (f(nnz, dtype=i64), f(nnz, dtype=i64), f(nnz, dtype=i32), f((nnz, 2), dtype=i32), f((nnz, 2), dtype=f32),
            f(nnz, dtype=f32), f((nnz, 3), dtype=f32), f(nnz if calc_compensations else 0, dtype=f32),
            f(nnz if opacities is not None else 0, dtype=f32), f(tiled, dtype=i32), f(tiled, dtype=i32))


_PACKED_INPUTS = ("means", "covars", "quats", "scales", "opacities", "viewmats", "Ks", "slot", "tiles", "cum", "nnz",
                  "width", "height", "eps2d", "near_plane", "far_plane", "radius_clip", "calc_compensations", "camera")


def _packed_setup(ctx, inputs, output):
    (means, covars, quats, scales, opacities, viewmats, Ks, slot, _tiles, _cum, nnz, width, height, eps2d, near_plane,
     far_plane, radius_clip, calc_compensations, camera) = inputs
    ctx.set_materialize_grads(False)  # integer outputs and unused ones get None, not zeros
    ctx.scalars = (width, height, eps2d, near_plane, far_plane, radius_clip, calc_compensations, camera)
    ctx.nnz = nnz
    # the inputs and the visibility scan: nothing else of size [B, C, N]
    ctx.save_for_backward(means, covars, quats, scales, opacities, viewmats, Ks, slot)


def _packed_backward(ctx, v_ids, v_gids, v_src, v_radii, v_means2d, v_depths, v_conics, v_comps, v_opac, v_counts,
                     v_cum):
    means, covars, quats, scales, opacities, viewmats, Ks, slot = ctx.saved_tensors
    calc_comp, nnz = ctx.scalars[6], ctx.nnz
    use_opac = opacities is not None and v_opac is not None
    need_vm = ctx.needs_input_grad[_PACKED_INPUTS.index("viewmats")]
    # straight from the packed gradients (through slot): nothing of size [..., C, N] is allocated
    g_opac, g_means, g_covars, g_quats, g_scales, g_viewmats = _projection_bwd_op(
        means, covars, quats, scales, opacities, viewmats, Ks, _zeros_if_none(v_means2d, (nnz, 2), means),
        _zeros_if_none(v_depths, (nnz,), means), _zeros_if_none(v_conics, (nnz, 3), means),
        _zeros_if_none(v_comps, (nnz,) if calc_comp else (0,), means), *ctx.scalars, need_vm,
        slot, v_opac.contiguous() if use_opac else None)
    return _input_grads(_PACKED_INPUTS, covars, g_means, g_covars, g_quats, g_scales,
                        g_viewmats if need_vm else None, g_opac if use_opac else None)


_packed_op = _ops.define("splatkit::packed_projection", _packed_impl, _packed_fake, _packed_setup, _packed_backward)


def visibility(
    means: Tensor, covars: Optional[Tensor], quats: Optional[Tensor], scales: Optional[Tensor],
    opacities: Optional[Tensor], viewmats: Tensor, Ks: Tensor, width: int, height: int, eps2d: float,
    near_plane: float, far_plane: float, radius_clip: float, calc_compensations: bool, camera: int,
    tile_size: int = 0, tile_width: int = 0, tile_height: int = 0,
) -> tuple[Tensor, Tensor]:
    """The packed path's first pass over the [..., C, N] projection (inputs validated and
    contiguous, covars as upper triangles [..., N, 6]): flat int32 tiles per entry ([0] without
    ``tile_size``) and the inclusive int32 scan of the visibility (its last value is nnz)."""
    tiles, vis = _visibility_op(means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d,
                                near_plane, far_plane, radius_clip, calc_compensations, tile_size, tile_width,
                                tile_height, camera)
    return tiles.reshape(-1), torch.cumsum(vis.reshape(-1), dim=0, dtype=torch.int32)


def packed_pairs(
    means: Tensor, covars: Optional[Tensor], quats: Optional[Tensor], scales: Optional[Tensor],
    opacities: Optional[Tensor], viewmats: Tensor, Ks: Tensor, width: int, height: int, eps2d: float,
    near_plane: float, far_plane: float, radius_clip: float, calc_compensations: bool, camera: int,
    slot: Tensor, nnz: int, tiles: Optional[Tensor] = None, cum: Optional[Tensor] = None,
) -> tuple[Tensor, ...]:
    """The second pass (differentiable): the nnz visible pairs of :func:`visibility`'s ``slot``.

    ``tiles`` and their inclusive scan ``cum`` (flat int32) are carried over per pair when given.
    Returns image ids (b * C + c) and gaussian_ids (within the batch; int64), the int32 dense
    source index, radii, means2d, depths, conics, compensations ([0] unless asked), opacities
    times compensations ([0] without opacities), tile counts and their scan ([0] without tiles).
    """
    empty = slot.new_empty(0)
    return _packed_op(means, covars, quats, scales, opacities, viewmats, Ks, slot,
                      empty if tiles is None else tiles, empty if cum is None else cum, nnz, width, height, eps2d,
                      near_plane, far_plane, radius_clip, calc_compensations, camera)
