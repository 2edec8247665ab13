"""Covariances and the fused EWA projection, as differentiable torch ops over Warp kernels.

Public functions mirror gsplat 1.5.3's ``quat_scale_to_covar_preci`` and ``fully_fused_projection``
(without gsplat's optional leading batch dimensions).
"""

from __future__ import annotations

from typing import Optional

import torch
import warp as wp
from torch import Tensor

from splatkit import _checks, _ops
from splatkit._warp import dummy, launch, launch_scope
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
# fused projection
# --------------------------------------------------------------------------------------------


def _projection_args(means, covars, quats, scales, opacities, viewmats, Ks, dev):
    use_covars = covars is not None
    return [
        means,
        covars if use_covars else dummy(float, dev, 2),
        dummy(wp.vec4, dev) if use_covars else quats,
        dummy(wp.vec3, dev) if use_covars else scales,
        opacities if opacities is not None else dummy(float, dev),
        viewmats,
        Ks,
    ]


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
    ortho: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The projection's outputs ([..., C, N, *] for means [..., N, 3] and viewmats [..., C, 4, 4]),
    and with ``tile_size`` > 0 the tiles each entry touches and its visibility (radii > 0)
    ([..., C, N] int32, as ``tiles_per_gauss_kernel``; else empty tensors)."""
    lead, C, N = means.shape[:-2], viewmats.shape[-3], means.shape[-2]
    radii, means2d, depths, conics, comps, tiles, vis = _projection_buffers(lead, C, N, calc_compensations, tile_size,
                                                                           means)
    if radii.numel():
        with launch_scope(means) as dev:
            launch(
                K.fully_fused_projection_kernel, dim=radii.numel() // 2,
                inputs=_projection_args(means, covars, quats, scales, opacities, viewmats, Ks, dev)
                + [N, C, width, height, eps2d, near_plane, far_plane, radius_clip, int(covars is not None),
                   int(opacities is not None), int(calc_compensations), int(ortho), max(tile_size, 0), tile_width,
                   tile_height],
                outputs=[radii, means2d, depths, conics, comps if comps.numel() else dummy(float, dev),
                         tiles if tiles.numel() else dummy(wp.int32, dev), vis if vis.numel() else dummy(wp.int32, dev)],
                device=dev,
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
      calc_compensations, tile_size=0, tile_width=0, tile_height=0, ortho=False):
    return _projection_buffers(means.shape[:-2], viewmats.shape[-3], means.shape[-2], calc_compensations, tile_size,
                               means)


#: the projection op's inputs, in order (its backward returns one gradient per name)
_PROJECTION_INPUTS = ("means", "covars", "quats", "scales", "opacities", "viewmats", "Ks", "width", "height", "eps2d",
                      "near_plane", "far_plane", "radius_clip", "calc_compensations", "tile_size", "tile_width",
                      "tile_height", "ortho")


def _projection_setup(ctx, inputs, output):
    (means, covars, quats, scales, opacities, viewmats, Ks, width, height, eps2d,
     near_plane, far_plane, radius_clip, calc_compensations, _tile_size, _tile_width, _tile_height, ortho) = inputs
    ctx.scalars = (width, height, eps2d, near_plane, far_plane, radius_clip, calc_compensations, ortho)
    # Unused or integer outputs get None, not zero tensors autograd would allocate and fill (for
    # the int radii alone 8 B per camera and Gaussian); every backward here handles None.
    ctx.set_materialize_grads(False)
    # Only the inputs: the backward recomputes each entry's forward instead of keeping the [C, N]
    # outputs alive (in packed mode nothing else needs them after the gather; about 30 MB at 100k
    # Gaussians x 8 views).
    ctx.save_for_backward(means, covars, quats, scales, opacities, viewmats, Ks)


def _projection_backward(ctx, v_radii, v_means2d, v_depths, v_conics, v_comps, v_tiles, v_vis):
    means, covars, quats, scales, opacities, viewmats, Ks = ctx.saved_tensors
    calc_comp = ctx.scalars[-2]
    e = (*means.shape[:-2], viewmats.shape[-3], means.shape[-2])

    def grad_or_zeros(v, shape):
        return means.new_zeros(shape) if v is None else v.contiguous()

    v_means2d = grad_or_zeros(v_means2d, (*e, 2))
    v_depths = grad_or_zeros(v_depths, e)
    v_conics = grad_or_zeros(v_conics, (*e, 3))
    v_comps = grad_or_zeros(v_comps, e if calc_comp else (0,))
    need_vm = ctx.needs_input_grad[_PROJECTION_INPUTS.index("viewmats")]
    g_means, g_covars, g_quats, g_scales, g_viewmats = _projection_bwd_op(
        means, covars, quats, scales, opacities, viewmats, Ks, v_means2d, v_depths, v_conics, v_comps,
        *ctx.scalars, need_vm)
    grads = {"means": g_means}
    if covars is not None:
        grads["covars"] = g_covars
    else:
        grads.update(quats=g_quats, scales=g_scales)
    if need_vm:
        grads["viewmats"] = g_viewmats
    return tuple(grads.get(k) for k in _PROJECTION_INPUTS)


def _projection_bwd_impl(
    means: Tensor, covars: Optional[Tensor], quats: Optional[Tensor], scales: Optional[Tensor],
    opacities: Optional[Tensor], viewmats: Tensor, Ks: Tensor, v_means2d: Tensor, v_depths: Tensor, v_conics: Tensor,
    v_comps: Tensor, width: int, height: int, eps2d: float, near_plane: float, far_plane: float, radius_clip: float,
    calc_comp: bool, ortho: bool, need_viewmats: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients of means, covars, quats, scales and viewmats ([0] where not an input or not asked)."""
    C, N = viewmats.shape[-3], means.shape[-2]
    g_means, g_covars, g_quats, g_scales, g_viewmats = _projection_bwd_fake(
        means, covars, quats, scales, opacities, viewmats, Ks, v_means2d, v_depths, v_conics, v_comps,
        width, height, eps2d, near_plane, far_plane, radius_clip, calc_comp, ortho, need_viewmats)
    if need_viewmats:
        g_viewmats.zero_()  # accumulated over Gaussians; every other gradient is written whole
    if means.numel():
        with launch_scope(means) as dev:
            use_covars = covars is not None
            launch(
                K.fully_fused_projection_bwd_kernel, dim=means.numel() // 3,
                inputs=_projection_args(means, covars, quats, scales, opacities, viewmats, Ks, dev)
                + [N, C, width, height, eps2d, near_plane, far_plane, radius_clip, int(use_covars),
                   int(opacities is not None), int(calc_comp), int(ortho), int(need_viewmats),
                   v_means2d, v_depths, v_conics, v_comps if calc_comp else dummy(float, dev)],
                outputs=[g_means, g_covars if use_covars else dummy(float, dev, 2),
                         dummy(wp.vec4, dev) if use_covars else g_quats, dummy(wp.vec3, dev) if use_covars else g_scales,
                         g_viewmats if need_viewmats else dummy(wp.mat44, dev)],
                device=dev,
            )
    else:
        for g in (g_means, g_covars, g_quats, g_scales, g_viewmats):
            g.zero_()
    return g_means, g_covars, g_quats, g_scales, g_viewmats


def _projection_bwd_fake(means, covars, quats, scales, opacities, viewmats, Ks, v_means2d, v_depths, v_conics, v_comps,
                         width, height, eps2d, near_plane, far_plane, radius_clip, calc_comp, ortho, need_viewmats):
    def like(t, want=True):
        return torch.empty_like(t) if t is not None and want else means.new_empty((0,))

    return like(means), like(covars), like(quats, covars is None), like(scales, covars is None), like(viewmats, need_viewmats)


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
        sparse_grad: accepted for compatibility; gradients are dense. calc_compensations:
        antialiasing factor sqrt(det(cov2d) / det(cov2d + eps2d I)). opacities: [..., N], if
        given, tighten radii by opacity and cull alpha-invisible Gaussians. camera_model:
        "pinhole" or "ortho".

    Returns:
        Unpacked: (radii [..., C, N, 2] int32, means2d [..., C, N, 2], depths [..., C, N], conics
        [..., C, N, 3], compensations [..., C, N] or None). Culled entries have radii 0 and zeros
        elsewhere. Packed: (batch_ids [nnz] (flat over the leading dims), camera_ids [nnz],
        gaussian_ids [nnz] (within the batch) int64, radii [nnz, 2], means2d [nnz, 2], depths [nnz],
        conics [nnz, 3], compensations [nnz] or None), ordered by batch, camera, Gaussian.
    """
    ortho = _checks.camera_model(camera_model)
    _, C, _ = _checks.projection_inputs(means, covars, quats, scales, opacities, viewmats, Ks)
    width, height = _checks.image_size(width, height)
    near_plane, far_plane, radius_clip, eps2d = _checks.planes(near_plane, far_plane, radius_clip, eps2d)
    radii, means2d, depths, conics, comps, _, _ = _projection_op(
        means.contiguous(), None if covars is None else covars.contiguous(),
        None if covars is not None else quats.contiguous(), None if covars is not None else scales.contiguous(),
        None if opacities is None else opacities.contiguous(), viewmats.contiguous(), Ks.contiguous(),
        int(width), int(height), float(eps2d), float(near_plane), float(far_plane), float(radius_clip),
        bool(calc_compensations), 0, 0, 0, ortho,
    )
    comps = comps if calc_compensations else None
    if not packed:
        return radii, means2d, depths, conics, comps
    image_ids, gaussian_ids, src = pack_visible((radii > 0).all(dim=-1))
    nnz_out = (
        radii.reshape(-1, 2)[src], means2d.reshape(-1, 2)[src], depths.reshape(-1)[src], conics.reshape(-1, 3)[src],
        None if comps is None else comps.reshape(-1)[src],
    )
    return (image_ids // C, image_ids % C, gaussian_ids) + nnz_out


def pack_visible(visible: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(image ids, gaussian_ids, int32 flat source index) of the True entries of ``visible``
    [..., N] (both radii > 0), image-major; an image id is the flat index over the leading dims.
    (``rasterization`` packs with :func:`pack_gather`.)"""
    N = visible.shape[-1]
    dev_t = visible.device
    slot = torch.cumsum(visible.reshape(-1), dim=0, dtype=torch.int32)
    nnz = int(slot[-1]) if slot.numel() else 0
    camera_ids = torch.empty(nnz, dtype=torch.int64, device=dev_t)
    gaussian_ids = torch.empty(nnz, dtype=torch.int64, device=dev_t)
    src = torch.empty(nnz, dtype=torch.int32, device=dev_t)
    if nnz:
        with launch_scope(slot) as dev:
            launch(
                K.compact_kernel, dim=visible.numel(), inputs=[slot, N],
                outputs=[camera_ids, gaussian_ids, src], device=dev,
            )
    return camera_ids, gaussian_ids, src


def _pack_gather_impl(
    slot: Tensor,
    nnz: int,
    radii: Tensor,
    means2d: Tensor,
    depths: Tensor,
    conics: Tensor,
    opacities: Tensor,
    comps: Optional[Tensor],
    counts: Tensor,
    cum: Tensor,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    if slot.dtype != torch.int32 or cum.dtype != torch.int32 or counts.dtype != torch.int32:
        raise TypeError("pack_gather: slot, counts and cum must be int32")
    M, N = slot.shape[0], opacities.shape[-1]
    out = _pack_gather_buffers(nnz, means2d)
    if nnz:
        with launch_scope(slot) as dev:
            launch(
                K.pack_gather_kernel, dim=M,
                inputs=[slot, N, M // opacities.numel(), radii, means2d, depths, conics, opacities,
                        comps if comps is not None else dummy(float, dev), int(comps is not None), counts, cum],
                outputs=list(out),
                device=dev,
            )
    return out


def _pack_gather_fake(slot, nnz, radii, means2d, depths, conics, opacities, comps, counts, cum):
    return _pack_gather_buffers(nnz, means2d)


def _pack_gather_buffers(nnz: int, like: Tensor) -> tuple[Tensor, ...]:
    """camera_ids, gaussian_ids (int64), src (int32), radii, means2d, depths, conics, opacities,
    tile counts and tile scan (int32) of nnz packed entries, uninitialised."""
    f, i32, i64, f32 = like.new_empty, torch.int32, torch.int64, torch.float32
    return (f(nnz, dtype=i64), f(nnz, dtype=i64), f(nnz, dtype=i32), f((nnz, 2), dtype=i32), f((nnz, 2), dtype=f32),
            f(nnz, dtype=f32), f((nnz, 3), dtype=f32), f(nnz, dtype=f32), f(nnz, dtype=i32), f(nnz, dtype=i32))


def _pack_gather_setup(ctx, inputs, output):
    slot, nnz, radii, means2d, depths, conics, opacities, comps, counts, cum = inputs
    ctx.set_materialize_grads(False)  # six integer outputs: 36 B per entry of zeros otherwise
    ctx.nnz = nnz
    ctx.save_for_backward(slot, opacities, comps)


def _pack_gather_backward(ctx, v_cam, v_gid, v_src, v_radii, v_means2d, v_depths, v_conics, v_opac, v_counts, v_cum):
    slot, opacities, comps = ctx.saved_tensors
    nnz = ctx.nnz

    def grad(v, shape):
        return opacities.new_zeros(shape) if v is None else v.contiguous()

    g_means2d, g_depths, g_conics, g_opac, g_comps = _pack_gather_bwd_op(
        slot, opacities, comps, grad(v_means2d, (nnz, 2)), grad(v_depths, (nnz,)), grad(v_conics, (nnz, 3)),
        grad(v_opac, (nnz,)))
    return None, None, None, g_means2d, g_depths, g_conics, g_opac, (g_comps if comps is not None else None), None, None


def _pack_gather_bwd_impl(slot: Tensor, opacities: Tensor, comps: Optional[Tensor], v_means2d: Tensor,
                          v_depths: Tensor, v_conics: Tensor, v_opac: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Scatters packed gradients back to the dense entries (zero where not visible) and sums the
    opacities' over cameras (and the compensations')."""
    out = _pack_gather_bwd_fake(slot, opacities, comps, v_means2d, v_depths, v_conics, v_opac)
    g_means2d, g_depths, g_conics, g_opac, g_comps = out
    N = opacities.shape[-1]
    if opacities.numel():
        with launch_scope(slot) as dev:
            launch(
                K.scatter_packed_grad_kernel, dim=opacities.numel(),
                inputs=[slot, N, slot.shape[0] // opacities.numel(), opacities, comps if comps is not None else dummy(float, dev),
                        int(comps is not None), v_means2d, v_depths, v_conics, v_opac],
                outputs=[g_means2d, g_depths, g_conics, g_opac, g_comps if comps is not None else dummy(float, dev)],
                device=dev,
            )
    else:
        for g in out:
            g.zero_()
    return out


def _pack_gather_bwd_fake(slot, opacities, comps, v_means2d, v_depths, v_conics, v_opac):
    f, M = opacities.new_empty, slot.shape[0]
    return (f((M, 2)), f((M,)), f((M, 3)), torch.empty_like(opacities), f((M,) if comps is not None else (0,)))


_pack_gather_bwd_op = _ops.define_plain("splatkit::pack_gather_backward", _pack_gather_bwd_impl, _pack_gather_bwd_fake)


_pack_gather_op = _ops.define(
    "splatkit::pack_gather", _pack_gather_impl, _pack_gather_fake, _pack_gather_setup, _pack_gather_backward,
)


def pack_gather(slot: Tensor, nnz: int, radii: Tensor, means2d: Tensor, depths: Tensor, conics: Tensor,
                opacities: Tensor, comps: Optional[Tensor], counts: Tensor, cum: Tensor) -> tuple[Tensor, ...]:
    """Packs the visible entries of the dense [B, C, N] projection in one launch (differentiable).

    ``slot`` is the int32 inclusive scan of the flat visibility mask and ``nnz`` its last value;
    ``opacities`` are [B, N] (or [N]). Returns image ids (b * C + c) and gaussian_ids (within the
    batch; int64 [nnz]), the flat source index (int32), then per entry
    radii [nnz, 2], means2d [nnz, 2], depths, conics [nnz, 3], opacities (times the compensation
    when ``comps`` is given), tiles per entry and the inclusive tile-count scan (int32).
    """
    return _pack_gather_op(slot, nnz, radii.reshape(-1, 2), means2d.reshape(-1, 2), depths.reshape(-1),
                           conics.reshape(-1, 3), opacities.contiguous(),
                           None if comps is None else comps.reshape(-1), counts.reshape(-1), cum.reshape(-1))
