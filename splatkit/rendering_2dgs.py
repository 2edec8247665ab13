"""2D Gaussian splatting (surfels): gsplat 1.5.3's ``fully_fused_projection_2dgs``,
``rasterize_to_pixels_2dgs`` and ``rasterization_2dgs`` as differentiable torch ops over Warp
kernels (``splatkit.kernels.projection_2dgs`` and ``splatkit.kernels.composite_2dgs``), CPU and
CUDA. Binning is the 3DGS path's (``splatkit.tiles``).
"""

from __future__ import annotations

import math
from typing import Any, Literal, Optional

import torch
import torch.nn.functional as F
import warp as wp
from torch import Tensor

from splatkit import _checks, _ops
from splatkit._host_read import check_finite
from splatkit._warp import dummy, launch, launch_scope, launch_split, load_module, run_pieces, split_range
from splatkit.projection import SparseRows, check_sparse_grad
from splatkit.rendering import _validate
from splatkit.compositing import _check_ranges, _masked, check_tile_grid, deal, pack_intersections, use_tile_order
from splatkit.indices import check_pairs, pair_weights, walk_in_range
from splatkit.kernels import composite_2dgs as KC
from splatkit.kernels import projection_2dgs as KP
from splatkit.sh import spherical_harmonics
from splatkit.tiles import intersect, isect_offset_encode, offsets_and_order

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
DEPTH_MODES = ("expected", "median")

# --------------------------------------------------------------------------------------------
# projection
# --------------------------------------------------------------------------------------------


def _proj_fake(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip):
    e = (*means.shape[:-2], viewmats.shape[-3], means.shape[-2])
    f = means.new_empty
    return (f((*e, 2), dtype=torch.int32), f((*e, 2)), f(e), f((*e, 3, 3)), f((*e, 3)))


def _proj_impl(means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
               near_plane: float, far_plane: float, radius_clip: float) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """radii, means2d, depths, ray_transforms, normals, each [..., C, N, *] (every entry written)."""
    out = _proj_fake(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip)
    if out[2].numel():
        with launch_scope(means) as dev:
            launch(KP.projection_2dgs_kernel, dim=out[2].numel(),
                   inputs=[means, quats, scales, viewmats, Ks, means.shape[-2], viewmats.shape[-3], width, height,
                           near_plane, far_plane, radius_clip],
                   outputs=list(out), device=dev)
    return out


def _proj_setup(ctx, inputs, output):
    means, quats, scales, viewmats, Ks, *scalars = inputs
    ctx.scalars = tuple(scalars)
    ctx.set_materialize_grads(False)
    ctx.save_for_backward(means, quats, scales, viewmats, Ks)  # the backward recomputes each entry


def _zeros_if_none(v: Optional[Tensor], shape: tuple, like: Tensor) -> Tensor:
    return like.new_zeros(shape) if v is None else v.contiguous()


def _proj_backward(ctx, v_radii, v_means2d, v_depths, v_rts, v_normals):
    means, quats, scales, viewmats, Ks = ctx.saved_tensors
    e = (*means.shape[:-2], viewmats.shape[-3], means.shape[-2])
    need_vm = bool(ctx.needs_input_grad[3])
    g_means, g_quats, g_scales, g_viewmats = _proj_bwd_op(
        means, quats, scales, viewmats, Ks, _zeros_if_none(v_means2d, (*e, 2), means),
        _zeros_if_none(v_depths, e, means), _zeros_if_none(v_rts, (*e, 3, 3), means),
        _zeros_if_none(v_normals, (*e, 3), means), *ctx.scalars, need_vm, None)
    return g_means, g_quats, g_scales, (g_viewmats if need_vm else None), None, None, None, None, None, None


def _proj_bwd_impl(means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor, v_means2d: Tensor,
                   v_depths: Tensor, v_rts: Tensor, v_normals: Tensor, width: int, height: int, near_plane: float,
                   far_plane: float, radius_clip: float, need_viewmats: bool,
                   slot: Optional[Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Gradients of means, quats, scales (and viewmats) from those of the dense outputs, or with
    ``slot`` (the packed pass's scan) of the packed [nnz] outputs."""
    g_means, g_quats, g_scales, g_viewmats = _proj_bwd_fake(means, quats, scales, viewmats, Ks, v_means2d, v_depths,
                                                            v_rts, v_normals, width, height, near_plane, far_plane,
                                                            radius_clip, need_viewmats, slot)
    if need_viewmats:
        g_viewmats.zero_()
    if means.numel():
        with launch_scope(means) as dev:
            launch(KP.projection_2dgs_bwd_kernel, dim=means.numel() // 3,
                   inputs=[means, quats, scales, viewmats, Ks, means.shape[-2], viewmats.shape[-3], width, height,
                           near_plane, far_plane, radius_clip, int(need_viewmats), int(slot is not None),
                           slot if slot is not None else dummy(wp.int32, dev), v_means2d, v_depths, v_rts, v_normals],
                   outputs=[g_means, g_quats, g_scales, g_viewmats if need_viewmats else dummy(wp.mat44, dev)],
                   device=dev)
    else:
        for g in (g_means, g_quats, g_scales):
            g.zero_()
    return g_means, g_quats, g_scales, g_viewmats


def _proj_bwd_fake(means, quats, scales, viewmats, Ks, v_means2d, v_depths, v_rts, v_normals, width, height, near_plane,
                   far_plane, radius_clip, need_viewmats, slot):
    return (torch.empty_like(means), torch.empty_like(quats), torch.empty_like(scales),
            torch.empty_like(viewmats) if need_viewmats else means.new_empty((0,)))


_proj_bwd_op = _ops.define_plain("splatkit::projection_2dgs_backward", _proj_bwd_impl, _proj_bwd_fake)
_proj_op = _ops.define("splatkit::projection_2dgs", _proj_impl, _proj_fake, _proj_setup, _proj_backward)


def _projection_inputs(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip, eps2d,
                       opacities=None):
    """Shapes, dtypes, devices and settings (finiteness: each caller's one host read)."""
    if quats is None or scales is None:
        raise ValueError("quats, scales: both are required for 2D Gaussians")
    lead, C, N = _checks.projection_inputs(means, None, quats, scales, opacities, viewmats, Ks, finite=False)
    width, height = _checks.image_size(width, height)
    near_plane, far_plane, radius_clip, _ = _checks.planes(near_plane, far_plane, radius_clip, eps2d)
    return lead, C, N, width, height, near_plane, far_plane, radius_clip


def _visibility_fake(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip):
    return means.new_empty((*means.shape[:-2], viewmats.shape[-3], means.shape[-2]), dtype=torch.int32)


def _visibility_impl(means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor, width: int,
                     height: int, near_plane: float, far_plane: float, radius_clip: float) -> Tensor:
    """The packed path's first pass: an int32 visibility flag per (batch, camera, Gaussian) entry."""
    vis = _visibility_fake(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip)
    if vis.numel():
        with launch_scope(means) as dev:
            launch_split(KP.visibility_2dgs_kernel, vis.numel(),
                         [means, quats, scales, viewmats, Ks, means.shape[-2], viewmats.shape[-3], width, height,
                          near_plane, far_plane, radius_clip], [vis], dev)
    return vis


_visibility_op = _ops.define_plain("splatkit::projection_2dgs_visibility", _visibility_impl, _visibility_fake)


def _packed_fake(means, quats, scales, viewmats, Ks, slot, nnz, width, height, near_plane, far_plane, radius_clip):
    f = means.new_empty
    return (f(nnz, dtype=torch.int64), f((nnz, 2), dtype=torch.int32), f((nnz, 2)), f(nnz), f((nnz, 3, 3)),
            f((nnz, 3)))


def _packed_impl(means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor, slot: Tensor, nnz: int,
                 width: int, height: int, near_plane: float, far_plane: float,
                 radius_clip: float) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The second pass: flat entry ids (int64), radii, means2d, depths, ray_transforms and
    normals of the ``nnz`` entries that ``slot`` (the inclusive scan of the visibility) keeps."""
    out = _packed_fake(means, quats, scales, viewmats, Ks, slot, nnz, width, height, near_plane, far_plane, radius_clip)
    if nnz:
        with launch_scope(means) as dev:
            launch_split(KP.packed_2dgs_kernel, slot.shape[0],
                         [means, quats, scales, viewmats, Ks, means.shape[-2], viewmats.shape[-3], width, height,
                          near_plane, far_plane, radius_clip, slot], list(out), dev)
    return out


def _packed_setup(ctx, inputs, output):
    means, quats, scales, viewmats, Ks, slot, nnz, *scalars = inputs
    ctx.scalars, ctx.nnz = tuple(scalars), nnz
    ctx.set_materialize_grads(False)
    ctx.save_for_backward(means, quats, scales, viewmats, Ks, slot)  # nothing else of size [..., C, N]


def _packed_backward(ctx, v_ids, v_radii, v_means2d, v_depths, v_rts, v_normals):
    means, quats, scales, viewmats, Ks, slot = ctx.saved_tensors
    nnz = ctx.nnz
    need_vm = bool(ctx.needs_input_grad[3])
    # the dense backward kernel reading the [nnz] gradients through the scan
    g_means, g_quats, g_scales, g_viewmats = _proj_bwd_op(
        means, quats, scales, viewmats, Ks, _zeros_if_none(v_means2d, (nnz, 2), means),
        _zeros_if_none(v_depths, (nnz,), means), _zeros_if_none(v_rts, (nnz, 3, 3), means),
        _zeros_if_none(v_normals, (nnz, 3), means), *ctx.scalars, need_vm, slot)
    return (g_means, g_quats, g_scales, (g_viewmats if need_vm else None), None, None, None, None, None, None, None,
            None)


_packed_op = _ops.define("splatkit::packed_projection_2dgs", _packed_impl, _packed_fake, _packed_setup,
                         _packed_backward)


def _packed_projection(means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor, width: int,
                       height: int, near_plane: float, far_plane: float, radius_clip: float,
                       sparse_grad: bool = False) -> tuple[Tensor, ...]:
    """The packed projection in two passes, as gsplat's: the visibility of every (batch, camera,
    Gaussian) entry and its scan, then only the nnz surviving entries are computed and stored (one
    host read: nnz). Returns batch, camera and Gaussian ids [nnz] (int64, in that order), then
    radii, means2d, depths, ray_transforms and normals at those entries (inputs validated, contiguous)."""
    C, N = viewmats.shape[-3], means.shape[-2]
    vis = _visibility_op(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip)
    slot = torch.cumsum(vis.reshape(-1), 0, dtype=torch.int32)
    del vis
    nnz = int(slot[-1]) if slot.numel() else 0
    if sparse_grad:  # gsplat's: means, quats and scales get sparse gradients over the visible surfels
        rows = SparseRows()
        rows.set_visible(slot, N)
        means, quats, scales = (rows.wrap(t) for t in (means, quats, scales))
    ids, *out = _packed_op(means, quats, scales, viewmats, Ks, slot, nnz, width, height, near_plane, far_plane,
                           radius_clip)
    return (ids // (C * N), (ids // N) % C, ids % N, *out)


def fully_fused_projection_2dgs(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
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
) -> tuple[Tensor, ...]:
    """Projects 2D Gaussians (surfels) into each camera (gsplat 1.5.3 semantics).

    Args:
        means: [..., N, 3] centres (world units). quats: [..., N, 4] wxyz rotations (normalised
        inside); the surfel lies in the plane of the rotation's first two axes. scales: [..., N, 3]
        standard deviations along those axes (the third is not used). viewmats: [..., C, 4, 4]
        world-to-camera (OpenCV axes). Ks: [..., C, 3, 3] pinhole intrinsics (fx, fy, cx, cy
        read). width, height: image size (pixels). eps2d: accepted, not used (as gsplat's).
        near_plane, far_plane: camera-z range kept, exclusive. radius_clip: drop surfels whose
        pixel radii are both <= this. packed: return only the visible (camera, surfel) pairs,
        computed in two passes as gsplat's (a visibility flag per pair, then only the nnz
        survivors).
        sparse_grad: with packed (no batch dims), the gradients of means, quats and scales come
        back as sparse COO tensors over the visible surfels, as gsplat's.

    Returns:
        Unpacked: (radii [..., C, N, 2] int32, means2d [..., C, N, 2], depths [..., C, N] (camera
        z), ray_transforms [..., C, N, 3, 3] (``K [s0 R r0 | s1 R r1 | p]``: pixel homogeneous
        coordinates of the surfel's (u, v, 1)), normals [..., C, N, 3] (camera space, flipped to
        face the camera)); culled entries have radii 0 and zeros elsewhere. Packed: (batch_ids,
        camera_ids, gaussian_ids [nnz] int64, then the same five at the visible pairs, [nnz, *]).
    """
    lead, C, N, width, height, near_plane, far_plane, radius_clip = _projection_inputs(
        means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip, eps2d)
    check_finite({"means": means, "quats": quats, "scales": scales, "viewmats": viewmats, "Ks": Ks})
    check_sparse_grad(sparse_grad, packed, lead)
    args = (means.contiguous(), quats.contiguous(), scales.contiguous(), viewmats.contiguous(), Ks.contiguous(),
            width, height, near_plane, far_plane, radius_clip)
    return _packed_projection(*args, sparse_grad=sparse_grad) if packed else _proj_op(*args)


# --------------------------------------------------------------------------------------------
# compositing
# --------------------------------------------------------------------------------------------


def _padded(x: Tensor, width: int) -> Tensor:
    """[R, D] -> contiguous [R, width] (zero-padded)."""
    if x.shape[-1] == width:
        return x.contiguous()
    return F.pad(x, (0, width - x.shape[-1]))


class _Launch:
    """The arguments shared by the forward and backward compositing launches of one call."""

    def __init__(self, means2d, rts, colors, opacities, normals, backgrounds, tile_offsets, tile_order, flatten_ids,
                 width, height, tile_size, dev):
        I, th, tw = tile_offsets.shape
        self.dev, self.I, self.n_feat = dev, I, colors.shape[-1]
        # a register variant for narrow colours: rows zero-padded to its width
        self.ch = KC.chunk_for(self.n_feat)
        self.stride = self.ch or self.n_feat
        self.fwd, self.bwd = KC.composite_2dgs_kernels(self.ch, dev.is_cpu)
        colors = _padded(colors, self.stride)
        backgrounds = None if backgrounds is None else _padded(backgrounds, self.stride)
        self.threads = I * th * tw * tile_size * tile_size
        self.pieces = split_range(self.threads, dev)
        order = None
        if tile_order is not None:
            order = deal(tile_order, len(self.pieces)) if dev.is_cpu else tile_order
        self.args = [
            means2d, rts, colors, opacities, normals,
            backgrounds if backgrounds is not None else dummy(float, dev), int(backgrounds is not None),
            tile_offsets, order if order is not None else dummy(wp.int32, dev), int(order is not None),
            flatten_ids if flatten_ids.numel() else dummy(wp.int32, dev),
            pack_intersections(KC.pack_surfels, flatten_ids, [rts, means2d, opacities], dev, dev.is_cpu),
            flatten_ids.shape[0],
            width, height, tile_size, tw, th * tw, self.n_feat,
        ]

    def run(self, kernel, outputs_for) -> None:
        if self.dev.is_cpu:
            load_module(kernel.module, self.dev)
        outs = [outputs_for(p) for p in range(len(self.pieces))]

        def piece(p: int, offset: int, count: int) -> None:
            launch(kernel, dim=count, inputs=self.args + [offset] + outs[p], device=self.dev)

        run_pieces(piece, self.pieces)


def _comp_fake(means2d, rts, colors, opacities, normals, densify, backgrounds, tile_offsets, tile_order, flatten_ids,
               width, height, tile_size, absgrad_sink):
    I = tile_offsets.shape[0]
    f = means2d.new_empty
    px = (I, height, width)
    return (f((*px, colors.shape[-1])), f((*px, 1)), f((*px, 3)), f((*px, 1)), f((*px, 1)),
            f(px, dtype=torch.int32), f(px, dtype=torch.int32))


def _comp_impl(means2d: Tensor, rts: Tensor, colors: Tensor, opacities: Tensor, normals: Tensor, densify: Tensor,
               backgrounds: Optional[Tensor], tile_offsets: Tensor, tile_order: Optional[Tensor], flatten_ids: Tensor,
               width: int, height: int, tile_size: int, absgrad_sink: Optional[Tensor],
               ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """render [I, H, W, D], alphas, normals [.., 3], distortion, median depth, last and median ids."""
    out = _comp_fake(means2d, rts, colors, opacities, normals, densify, backgrounds, tile_offsets, tile_order,
                     flatten_ids, width, height, tile_size, absgrad_sink)
    with launch_scope(means2d) as dev:
        L = _Launch(means2d, rts, colors, opacities, normals, backgrounds, tile_offsets, tile_order, flatten_ids,
                    width, height, tile_size, dev)
        L.run(L.fwd, lambda p: list(out))
    return out


_COMP_INPUTS = ("means2d", "rts", "colors", "opacities", "normals", "densify", "backgrounds", "tile_offsets",
                "tile_order", "flatten_ids", "width", "height", "tile_size", "absgrad_sink")


def _comp_setup(ctx, inputs, output):
    x = dict(zip(_COMP_INPUTS, inputs))
    ctx.scalars = (x["width"], x["height"], x["tile_size"])
    ctx.want_abs = x["absgrad_sink"] is not None
    ctx.set_materialize_grads(False)
    render, alphas, _, _, _, last_ids, median_ids = output
    ctx.save_for_backward(*(x[k] for k in _COMP_INPUTS[:10]), render, alphas, last_ids, median_ids)


def _comp_backward(ctx, v_render, v_alphas, v_normals, v_distort, v_median, _v_last, _v_med_ids):
    (means2d, rts, colors, opacities, normals, densify, backgrounds, tile_offsets, tile_order, flatten_ids,
     render, alphas, last_ids, median_ids) = ctx.saved_tensors
    g_means2d, g_rts, g_colors, g_opac, g_normals, g_abs = _comp_bwd_op(
        means2d, rts, colors, opacities, normals, backgrounds, tile_offsets, tile_order, flatten_ids, render, alphas,
        last_ids, median_ids, _zeros_if_none(v_render, render.shape, render), _zeros_if_none(v_alphas, alphas.shape, alphas),
        _zeros_if_none(v_normals, render.shape[:-1] + (3,), render), _zeros_if_none(v_distort, alphas.shape, alphas),
        _zeros_if_none(v_median, alphas.shape, alphas), *ctx.scalars, ctx.want_abs)
    # gsplat's densification gradient: d loss / d (T02, T12), times the depth T22
    g_densify = torch.stack([g_rts[:, 0, 2], g_rts[:, 1, 2]], -1) * rts[:, 2, 2, None]
    g_bg = None
    if backgrounds is not None and ctx.needs_input_grad[_COMP_INPUTS.index("backgrounds")] and v_render is not None:
        g_bg = (v_render * (1.0 - alphas)).sum(dim=(1, 2))
    return (g_means2d, g_rts, g_colors, g_opac, g_normals, g_densify, g_bg, None, None, None, None, None, None,
            g_abs if ctx.want_abs else None)


def _comp_bwd_impl(means2d: Tensor, rts: Tensor, colors: Tensor, opacities: Tensor, normals: Tensor,
                   backgrounds: Optional[Tensor], tile_offsets: Tensor, tile_order: Optional[Tensor], flatten_ids: Tensor,
                   render: Tensor, alphas: Tensor, last_ids: Tensor, median_ids: Tensor, v_render: Tensor,
                   v_alphas: Tensor, v_normals: Tensor, v_distort: Tensor, v_median: Tensor, width: int, height: int,
                   tile_size: int, want_abs: bool) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients of means2d, ray transforms, colours, opacities, normals and |means2d| ([0] unless asked)."""
    G, dev_t = means2d.shape[0], means2d.device
    grads: list[list[Tensor]] = []
    with launch_scope(means2d) as dev:
        L = _Launch(means2d, rts, colors, opacities, normals, backgrounds, tile_offsets, tile_order, flatten_ids,
                    width, height, tile_size, dev)
        shapes = [(G, 2), (G, 3, 3), (G, L.stride), (G,), (G, 3), (G, 2) if want_abs else None]
        unused = dummy(wp.vec2, dev)

        def new_buffers() -> list[Tensor]:
            return [torch.zeros(s, device=dev_t) if s else unused for s in shapes]

        def outputs_for(p: int) -> list:
            grads.append(new_buffers())  # CPU threads each get their own (plain read-modify-write atomics)
            return [render, alphas, last_ids, median_ids, v_render, v_alphas, v_normals, v_distort, v_median,
                    int(want_abs), *grads[p]]

        L.run(L.bwd, outputs_for)
    total = grads[0] if grads else new_buffers()
    for extra in grads[1:]:
        for a, b, s in zip(total, extra, shapes):
            if s:
                a += b
    if not want_abs:
        total[-1] = means2d.new_empty((0,))
    if L.stride != colors.shape[-1]:
        total[2] = total[2][:, : colors.shape[-1]].contiguous()
    return tuple(total)


def _comp_bwd_fake(means2d, rts, colors, opacities, normals, backgrounds, tile_offsets, tile_order, flatten_ids, render,
                   alphas, last_ids, median_ids, v_render, v_alphas, v_normals, v_distort, v_median, width, height,
                   tile_size, want_abs):
    G, f = means2d.shape[0], means2d.new_empty
    return (f((G, 2)), f((G, 3, 3)), f(colors.shape), f((G,)), f((G, 3)), f((G, 2)) if want_abs else f((0,)))


_comp_bwd_op = _ops.define_plain("splatkit::composite_2dgs_backward", _comp_bwd_impl, _comp_bwd_fake)
_comp_op = _ops.define("splatkit::composite_2dgs", _comp_impl, _comp_fake, _comp_setup, _comp_backward)


def _check_extents(images: int, height: int, width: int, channels: int, rows: int) -> None:
    """Refuses renders whose flat buffers the kernels' int32 indices cannot reach: the per-pixel
    outputs (``channels``, and the 3 of the normals) and the colour rows (padded to a register width)."""
    _checks.int32_extent("width, height", f"{images} images x {height} x {width} x {max(channels, 3)} channels",
                         images * height * width * max(channels, 3))
    _checks.int32_extent("colors", f"{rows} rows x {channels} (+ padding) channels", rows * (channels + 63))


def _composite(means2d: Tensor, rts: Tensor, colors: Tensor, opacities: Tensor, normals: Tensor, densify: Tensor,
               backgrounds: Optional[Tensor], tile_offsets: Tensor, flatten_ids: Tensor, width: int, height: int,
               tile_size: int, absgrad_of: Optional[Tensor] = None, tile_order: Optional[Tensor] = None):
    """The compositing op over flat entries ([G, *]; ``tile_offsets`` [I, th, tw])."""
    _check_extents(tile_offsets.shape[0], height, width, colors.shape[-1], colors.shape[0])
    sink = None
    if absgrad_of is not None and torch.is_grad_enabled():
        # |d loss / d means2d| arrives as the "gradient" of this leaf; the hook moves it onto the
        # caller's tensor as ``.absgrad`` (where gsplat's strategies read it)
        sink = torch.zeros(means2d.shape, device=means2d.device, requires_grad=True)

        def _store(g: Tensor, target: Tensor = absgrad_of) -> None:
            target.absgrad = g.reshape(target.shape)

        sink.register_hook(_store)
    return _comp_op(means2d.contiguous(), rts.contiguous(), colors.contiguous(), opacities.contiguous(),
                    normals.contiguous(), densify.contiguous(), None if backgrounds is None else backgrounds.contiguous(),
                    tile_offsets.contiguous(), None if tile_order is None else tile_order.contiguous(),
                    flatten_ids.contiguous(), int(width), int(height), int(tile_size), sink)


def rasterize_to_pixels_2dgs(
    means2d: Tensor,
    ray_transforms: Tensor,
    colors: Tensor,
    opacities: Tensor,
    normals: Tensor,
    densify: Tensor,
    image_width: int,
    image_height: int,
    tile_size: int,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
    backgrounds: Optional[Tensor] = None,
    masks: Optional[Tensor] = None,
    packed: bool = False,
    absgrad: bool = False,
    distloss: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Composites projected surfels into images (gsplat 1.5.3 semantics).

    Args:
        means2d: [..., N, 2] or packed [nnz, 2] pixel means. ray_transforms: [..., N, 3, 3] or
        [nnz, 3, 3] from :func:`fully_fused_projection_2dgs`. colors: [..., N, D] or [nnz, D], any
        D >= 1; the last channel is read as depth by the distortion and median maps. opacities:
        [..., N] or [nnz]. normals: [..., N, 3] or [nnz, 3] camera-space normals. densify:
        [..., N, 2] or [nnz, 2], any values (zeros, ``requires_grad``): its gradient is gsplat's
        densification signal d loss / d (T02, T12) times the depth. image_width, image_height,
        tile_size: pixels. isect_offsets: int32 [..., th, tw], flatten_ids: int32 [n_isects] (from
        ``isect_offset_encode`` / ``isect_tiles``). backgrounds: [..., D] or None. masks: bool
        [..., th, tw] or None: tiles where False render the background and zeros elsewhere.
        packed: inputs packed. absgrad: also write |d loss / d means2d| (summed per pixel) to
        ``means2d.absgrad`` on backward. distloss: accepted; the distortion is always rendered
        and differentiable (as gsplat's).

    Returns:
        (render_colors [..., H, W, D], render_alphas [..., H, W, 1], render_normals
        [..., H, W, 3] (camera space), render_distort [..., H, W, 1], render_median [..., H, W, 1]).
    """
    image_width, image_height = _checks.image_size(image_width, image_height)
    tile_size = _checks.integer("tile_size", tile_size)
    th, tw = check_tile_grid(isect_offsets, flatten_ids, None, tile_size, image_width, image_height)
    if packed:
        _checks.tensor("means2d", means2d, (None, 2), finite=False)
    else:
        _checks.tensor("means2d", means2d, (..., None, 2), finite=False)
    lead = tuple(means2d.shape[:-1])
    _checks.tensor("ray_transforms", ray_transforms, lead + (3, 3), finite=False)
    _checks.tensor("colors", colors, lead + (None,), finite=False)
    _checks.tensor("opacities", opacities, lead, finite=False)
    _checks.tensor("normals", normals, lead + (3,), finite=False)
    _checks.tensor("densify", densify, lead + (2,), finite=False)
    image_dims = tuple(isect_offsets.shape[:-2])
    if not packed and image_dims != lead[:-1]:
        raise ValueError(f"isect_offsets: expected leading shape {list(lead[:-1])} like means2d, got {list(image_dims)}")
    d = colors.shape[-1]
    if d < 1:
        raise ValueError("colors: expected at least one channel, got D = 0")
    if backgrounds is not None:
        _checks.tensor("backgrounds", backgrounds, image_dims + (d,), finite=False)
    _checks.same_device(means2d=means2d, ray_transforms=ray_transforms, colors=colors, opacities=opacities,
                        normals=normals, densify=densify, isect_offsets=isect_offsets, flatten_ids=flatten_ids,
                        backgrounds=backgrounds)
    check_finite({"means2d": means2d, "ray_transforms": ray_transforms, "colors": colors, "opacities": opacities,
                  "normals": normals, "densify": densify, "backgrounds": backgrounds})
    _check_ranges(isect_offsets, flatten_ids, math.prod(lead))
    if masks is not None:
        _checks.tensor("masks", masks, tuple(isect_offsets.shape), dtype=torch.bool)
        _checks.same_device(masks=masks, isect_offsets=isect_offsets)
        isect_offsets, flatten_ids = _masked(isect_offsets, flatten_ids, masks)
    I = math.prod(image_dims)
    render, alphas, nrm, dist, med, _, _ = _composite(
        means2d.reshape(-1, 2), ray_transforms.reshape(-1, 3, 3), colors.reshape(-1, d), opacities.reshape(-1),
        normals.reshape(-1, 3), densify.reshape(-1, 2), None if backgrounds is None else backgrounds.reshape(I, d),
        isect_offsets.reshape(I, th, tw), flatten_ids, image_width, image_height, tile_size,
        absgrad_of=means2d if absgrad else None)
    px = (*image_dims, image_height, image_width)
    return (render.reshape(*px, d), alphas.reshape(*px, 1), nrm.reshape(*px, 3), dist.reshape(*px, 1),
            med.reshape(*px, 1))


# --------------------------------------------------------------------------------------------
# per-pixel indices and compositing over them
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def rasterize_to_indices_in_range_2dgs(
    range_start: int,
    range_end: int,
    transmittances: Tensor,
    means2d: Tensor,
    ray_transforms: Tensor,
    opacities: Tensor,
    image_width: int,
    image_height: int,
    tile_size: int,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """The (surfel, pixel, image) pairs that 2DGS compositing blends, near to far (gsplat 1.5.3).

    As :func:`splatkit.rasterize_to_indices_in_range` with the surfel weights of
    :func:`rasterize_to_pixels_2dgs`: each tile's sorted intersections in batches of
    ``tile_size**2``, batches ``[range_start, range_end)`` walked from ``transmittances``
    [..., H, W]. means2d [..., N, 2], ray_transforms [..., N, 3, 3], opacities [..., N]
    (unpacked); isect_offsets int32 [..., th, tw], flatten_ids int32 [n_isects].

    Returns:
        gaussian_ids [M] (within the image's N), pixel_ids [M] (row-major) and image_ids [M]
        (flat over the leading dims), int64, ordered by image, pixel, then depth.
    """
    image_width, image_height = _checks.image_size(image_width, image_height)
    tile_size = _checks.integer("tile_size", tile_size)
    range_start = _checks.integer("range_start", int(range_start) if isinstance(range_start, float) else range_start, 0)
    range_end = _checks.integer("range_end", int(min(range_end, 2**62)) if isinstance(range_end, float) else range_end, 0)
    _checks.tensor("means2d", means2d, (..., None, 2))
    lead = tuple(means2d.shape[:-1])
    image_dims = lead[:-1]
    _checks.tensor("ray_transforms", ray_transforms, lead + (3, 3))
    _checks.tensor("opacities", opacities, lead)
    _checks.tensor("transmittances", transmittances, image_dims + (image_height, image_width))
    th, tw = check_tile_grid(isect_offsets, flatten_ids, image_dims, tile_size, image_width, image_height)
    _checks.same_device(transmittances=transmittances, means2d=means2d, ray_transforms=ray_transforms,
                        opacities=opacities, isect_offsets=isect_offsets, flatten_ids=flatten_ids)
    _check_ranges(isect_offsets, flatten_ids, math.prod(lead))
    I, N = math.prod(image_dims), lead[-1]
    args = [image_width, image_height, tile_size, tw, th, means2d.contiguous(), ray_transforms.contiguous(),
            opacities.contiguous(), isect_offsets.contiguous(), flatten_ids.contiguous(), transmittances.contiguous()]
    return walk_in_range(KC.indices_in_range_2dgs_kernel, range_start, range_end, N, args,
                         I * image_height * image_width, flatten_ids.numel(), tile_size, image_height * image_width,
                         means2d)


def accumulate_2dgs(
    means2d: Tensor,
    ray_transforms: Tensor,
    opacities: Tensor,
    colors: Tensor,
    normals: Tensor,
    gaussian_ids: Tensor,
    pixel_ids: Tensor,
    image_ids: Tensor,
    image_width: int,
    image_height: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """2DGS alpha compositing over given (surfel, pixel, image) pairs in plain torch (gsplat
    1.5.3's ``accumulate_2dgs``, without its nerfacc dependency); differentiable by autograd.

    The pairs of one pixel must be contiguous and ordered near to far, as
    :func:`rasterize_to_indices_in_range_2dgs` returns them. means2d [..., N, 2], ray_transforms
    [..., N, 3, 3], opacities [..., N], colors [..., N, D], normals [..., N, 3]; ids int64 [M].

    Returns:
        renders [..., H, W, D], alphas [..., H, W, 1] and normals [..., H, W, 3].
    """
    image_width, image_height = _checks.image_size(image_width, image_height)
    _checks.tensor("means2d", means2d, (..., None, 2), dtype=None)
    lead = tuple(means2d.shape[:-1])
    image_dims, N = lead[:-1], lead[-1]
    _checks.tensor("ray_transforms", ray_transforms, lead + (3, 3), dtype=None)
    _checks.tensor("opacities", opacities, lead, dtype=None)
    _checks.tensor("colors", colors, lead + (None,), dtype=None)
    _checks.tensor("normals", normals, lead + (3,), dtype=None)
    check_pairs(gaussian_ids, pixel_ids, image_ids)
    I, D, hw = math.prod(image_dims), colors.shape[-1], image_height * image_width
    rows = image_ids * N + gaussian_ids
    px = (pixel_ids % image_width).to(means2d.dtype) + 0.5
    py = (pixel_ids // image_width).to(means2d.dtype) + 0.5
    M = ray_transforms.reshape(-1, 3, 3)[rows]
    h_u = px[:, None] * M[:, 2] - M[:, 0]
    h_v = py[:, None] * M[:, 2] - M[:, 1]
    cr = torch.linalg.cross(h_u, h_v)
    w3 = (cr[:, 0] / cr[:, 2]) ** 2 + (cr[:, 1] / cr[:, 2]) ** 2
    delta = torch.stack([px, py], -1) - means2d.reshape(-1, 2)[rows]
    w2 = 2.0 * (delta**2).sum(-1)
    alpha = torch.clamp_max(opacities.reshape(-1)[rows] * torch.exp(-0.5 * torch.minimum(w3, w2)), 0.999)
    ray = image_ids * hw + pixel_ids
    weights = pair_weights(alpha, ray)
    renders = torch.zeros(I * hw, D, dtype=colors.dtype, device=colors.device).index_add(
        0, ray, weights[:, None] * colors.reshape(-1, D)[rows])
    alphas = torch.zeros(I * hw, dtype=weights.dtype, device=weights.device).index_add(0, ray, weights)
    nrm = torch.zeros(I * hw, 3, dtype=normals.dtype, device=normals.device).index_add(
        0, ray, weights[:, None] * normals.reshape(-1, 3)[rows])
    px_shape = (*image_dims, image_height, image_width)
    return renders.reshape(*px_shape, D), alphas.reshape(*px_shape, 1), nrm.reshape(*px_shape, 3)


# --------------------------------------------------------------------------------------------
# depth maps to points and normals (gsplat.utils)
# --------------------------------------------------------------------------------------------


def depth_to_points(depths: Tensor, camtoworlds: Tensor, Ks: Tensor, z_depth: bool = True) -> Tensor:
    """World points [..., H, W, 3] of depth maps [..., H, W, 1] seen by cameras (camera-to-world
    [..., 4, 4], intrinsics [..., 3, 3]) through pixel centres; ``z_depth``: depth along the
    optical axis, else along the ray (gsplat.utils semantics)."""
    _checks.tensor("depths", depths, (..., None, None, 1), dtype=None, finite=False)
    _checks.tensor("camtoworlds", camtoworlds, tuple(depths.shape[:-3]) + (4, 4), dtype=None, finite=False)
    _checks.tensor("Ks", Ks, tuple(depths.shape[:-3]) + (3, 3), dtype=None, finite=False)
    height, width = depths.shape[-3:-1]
    y, x = torch.meshgrid(torch.arange(height, device=depths.device, dtype=depths.dtype),
                          torch.arange(width, device=depths.device, dtype=depths.dtype), indexing="ij")
    fx, fy = Ks[..., 0, 0, None, None], Ks[..., 1, 1, None, None]
    cx, cy = Ks[..., 0, 2, None, None], Ks[..., 1, 2, None, None]
    dirs = torch.stack([(x - cx + 0.5) / fx, (y - cy + 0.5) / fy, torch.ones_like(x - cx)], -1)
    dirs = torch.einsum("...ij,...hwj->...hwi", camtoworlds[..., :3, :3], dirs)
    if not z_depth:
        dirs = F.normalize(dirs, dim=-1)
    return camtoworlds[..., None, None, :3, 3] + depths * dirs


def depth_to_normal(depths: Tensor, camtoworlds: Tensor, Ks: Tensor, z_depth: bool = True) -> Tensor:
    """World-space surface normals [..., H, W, 3] of depth maps [..., H, W, 1]: the normalised
    cross product of the points' central differences down and across (one-pixel border zero)."""
    points = depth_to_points(depths, camtoworlds, Ks, z_depth)
    dx = points[..., 2:, 1:-1, :] - points[..., :-2, 1:-1, :]
    dy = points[..., 1:-1, 2:, :] - points[..., 1:-1, :-2, :]
    normals = F.normalize(torch.cross(dx, dy, dim=-1), dim=-1)
    return F.pad(normals, (0, 0, 1, 1, 1, 1), value=0.0)


# --------------------------------------------------------------------------------------------
# rasterization_2dgs
# --------------------------------------------------------------------------------------------


def rasterization_2dgs(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = False,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: Literal["RGB", "D", "ED", "RGB+D", "RGB+ED"] = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    distloss: bool = False,
    depth_mode: Literal["expected", "median"] = "expected",
) -> tuple[Tensor, Tensor, Tensor, Optional[Tensor], Tensor, Tensor, dict[str, Any]]:
    """Renders 2D Gaussians (surfels) into C images: the drop-in for gsplat 1.5.3's
    ``rasterization_2dgs`` (same arguments, defaults, returns and meta).

    Args:
        means [..., N, 3], quats [..., N, 4] (wxyz, normalised inside), scales [..., N, 3] (the
        third unused), opacities [..., N]; colors [..., (C,) N, D] features or, with
        ``sh_degree``, SH coefficients [..., (C,) N, K, 3]; viewmats [..., C, 4, 4]
        (world-to-camera, OpenCV); Ks [..., C, 3, 3]; width, height (pixels). near_plane,
        far_plane, radius_clip, eps2d (unused, as gsplat's), sh_degree, packed, tile_size,
        backgrounds [..., C, D], render_mode ("RGB", "D", "ED", "RGB+D", "RGB+ED"), sparse_grad
        (accepted; gradients are dense), absgrad (``meta["means2d"].absgrad``), distloss (needs a
        depth render mode), depth_mode ("expected" or "median": the depth the surface normals are
        taken from).

    Returns:
        (render_colors [..., C, H, W, X] (X = D, 1 or D + 1 by mode), render_alphas
        [..., C, H, W, 1], render_normals [..., C, H, W, 3] (world space), surf_normals (normals of
        the rendered depth, world space, [..., C, H, W, 3] with gsplat's ``squeeze(0)``: [H, W, 3]
        for one camera and no batch dims; None unless the mode is "RGB+D" or "RGB+ED"),
        render_distort [..., C, H, W, 1], render_median [..., C, H, W, 1] (the last rendered
        channel: the depth in depth modes), meta). ``meta["gradient_2dgs"]`` is the densify
        tensor whose ``.grad`` gsplat's strategies read.
    """
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode: expected one of {RENDER_MODES}, got {render_mode!r}")
    if depth_mode not in DEPTH_MODES:
        raise ValueError(f"depth_mode: expected one of {DEPTH_MODES}, got {depth_mode!r}")
    if distloss and render_mode == "RGB":
        raise ValueError("distloss: requires depth rendering (render_mode 'D', 'ED', 'RGB+D' or 'RGB+ED'), got 'RGB'")
    tile_size = _checks.integer("tile_size", tile_size)
    lead, C, N, n_feat = _validate(means, quats, scales, opacities, colors, viewmats, Ks, sh_degree, None, backgrounds,
                                   render_mode, "classic", tile_size, 32)
    _, _, _, width, height, near_plane, far_plane, radius_clip = _projection_inputs(
        means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip, eps2d, opacities)
    n_out = n_feat + (1 if render_mode != "RGB" else 0)
    check_sparse_grad(sparse_grad, packed, lead)
    _check_extents(math.prod(lead) * C, height, width, n_out, math.prod(lead) * C * N)  # (before anything is allocated)
    B, I = math.prod(lead), math.prod(lead) * C
    dev = means.device

    args = (means.contiguous(), quats.contiguous(), scales.contiguous(), viewmats.contiguous(), Ks.contiguous(),
            width, height, near_plane, far_plane, radius_clip)
    shared = colors.dim() == len(lead) + (2 if sh_degree is None else 3)  # not per camera
    if packed:
        batch_ids, camera_ids, gaussian_ids, radii, means2d, depths, rts, normals = _packed_projection(
            *args, sparse_grad=sparse_grad)
        opac = opacities.reshape(B, N)[batch_ids, gaussian_ids]
        image_ids = batch_ids * C + camera_ids
        rows = colors.reshape(B, N, *colors.shape[len(lead) + 1:])[batch_ids, gaussian_ids] if shared else \
            colors.reshape(B, C, N, *colors.shape[len(lead) + 2:])[batch_ids, camera_ids, gaussian_ids]
    else:
        radii, means2d, depths, rts, normals = _proj_op(*args)
        opac = torch.broadcast_to(opacities[..., None, :], (*lead, C, N))
        batch_ids = camera_ids = gaussian_ids = image_ids = None
        rows = torch.broadcast_to(colors[..., None, :, :] if sh_degree is None else colors[..., None, :, :, :],
                                  (*lead, C, N, *colors.shape[-(1 if sh_degree is None else 2):])) if shared else colors
    densify = torch.zeros_like(means2d, dtype=means.dtype, requires_grad=True)

    tile_width, tile_height = math.ceil(width / tile_size), math.ceil(height / tile_size)
    # the one host read after the packed size: the intersection count and the inputs' finiteness
    # (non-finite inputs go through the projection first, as in rasterization)
    tiles_per_gauss, isect_ids, flatten_ids = intersect(
        means2d, radii, depths, tile_size, tile_width, tile_height, I, means2d.shape[0] if packed else N, image_ids,
        True,
        {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors,
         "viewmats": viewmats, "Ks": Ks, "backgrounds": backgrounds})
    tiles_per_gauss = tiles_per_gauss.reshape(radii.shape[:-1])
    order = None
    if use_tile_order(dev.type, n_feat + (1 if render_mode != "RGB" else 0)):
        isect_offsets, order = offsets_and_order(isect_ids, I, tile_width, tile_height)
    else:
        isect_offsets = isect_offset_encode(isect_ids, I, tile_width, tile_height)

    feats = None
    if n_feat:
        feats = rows
        if sh_degree is not None:
            campos = torch.inverse(viewmats.reshape(B * C, 4, 4))[:, :3, 3]
            if packed:
                dirs = means.reshape(B * N, 3)[batch_ids * N + gaussian_ids] - campos[image_ids]
                feats = spherical_harmonics(sh_degree, dirs, rows)
            else:
                dirs = means.reshape(B, 1, N, 3) - campos.view(B, C, 1, 3)
                feats = spherical_harmonics(sh_degree, dirs.reshape(*lead, C, N, 3), rows,
                                            masks=(radii > 0).all(-1))
            feats = torch.clamp_min(feats + 0.5, 0.0)
    bg = backgrounds
    if render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, depths[..., None]], -1)
        if bg is not None:
            bg = torch.cat([bg, torch.zeros_like(bg[..., :1])], -1)
    elif render_mode in ("D", "ED"):
        feats, bg = depths[..., None], None
    D = feats.shape[-1]

    render, alphas, r_normals, distort, median, _, _ = _composite(
        means2d.reshape(-1, 2), rts.reshape(-1, 3, 3), feats.reshape(-1, D), opac.reshape(-1), normals.reshape(-1, 3),
        densify.reshape(-1, 2), None if bg is None else bg.reshape(I, D), isect_offsets, flatten_ids, width, height,
        tile_size, absgrad_of=means2d if absgrad else None, tile_order=order)
    px = (*lead, C, height, width)
    render, alphas = render.reshape(*px, D), alphas.reshape(*px, 1)
    r_normals, distort, median = r_normals.reshape(*px, 3), distort.reshape(*px, 1), median.reshape(*px, 1)
    if render_mode in ("ED", "RGB+ED"):
        render = torch.cat([render[..., :-1], render[..., -1:] / alphas.clamp(min=1e-10)], -1)
    camtoworlds = torch.linalg.inv(viewmats)
    surf_normals = None
    if render_mode in ("RGB+D", "RGB+ED"):
        depth_for_normal = render[..., -1:] if depth_mode == "expected" else median
        surf_normals = depth_to_normal(depth_for_normal, camtoworlds, Ks).squeeze(0)
    meta = {
        "batch_ids": batch_ids,
        "camera_ids": camera_ids,
        "gaussian_ids": gaussian_ids,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "ray_transforms": rts,
        "opacities": opac,
        "normals": normals,
        "tile_width": tile_width,
        "tile_height": tile_height,
        "tiles_per_gauss": tiles_per_gauss,
        "isect_ids": isect_ids,
        "flatten_ids": flatten_ids,
        "isect_offsets": isect_offsets.reshape(*lead, C, tile_height, tile_width),
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": C,
        "n_batches": B,
        "render_distort": distort,
        "gradient_2dgs": densify,
    }
    r_normals = torch.einsum("...ij,...hwj->...hwi", camtoworlds[..., :3, :3], r_normals)
    return render, alphas, r_normals, surf_normals, distort, median, meta
