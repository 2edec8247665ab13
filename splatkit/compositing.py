"""Per-pixel compositing as a differentiable torch op over Warp kernels (``rasterize_to_pixels``)."""

from __future__ import annotations

import functools
import math
from typing import Callable, Optional

import torch
import warp as wp
from torch import Tensor

from splatkit import _checks, _ops
from splatkit._warp import dummy, launch, launch_scope, launch_split, load_module, run_pieces, split_range
from splatkit.kernels import composite as K
from splatkit.kernels.staging import MAX_SLAB_BYTES, SLAB_BYTES_PER_WARP

DEPTH_MODES = {None: 0, "D": 1, "ED": 2}
# The compositing variants, chosen by measurement (docs/benchmarks.md, "Design choices"). CUDA runs
# the lane-batched loops (kernels/composite.py), the CPU the plain per-pixel loop.
# CUDA blocks of 16x16 threads per SM asked of the (forward, backward) kernels of a chunk width
# (launch bounds, which cap the registers; widths not listed leave it to the compiler): two
# backward blocks of CH = 32 beat one on the H100 (forward+backward at D = 32 10.4 vs 11.1 ms).
MIN_BLOCKS: dict[int, tuple[int, int]] = {32: (0, 2)}
# The forward stages its entries in shared memory (two at a time) only for chunks of at most this
# many channels: wider ones need more registers than the staging saves (H100, D = 32).
STAGE_FWD_MAX_CH = 4
# CUDA takes the tiles busiest first only for colours of at most this many channels: wider rows
# ran 3-7% slower ranked (H100, D = 64 / 128), image-major order keeping neighbouring tiles'
# colours in L2. The CPU always ranks them, dealt round its threads (forward 56.5 -> 50.7 ms).
ORDER_MAX_FEAT_CUDA = 4
# Warps per CUDA compositing block (at most a tile's).
BLOCK_WARPS = 4


def use_tile_order(device_type: str, n_feat: int) -> bool:
    """Whether a compositing launch of ``n_feat`` colour channels on ``device_type`` ("cpu",
    "cuda") takes its tiles busiest first."""
    return device_type == "cpu" or n_feat <= ORDER_MAX_FEAT_CUDA


def _chunking(n_feat: int, max_chunk: int) -> tuple[int, int]:
    ch = K.chunk_size_for(max(n_feat, 1), max_chunk)
    return ch, max(1, math.ceil(n_feat / ch))


def _chunked(x: Tensor, ch: int, n_chunks: int) -> Tensor:
    """[R, D] -> contiguous [R, n_chunks * ch] (zero-padded) for vector loads."""
    d = x.shape[-1]
    if d == n_chunks * ch:
        return x.contiguous()
    out = x.new_zeros(x.shape[:-1] + (n_chunks * ch,))
    out[..., :d] = x
    return out


class _Layout:
    """Kernel arguments shared by the forward and backward launches of one compositing call."""

    def __init__(self, means2d, conics, opacities, colors, color_rows, color_mod, depths, backgrounds,
                 tile_offsets, tile_order, flatten_ids, width, height, tile_size, depth_mode, max_chunk, dev,
                 lanes: Optional[bool] = None):
        I, th, tw = tile_offsets.shape
        if dev.is_cuda and (tile_size * tile_size) % 32:
            # Tiles of whole warps: the warp reductions and ballots need all 32 lanes in one tile.
            raise ValueError(f"tile_size: on CUDA tile_size**2 must be a multiple of 32 (8, 16, 24, 32), got {tile_size}")
        self.I, self.width, self.height, self.tile_size = I, width, height, tile_size
        self.n_feat = colors.shape[-1] if colors is not None else 0
        self.ch, self.n_chunks = _chunking(self.n_feat, max_chunk)
        self.out_stride = self.n_feat + (1 if depth_mode else 0)
        lanes = dev.is_cuda if lanes is None else lanes
        # A CUDA block is a whole tile, or a part of one of BLOCK_WARPS warps: warps share nothing
        # but their SM, so smaller blocks only schedule at a finer grain.
        warps = math.gcd(tile_size * tile_size // 32, BLOCK_WARPS) if dev.is_cuda else 1
        self.block = 32 * warps
        # the slab (warps x 32 entries x 48 B) must fit beside Warp's own static shared memory
        if lanes and warps * SLAB_BYTES_PER_WARP > MAX_SLAB_BYTES:
            raise ValueError(f"tile_size: {tile_size} px tiles need more shared memory than a block has")
        blocks = MIN_BLOCKS.get(self.ch, (0, 0)) if dev.is_cuda and tile_size == 16 else (0, 0)
        blocks = tuple(b * 8 // warps for b in blocks)  # MIN_BLOCKS counts blocks of 8 warps
        # colours are staged only when a colour is one chunk (chunk 0 of its row)
        self.fwd, self.bwd = K.composite_kernels(self.ch, lanes, blocks, self.ch <= STAGE_FWD_MAX_CH, max(warps, 1),
                                                 self.n_chunks == 1)
        self.dev = dev
        self.rows = colors.shape[0] if colors is not None else 0
        # Colours and backgrounds as zero-padded [rows, n_chunks * ch] tables. The forward, and
        # the plain (CPU) backward of chunks >= VECTOR_BWD_MIN_CH wide, load a chunk as one
        # vector; the other backwards read it channel by channel from the flat view, which keeps
        # CH-wide temporaries (and register spills on CUDA) out of their loop.
        chunked = _chunked(colors, self.ch, self.n_chunks) if self.n_feat else None
        vec_t = K.chunk_vector(self.ch)
        self.colors_fwd = (chunked.reshape(-1, self.n_chunks, self.ch) if self.n_feat
                           else dummy(vec_t, dev, 2))
        self.vector_bwd = K.vector_backward(self.ch, lanes)
        self.colors_bwd = self.colors_fwd if self.vector_bwd else (chunked if self.n_feat else dummy(float, dev))
        bg_w = _chunked(backgrounds, self.ch, self.n_chunks) if backgrounds is not None else dummy(float, dev)
        color_mode = 2 if color_rows is not None else (1 if color_mod > 0 else 0)
        self.args = [
            means2d, conics, opacities, None, color_mode, max(color_mod, 1),
            color_rows if color_rows is not None else dummy(wp.int64, dev),
            depths if depth_mode else dummy(float, dev), bg_w, int(backgrounds is not None),
            tile_offsets, dummy(wp.int32, dev) if tile_order is None else tile_order, int(tile_order is not None),
            flatten_ids if flatten_ids.numel() else dummy(wp.int32, dev),
            pack_intersections(K.pack_entries, flatten_ids, [means2d, conics, opacities], dev, not lanes),
            flatten_ids.shape[0], width, height, tile_size, tw, th * tw, self.n_chunks, self.n_feat, self.out_stride,
            depth_mode,
        ]
        self.threads = I * th * tw * self.n_chunks * tile_size * tile_size
        self.tile_order = tile_order

    def run(self, kernel, outputs_for: Callable[[int], list]) -> None:
        """Launches over all pixels; on CPU split over threads, piece p writing ``outputs_for(p)``."""
        dev, block = self.dev, self.block
        if dev.is_cpu:  # before the threads start (CUDA launches load on first use)
            load_module(kernel.module, dev)
        pieces = split_range(self.threads, dev)
        outs = [outputs_for(p) for p in range(len(pieces))]  # allocate before the threads start

        args = list(self.args)
        args[3] = self.colors_fwd if kernel is self.fwd else self.colors_bwd
        if self.tile_order is not None:  # each CPU thread takes a like share of the busy tiles
            args[_param_index(kernel, "tile_order")] = deal(self.tile_order, len(pieces))

        def piece(p: int, offset: int, count: int) -> None:
            launch(kernel, dim=count, inputs=args + [offset] + outs[p], device=dev,
                   block_dim=block if dev.is_cuda else None)

        run_pieces(piece, pieces)


def pack_intersections(kernel: wp.Kernel, flatten_ids: Tensor, tables: list[Tensor], dev, pack: bool) -> Tensor:
    """The per-intersection copy that the CPU compositing loops walk: ``kernel``
    (``pack_entries`` or ``pack_surfels``; parameters flatten_ids, the Gaussian ``tables``, the
    first index, the output) gathers each sorted intersection's geometry into one row. Without
    ``pack`` (or intersections) the placeholder the loops that do not read it are given."""
    dtype = kernel.adj.args[-1].type.dtype
    if not pack or not flatten_ids.numel():
        return dummy(dtype, dev)
    entries = torch.empty((flatten_ids.shape[0], dtype._length_), dtype=torch.float32, device=flatten_ids.device)
    launch_split(kernel, flatten_ids.shape[0], [flatten_ids, *tables], [entries], dev, min_per_thread=1 << 16)
    return entries


@functools.cache
def _param_index(kernel, name: str) -> int:
    return [a.label for a in kernel.adj.args].index(name)


def deal(order: Tensor, parts: int) -> Tensor:
    """``order`` dealt round ``parts`` contiguous pieces of a launch: its entries p, p + parts, ...
    form piece p, so that each piece gets a like share of a ranking's top (``order`` itself for
    one piece)."""
    return torch.cat([order[p::parts] for p in range(parts)]) if parts > 1 else order


def _launch_forward(means2d, conics, opacities, colors, color_rows, color_mod, depths, backgrounds,
                    tile_offsets, tile_order, flatten_ids, width, height, tile_size, depth_mode, max_chunk, lanes):
    with launch_scope(means2d) as dev:
        L = _Layout(means2d, conics, opacities, colors, color_rows, color_mod, depths, backgrounds,
                    tile_offsets, tile_order, flatten_ids, width, height, tile_size, depth_mode, max_chunk, dev, lanes)
        dev_t = means2d.device
        render = torch.empty((L.I, height, width, L.out_stride), dtype=torch.float32, device=dev_t)
        alphas = torch.empty((L.I, height, width, 1), dtype=torch.float32, device=dev_t)
        last_ids = torch.empty((L.I, height, width), dtype=torch.int32, device=dev_t)
        outs = [render, alphas, last_ids]
        L.run(L.fwd, lambda p: outs)
    return render, alphas, last_ids


def _composite_bwd_impl(
    means2d: Tensor, conics: Tensor, opacities: Tensor, colors: Optional[Tensor], color_rows: Optional[Tensor],
    depths: Optional[Tensor], backgrounds: Optional[Tensor], tile_offsets: Tensor, tile_order: Optional[Tensor],
    flatten_ids: Tensor, render: Tensor, alphas: Tensor, last_ids: Tensor, v_render: Tensor, v_alphas: Tensor,
    color_mod: int, width: int, height: int, tile_size: int, depth_mode: int, max_chunk: int, want_abs: bool,
    lanes: Optional[bool],
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Gradients of means2d, conics, opacities, colours, depths and |means2d| ([0] where not wanted)."""
    dev_t = means2d.device
    G = means2d.shape[0]
    with launch_scope(means2d) as dev:
        L = _Layout(means2d, conics, opacities, colors, color_rows, color_mod, depths, backgrounds,
                    tile_offsets, tile_order, flatten_ids, width, height, tile_size, depth_mode, max_chunk, dev, lanes)
        pad = L.n_chunks * L.ch
        fixed = [render, alphas, last_ids, v_render, v_alphas]
        # means2d, conics, opacities, colours, depths, |means2d|: zeroed where wanted, else a
        # placeholder the kernel does not write (no allocation or fill)
        shapes = [(G, 2), (G, 3), (G,), (L.rows, pad) if colors is not None else None, (G,) if depth_mode else None,
                  (G, 2) if want_abs else None]
        unused = [None, None, None, dummy(float, dev), dummy(float, dev), dummy(wp.vec2, dev)]  # (no colours: CH = 1)
        grads: list[list[Tensor]] = []

        def new_buffers() -> list[Tensor]:
            return [torch.zeros(s, device=dev_t) if s else u for s, u in zip(shapes, unused)]

        def outputs_for(p: int) -> list:
            # CPU atomics are plain read-modify-writes: each piece (thread) gets its own buffers.
            grads.append(new_buffers())
            bufs = list(grads[p])
            if L.vector_bwd:  # the plain backward adds whole chunk vectors
                bufs[3] = bufs[3].view(L.rows, L.n_chunks, L.ch)
            return fixed + [*bufs, int(want_abs)]

        L.run(L.bwd, outputs_for)
    total = grads[0] if grads else new_buffers()  # no pixels: zero gradients
    for extra in grads[1:]:  # fixed order: deterministic sums
        for a, b, s in zip(total, extra, shapes):
            if s:
                a += b

    def empty() -> Tensor:  # a fresh one per slot: a registered op's outputs may not alias each other
        return means2d.new_empty((0,))

    v_means2d, v_conics, v_opac, v_colors, v_depths, v_abs = (g if s else empty() for g, s in zip(total, shapes))
    if colors is not None:
        v_colors = v_colors[:, : L.n_feat].contiguous()
    return v_means2d, v_conics, v_opac, v_colors, v_depths, v_abs


def _composite_bwd_fake(means2d, conics, opacities, colors, color_rows, depths, backgrounds, tile_offsets, tile_order,
                        flatten_ids, render, alphas, last_ids, v_render, v_alphas, color_mod, width, height, tile_size, depth_mode,
                        max_chunk, want_abs, lanes):
    f, G = means2d.new_empty, means2d.shape[0]
    return (f((G, 2)), f((G, 3)), f((G,)), f(colors.shape) if colors is not None else f((0,)),
            f((G,)) if depth_mode else f((0,)), f((G, 2)) if want_abs else f((0,)))


_composite_bwd_op = _ops.define_plain("splatkit::composite_backward", _composite_bwd_impl, _composite_bwd_fake)


def _composite_impl(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Optional[Tensor],
    color_rows: Optional[Tensor],
    color_mod: int,
    depths: Optional[Tensor],
    backgrounds: Optional[Tensor],
    tile_offsets: Tensor,
    tile_order: Optional[Tensor],
    flatten_ids: Tensor,
    width: int,
    height: int,
    tile_size: int,
    depth_mode: int,
    max_chunk: int,
    absgrad_sink: Optional[Tensor],
    lanes: Optional[bool],
) -> tuple[Tensor, Tensor, Tensor]:
    return _launch_forward(
        means2d, conics, opacities, colors, color_rows, color_mod, depths, backgrounds,
        tile_offsets, tile_order, flatten_ids, width, height, tile_size, depth_mode, max_chunk, lanes,
    )


def _composite_fake(means2d, conics, opacities, colors, color_rows, color_mod, depths, backgrounds, tile_offsets,
                    tile_order, flatten_ids, width, height, tile_size, depth_mode, max_chunk, absgrad_sink, lanes):
    I = tile_offsets.shape[0]
    d = (colors.shape[-1] if colors is not None else 0) + (1 if depth_mode else 0)
    f = means2d.new_empty
    return f((I, height, width, d)), f((I, height, width, 1)), f((I, height, width), dtype=torch.int32)


#: the composite op's inputs, in order (its backward returns one gradient per name)
_INPUTS = ("means2d", "conics", "opacities", "colors", "color_rows", "color_mod", "depths", "backgrounds",
           "tile_offsets", "tile_order", "flatten_ids", "width", "height", "tile_size", "depth_mode", "max_chunk",
           "absgrad_sink", "lanes")
#: what the forward saves for the backward: the tensor inputs the backward kernel reads, then the outputs
_SAVED = ("means2d", "conics", "opacities", "colors", "color_rows", "depths", "backgrounds", "tile_offsets",
          "tile_order", "flatten_ids", "render", "alphas", "last_ids")


def _composite_setup(ctx, inputs, output):
    x = dict(zip(_INPUTS, inputs))
    ctx.scalars = tuple(x[k] for k in ("color_mod", "width", "height", "tile_size", "depth_mode", "max_chunk"))
    ctx.depth_mode = x["depth_mode"]
    ctx.want_abs = x["absgrad_sink"] is not None
    ctx.lanes = x["lanes"]
    ctx.set_materialize_grads(False)  # no zero tensor for the int last_ids (or an unused output)
    ctx.save_for_backward(*(x[k] for k in _SAVED[:10]), *output)


def _composite_backward(ctx, v_render, v_alphas, v_last_ids):
    saved = ctx.saved_tensors
    s = dict(zip(_SAVED, saved))
    v_render = torch.zeros_like(s["render"]) if v_render is None else v_render.contiguous()
    v_alphas = torch.zeros_like(s["alphas"]) if v_alphas is None else v_alphas.contiguous()
    v_means2d, v_conics, v_opac, v_colors, v_depths, v_abs = _composite_bwd_op(
        *saved, v_render, v_alphas, *ctx.scalars, ctx.want_abs, ctx.lanes)
    grads = {"means2d": v_means2d, "conics": v_conics, "opacities": v_opac}
    if s["colors"] is not None:
        grads["colors"] = v_colors
    if s["depths"] is not None and ctx.depth_mode:
        grads["depths"] = v_depths
    bg = s["backgrounds"]
    if bg is not None and ctx.needs_input_grad[_INPUTS.index("backgrounds")]:
        grads["backgrounds"] = (v_render[..., :bg.shape[-1]] * (1.0 - s["alphas"])).sum(dim=(1, 2))
    if ctx.want_abs:  # |d loss / d means2d|, reported as the gradient of the sink (see composite)
        grads["absgrad_sink"] = v_abs
    return tuple(grads.get(k) for k in _INPUTS)


_composite_op = _ops.define(
    "splatkit::composite", _composite_impl, _composite_fake, _composite_setup, _composite_backward,
)


def composite(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Optional[Tensor],
    tile_offsets: Tensor,
    flatten_ids: Tensor,
    width: int,
    height: int,
    tile_size: int,
    *,
    color_rows: Optional[Tensor] = None,
    color_mod: int = 0,
    depths: Optional[Tensor] = None,
    depth_mode: Optional[str] = None,
    backgrounds: Optional[Tensor] = None,
    max_chunk: int = 32,
    absgrad_of: Optional[Tensor] = None,
    tile_order: Optional[Tensor] = None,
    lanes: Optional[bool] = None,
) -> tuple[Tensor, Tensor]:
    """Composites flat projected Gaussians into images; the engine behind ``rasterization``.

    ``means2d`` [G,2], ``conics`` [G,3], ``opacities`` [G], ``depths`` [G] are flat over
    images. ``colors`` [R, D] are looked up per entry g as row g, ``g % color_mod`` (when
    ``color_mod`` > 0: colours shared by all cameras) or ``color_rows[g]``. With ``depth_mode``
    "D" or "ED" one depth channel (no background) follows the D feature channels. ``tile_order``
    (int32 [I * n_tiles], a permutation of the flat tiles, e.g. from :func:`splatkit.tiles.offsets_and_order`)
    is the order in which the launch takes the tiles (on the CPU dealt round the launch's
    threads, see :func:`deal`); it changes the speed only (a list that is not a permutation
    leaves pixels unwritten). ``lanes`` picks the loop variant: None the device's (lane-batched on
    CUDA, plain on the CPU); True runs CUDA's variant on the CPU as one-lane warps (tests do).

    Returns (render [I,H,W,D(+1)], alphas [I,H,W,1]).
    """
    d_out = (colors.shape[-1] if colors is not None else 0) + (1 if depth_mode else 0)
    _checks.int32_extent("width, height", f"{tile_offsets.shape[0]} images x {height} x {width} x {d_out} channels",
                         tile_offsets.shape[0] * height * width * max(d_out, 1))
    if colors is not None:
        _checks.int32_extent("colors", f"{colors.shape[0]} rows x {colors.shape[-1]} (+ padding) channels",
                             colors.shape[0] * (colors.shape[-1] + 63))
    if tile_order is not None:  # (a permutation of the flat tiles is the caller's to ensure)
        _checks.tensor("tile_order", tile_order, (tile_offsets.numel(),), dtype=torch.int32)
        _checks.same_device(tile_offsets=tile_offsets, tile_order=tile_order)
    sink = None
    if absgrad_of is not None and torch.is_grad_enabled():
        # The op reports |d loss / d means2d| as the "gradient" of this leaf; a hook moves it onto
        # the caller's tensor as ``.absgrad``, where gsplat's densification strategies read it.
        sink = torch.zeros(means2d.shape, device=means2d.device, requires_grad=True)

        def _store(g: Tensor, target: Tensor = absgrad_of) -> None:
            target.absgrad = g.reshape(target.shape)

        sink.register_hook(_store)
    render, alphas, _ = _composite_op(
        means2d.contiguous(), conics.contiguous(), opacities.contiguous(),
        None if colors is None or colors.shape[-1] == 0 else colors.contiguous(),
        None if color_rows is None else color_rows.contiguous(), int(color_mod),
        None if depths is None else depths.contiguous(),
        None if backgrounds is None else backgrounds.contiguous(),
        tile_offsets.contiguous(), None if tile_order is None else tile_order.contiguous(), flatten_ids.contiguous(),
        int(width), int(height), int(tile_size), DEPTH_MODES[depth_mode], int(max_chunk), sink, lanes,
    )
    return render, alphas


def _check_ranges(isect_offsets: Tensor, flatten_ids: Tensor, n_entries: int) -> None:
    """What the kernels index with must index inside (one host read): ``flatten_ids`` in
    [0, n_entries), and ``isect_offsets`` non-decreasing in [0, len(flatten_ids)] over the flat tiles."""
    n_isects = flatten_ids.numel()
    offs = isect_offsets.reshape(-1)
    if offs.numel() == 0:
        return
    checks = [offs[0] < 0, offs[-1] > n_isects]
    if offs.numel() > 1:
        checks.append((offs[1:] < offs[:-1]).any())
    if n_isects:
        checks += [flatten_ids.min() < 0, flatten_ids.max() >= n_entries]
    bad = torch.stack(checks).tolist()
    if any(bad[:3]):
        raise ValueError(f"isect_offsets: expected non-decreasing offsets in [0, {n_isects}] (the number of "
                         "flatten_ids), as isect_offset_encode gives")
    if any(bad[3:]):
        raise ValueError(f"flatten_ids: expected indices in [0, {n_entries}) (the flattened entries of means2d)")


def check_tile_grid(isect_offsets: Tensor, flatten_ids: Tensor, image_dims: Optional[tuple], tile_size: int,
                    image_width: int, image_height: int) -> tuple[int, int]:
    """``isect_offsets`` (int32 [*image_dims, th, tw]; any leading dims when None) and
    ``flatten_ids`` (int32 [n_isects]) as the tile loops read them: the grid covers the image.
    Returns (th, tw). Their index ranges are checked by :func:`_check_ranges` once the entries'
    count is known."""
    lead = (...,) if image_dims is None else tuple(image_dims)
    _checks.tensor("isect_offsets", isect_offsets, lead + (None, None), dtype=torch.int32, finite=False)
    _checks.tensor("flatten_ids", flatten_ids, (None,), dtype=torch.int32, finite=False)
    th, tw = isect_offsets.shape[-2:]
    if th * tile_size < image_height or tw * tile_size < image_width:
        raise ValueError(f"isect_offsets: a {th}x{tw} tile grid of {tile_size} px does not cover {image_width}x{image_height}")
    return th, tw


def _masked(isect_offsets: Tensor, flatten_ids: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
    """The intersections of the tiles ``masks`` keeps, with their offsets: masked tiles get empty
    ranges (the kernels then render the background there)."""
    offs = isect_offsets.reshape(-1).long()
    n = flatten_ids.numel()
    counts = torch.diff(offs, append=offs.new_full((1,), n))
    keep = torch.repeat_interleave(masks.reshape(-1), counts, output_size=n)
    kept = torch.cat([offs.new_zeros(1), torch.cumsum(keep, 0)])  # kept entries before each position
    return kept[offs].to(torch.int32).reshape(isect_offsets.shape), flatten_ids[keep].contiguous()


def rasterize_to_pixels(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    image_width: int,
    image_height: int,
    tile_size: int,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
    backgrounds: Optional[Tensor] = None,
    masks: Optional[Tensor] = None,
    packed: bool = False,
    absgrad: bool = False,
) -> tuple[Tensor, Tensor]:
    """Rasterizes projected Gaussians to pixels (gsplat 1.5.3 semantics).

    Args:
        means2d: [I, N, 2] or packed [nnz, 2] pixel positions. conics: [I, N, 3] or [nnz, 3]
        inverse 2D covariances (upper triangle). colors: [I, N, D] or [nnz, D] features, any D >= 1.
        opacities: [I, N] or [nnz]. image_width, image_height, tile_size: pixels.
        isect_offsets: int32 [I, th, tw] from ``isect_offset_encode``. flatten_ids: int32 [n_isects].
        backgrounds: [I, D] or None. masks: bool [I, th, tw] or None: tiles where it is False
        render the background with alpha 0 and pass no gradient to the Gaussians (gsplat leaves
        their alphas undefined). packed: inputs packed.
        absgrad: also accumulate |d loss / d means2d| into ``means2d.absgrad`` on backward.

    Returns:
        (render_colors [I, H, W, D], render_alphas [I, H, W, 1]).
    """
    image_width, image_height = _checks.image_size(image_width, image_height)
    tile_size = _checks.integer("tile_size", tile_size)
    th, tw = check_tile_grid(isect_offsets, flatten_ids, None, tile_size, image_width, image_height)
    if packed:
        _checks.tensor("means2d", means2d, (None, 2))
        lead = means2d.shape[:1]
    else:
        _checks.tensor("means2d", means2d, (..., None, 2))
        lead = means2d.shape[:-1]
    _checks.tensor("conics", conics, tuple(lead) + (3,))
    _checks.tensor("colors", colors, tuple(lead) + (None,))
    _checks.tensor("opacities", opacities, tuple(lead))
    image_dims = isect_offsets.shape[:-2]
    I = math.prod(image_dims)
    if backgrounds is not None:
        _checks.tensor("backgrounds", backgrounds, tuple(image_dims) + (colors.shape[-1],))
    _checks.same_device(means2d=means2d, conics=conics, colors=colors, opacities=opacities,
                        isect_offsets=isect_offsets, flatten_ids=flatten_ids, backgrounds=backgrounds)
    d = colors.shape[-1]
    if d < 1:
        raise ValueError("colors: expected at least one channel, got D = 0")
    _check_ranges(isect_offsets, flatten_ids, math.prod(lead))
    if masks is not None:
        _checks.tensor("masks", masks, tuple(isect_offsets.shape), dtype=torch.bool)
        _checks.same_device(masks=masks, isect_offsets=isect_offsets)
        isect_offsets, flatten_ids = _masked(isect_offsets, flatten_ids, masks)
    render, alphas = composite(
        means2d.reshape(-1, 2), conics.reshape(-1, 3), opacities.reshape(-1), colors.reshape(-1, d),
        isect_offsets.reshape(I, th, tw), flatten_ids, image_width, image_height, tile_size,
        backgrounds=None if backgrounds is None else backgrounds.reshape(I, d),
        absgrad_of=means2d if absgrad else None,
    )
    return render.reshape(*image_dims, image_height, image_width, d), alphas.reshape(*image_dims, image_height, image_width, 1)
