"""Per-pixel front-to-back compositing of features, depth and alpha (gsplat 1.5.3 semantics).

Threads are laid out so that each ``tile_size**2`` consecutive threads are one tile of one image
and one channel chunk (a CUDA block is that tile or a part of it, in whole warps): every thread of
a tile walks the same depth-sorted Gaussian list. On CUDA
the 32 lanes of a warp load the next 32 entries of that list together and hand them round by
shuffles (``lanes`` variant); on the CPU each thread loads its own. Features are processed in chunks of ``CH``
channels held in registers (a compile-time vector length); images with more channels run several
chunks side by side in the same launch. Depth (``depth_mode`` 1: accumulated, 2: expected, i.e.
divided by alpha) is composited by the chunk-0 thread only, together with alpha and the index of
the last contributing intersection that the backward pass starts from.

Kernels are generated per ``CH`` by :func:`composite_kernels` and cached; only the variants in use
are compiled.
"""

import functools
from typing import Any

import warp as wp

from .lanes import (add_geometry, bit_count, channel_adder, chunk_vector, clear_lowest, lane_id, lowest_bit, shfl_entry,
                    warp_all, warp_any, warp_ballot, warp_box, warp_max, warp_sum, warp_width)
from .staging import entry_slab, fetch_color, fetch_geometry, fetch_id, fetch_row, no_entry, pack_geometry, stage_entry, vec8

ALPHA_THRESHOLD = wp.constant(1.0 / 255.0)
T_EPS = wp.constant(1e-4)
MAX_ALPHA = wp.constant(0.999)
ED_EPS = wp.constant(1e-10)
# exp(-5.55) < 1/255: beyond this sigma no opacity <= 1 can reach the alpha threshold, so the
# exp is skipped (the result is the same skip the threshold test would make).
SIGMA_CUTOFF = wp.constant(5.55)

# Channel-chunk widths with a compiled variant: exact for D <= 4, padded above.
CHUNK_SIZES = (1, 2, 3, 4, 8, 16, 32, 64)


# Chunk widths from which the CPU backward does whole-chunk vector arithmetic: 2-core x86-64,
# 20k Gaussians, backward kernel on one thread, D = 4 / 8 / 16 / 32: 141 / 141 / 161 / 154 ms
# against 130 / 147 / 173 / 192 ms channel by channel.
VECTOR_BWD_MIN_CH = 8
# (every such width is a multiple of the 4 partial sums its dot products are taken in)
assert all(ch % 4 == 0 for ch in CHUNK_SIZES if ch >= VECTOR_BWD_MIN_CH)


def vector_backward(ch: int, lanes: bool) -> bool:
    """Whether the backward of chunk width ``ch`` reads and writes colours as chunk vectors (the
    plain loop's, from VECTOR_BWD_MIN_CH channels) rather than channel by channel from the flat
    table: the caller passes the colour tables accordingly."""
    return not lanes and ch >= VECTOR_BWD_MIN_CH


def chunk_size_for(channels: int, max_chunk: int = 32) -> int:
    """Smallest compiled chunk width that holds ``channels``, capped at ``max_chunk``."""
    for ch in CHUNK_SIZES:
        if ch >= channels or ch >= max_chunk:
            return ch
    return CHUNK_SIZES[-1]


vec5i = wp.types.vector(length=5, dtype=wp.int32)


@wp.func
def thread_pixel(tid: int, tile_size: int, tile_width: int, n_tiles: int, n_chunks: int,
                 tile_order: wp.array(dtype=wp.int32), use_order: int) -> vec5i:
    """(image, tile, chunk, row, column) of a thread; the pixel within its tile moves fastest, so
    tile_size**2 consecutive threads are one tile of one image and one channel chunk. Where
    tile_size is a multiple of 8, each 32 threads (a CUDA warp) cover an 8x4 block of pixels
    rather than two 16-pixel rows: a compact footprint, which fewer Gaussians of the tile touch
    (see ``may_touch``). Elsewhere the tile is row-major. With ``use_order`` the i-th tile of the
    launch is ``tile_order[i]`` (flat over images): the busiest tiles first, so that their long
    walks start early instead of trailing the launch (the results are the same in any order)."""
    tile_px = tile_size * tile_size
    local = tid % tile_px
    rest = tid // tile_px
    chunk = rest % n_chunks
    rest = rest // n_chunks
    if use_order == 1:
        rest = int(tile_order[rest])
    tile = rest % n_tiles
    image = rest // n_tiles
    di = local // tile_size
    dj = local % tile_size
    if tile_size % 8 == 0:
        w = local // 32
        lane = local % 32
        per_row = tile_size // 8
        di = (w // per_row) * 4 + lane // 8
        dj = (w % per_row) * 8 + lane % 8
    i = (tile // tile_width) * tile_size + di
    j = (tile % tile_width) * tile_size + dj
    return vec5i(image, tile, chunk, i, j)


@wp.func
def gauss_exponent(xy: wp.vec2, co: wp.vec3, px: float, py: float) -> float:
    """sigma = 0.5 (a dx^2 + c dy^2) + b dx dy of conic (a, b, c) at pixel centre (px, py)."""
    dx = xy[0] - px
    dy = xy[1] - py
    return 0.5 * (co[0] * dx * dx + co[2] * dy * dy) + co[1] * dx * dy


@wp.func
def edge_min(d: float, lo: float, hi: float, a: float, b: float, c: float) -> float:
    """min over e in [lo, hi] of 0.5 (a d^2 + c e^2) + b d e (c > 0): the exponent along one
    edge of a box, d the fixed offset."""
    e = wp.clamp(-b * d / c, lo, hi)
    return 0.5 * (a * d * d + c * e * e) + b * d * e


@wp.func
def may_touch(xy: wp.vec2, co: wp.vec3, op: float, x0: float, x1: float, y0: float, y1: float) -> int:
    """0 only if no point of the box [x0, x1] x [y0, y1] (pixel centres) reaches the alpha
    threshold: there the compositing loops would skip the Gaussian at every pixel anyway, so
    dropping it changes nothing. Conservative: 1 for a conic that is not positive definite or
    NaN values, and a margin covers rounding. The exponent's minimum over the box lies inside it (the mean) or
    on an edge, where it is a clamped 1-D minimum."""
    a = co[0]
    b = co[1]
    c = co[2]
    if not (a > 0.0 and c > 0.0 and a * c - b * b > 0.0):
        return 1
    if op <= 0.0:
        return 0  # alpha <= 0 everywhere (a NaN opacity goes on: the loops' min(0.999, NaN) is 0.999)
    thr = wp.min(SIGMA_CUTOFF, wp.log(255.0 * op))  # skipped where sigma > thr (fmin: 5.55 for NaN)
    dx0 = x0 - xy[0]
    dx1 = x1 - xy[0]
    dy0 = y0 - xy[1]
    dy1 = y1 - xy[1]
    if dx0 <= 0.0 and dx1 >= 0.0 and dy0 <= 0.0 and dy1 >= 0.0:
        return int(thr + 1e-3 >= 0.0)
    m = wp.min(wp.min(edge_min(dx0, dy0, dy1, a, b, c), edge_min(dx1, dy0, dy1, a, b, c)),
               wp.min(edge_min(dy0, dx0, dx1, c, b, a), edge_min(dy1, dx0, dx1, c, b, a)))
    mx = wp.max(wp.abs(dx0), wp.abs(dx1))
    my = wp.max(wp.abs(dy0), wp.abs(dy1))
    scale = 0.5 * (a * mx * mx + c * my * my) + wp.abs(b) * mx * my  # size of the rounding
    return int(not (m > thr + 1e-3 + 1e-5 * scale))  # (a NaN keeps the entry, as the loops would)


@wp.func
def tile_range(tile_offsets: wp.array(dtype=wp.int32), ftile: int, n_isects: int) -> wp.vec2i:
    """(start, end) of flat tile ``ftile``'s intersections (the last tile's end is n_isects)."""
    start = int(tile_offsets[ftile])
    end = n_isects
    if ftile + 1 < tile_offsets.shape[0]:
        end = int(tile_offsets[ftile + 1])
    return wp.vec2i(start, end)


@wp.func
def color_row(g: int, color_mode: int, n_mod: int, color_rows: wp.array(dtype=wp.int64)) -> int:
    """Row of entry g in the colour table: g, g % n_mod (shared by cameras) or color_rows[g]."""
    if color_mode == 1:
        return g % n_mod
    if color_mode == 2:
        return int(color_rows[g])
    return g


@wp.func
def load_entry(
    k: int,
    flatten_ids: wp.array(dtype=wp.int32),
    means2d: wp.array(dtype=wp.vec2),
    conics: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),
):
    """(Gaussian, mean, conic, opacity) of sorted intersection k."""
    g = int(flatten_ids[k])
    return g, means2d[g], conics[g], opacities[g]


vec6 = wp.types.vector(length=6, dtype=wp.float32)


@wp.kernel(enable_backward=False)
def pack_entries(
    flatten_ids: wp.array(dtype=wp.int32),
    means2d: wp.array(dtype=wp.vec2),
    conics: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),
    k_start: int,
    entries: wp.array(dtype=vec6),
):
    """entries[k] = (mean x, y, conic a, b, c, opacity) of sorted intersection k: the plain (CPU)
    loops walk their tile's list in this copy, one sequential load per entry instead of a chain
    of dependent ones through ``flatten_ids``."""
    k = wp.tid() + k_start
    g = flatten_ids[k]
    xy = means2d[g]
    co = conics[g]
    entries[k] = vec6(xy[0], xy[1], co[0], co[1], co[2], opacities[g])


@wp.func
def packed_entry(e: vec6):
    """(mean, conic, opacity) of a packed entry."""
    return wp.vec2(e[0], e[1]), wp.vec3(e[2], e[3], e[4]), e[5]


@functools.cache
def composite_kernels(CH: int, lanes: bool = False, min_blocks: tuple[int, int] = (0, 0),
                      stage_fwd: bool = False, warps: int = 8, stage_colors: bool = True):
    """Forward and backward compositing kernels for a channel chunk of width ``CH``.

    With ``lanes`` (used on CUDA) the 32 lanes of a warp load the next 32 intersections of their
    tile together, one each, and hand them round, so that the per-Gaussian loads are issued in
    parallel instead of as one dependent chain per step: the backward, and the forward where
    ``stage_fwd`` says so, through a per-warp slab of shared memory (blocks of ``warps`` warps;
    with ``stage_colors`` chunks of <= 3 channels stage their colours there too), the other
    forwards by shuffles. A warp votes on each batch which of its entries may touch the warp's
    pixels (:func:`may_touch` on the box of their centres) and walks only those: most entries of
    a tile's list miss most of its 8x4-pixel warps. The staged forward takes the entries two at
    a time: both are fetched and their alphas computed before
    either is blended, so the two chains of loads, exponent and exp overlap instead of running
    one after the other (the blending order, and so the result, is the same). On the CPU a
    "warp" is one thread: the variant is still correct (tests run it) but slower, so the CPU
    uses the plain loop.
    """
    stage_fwd, stage_bwd = stage_fwd and lanes, lanes
    cull = lanes
    slab_base = entry_slab(warps) if stage_fwd or stage_bwd else None
    color_staged = stage_colors and CH <= 3  # the caller asks only when a colour is one chunk (chunk 0)
    vec_t = chunk_vector(CH)
    # The CPU backward of chunks >= VECTOR_BWD_MIN_CH wide reads and writes colours as chunk
    # vectors (whole-chunk arithmetic, which the compiler vectorises); the others, CUDA's
    # included, read them channel by channel from the flat table.
    vector_bwd = vector_backward(CH, lanes)
    bwd_colors_t = wp.array2d(dtype=vec_t) if vector_bwd else wp.array(dtype=float)

    @wp.func
    def chunk_sum(p: vec_t) -> float:
        """Sum of a chunk's channels (CH a multiple of 4) as 4 interleaved partial sums, in a
        fixed order: one chain of CH dependent adds would bound the CPU backward's loop (2-core
        x86-64, 20k Gaussians at D = 32: its kernel 116 against 157 ms in a reduced copy)."""
        acc = wp.vec4()
        for c in range(0, CH, 4):
            for u in range(4):
                acc[u] = acc[u] + p[c + u]
        return (acc[0] + acc[1]) + (acc[2] + acc[3])

    # The colour table is [rows, n_chunks] chunk vectors in the forward (and the vector_bwd
    # backward), flat floats in the other backwards; a staged colour is chunk 0 of its row (the
    # caller stages colours only then).
    @wp.func
    def color_channel(colors: wp.array2d(dtype=vec_t), row: int, c: int) -> float:
        return colors[row, 0][c]

    @wp.func
    def color_channel(colors: wp.array(dtype=float), row: int, c: int) -> float:  # noqa: F811 - overload
        return colors[row * CH + c]

    @wp.func
    def stage_load(
        k: int,
        ok: int,
        depth_mode: int,
        n_feat: int,
        color_mode: int,
        n_mod: int,
        color_rows: wp.array(dtype=wp.int64),
        flatten_ids: wp.array(dtype=wp.int32),
        means2d: wp.array(dtype=wp.vec2),
        conics: wp.array(dtype=wp.vec3),
        opacities: wp.array(dtype=float),
        depths: wp.array(dtype=float),
        colors: Any,
    ):
        """The slab entry of sorted intersection k where ``ok`` (else placeholders): Gaussian,
        mean, conic, opacity, depth (or 0), colour row and colour (CH <= 3, zero-padded; or 0)."""
        g, xy, co, op = no_entry()
        z = float(0.0)
        row = int(0)
        c3 = wp.vec3()
        if ok == 1:
            g, xy, co, op = load_entry(k, flatten_ids, means2d, conics, opacities)
            if depth_mode > 0:
                z = depths[g]
            if wp.static(color_staged):
                if n_feat > 0:
                    row = color_row(g, color_mode, n_mod, color_rows)
                    for c in range(CH):
                        c3[c] = color_channel(colors, row, c)
        return g, xy, co, op, z, row, c3

    add_channels = channel_adder(CH)
    # (forward, backward) CUDA blocks of ``warps`` warps that must fit on one SM (0: the
    # compiler's choice); a bound caps the registers per thread.
    bounds = [(32 * warps, b) if b else None for b in min_blocks]

    @wp.func
    def batch_width(n: int) -> int:
        """Entries per batch of a list of n: a warp's width in the lanes variant (the lanes load
        one each); the whole list in the plain one (a flat loop: a batch of 1 per entry cost the
        CPU 20-30% in loop overhead)."""
        if wp.static(lanes):
            return warp_width()
        return wp.max(n, 1)

    @wp.func
    def batch_slot(t: int, mask: int):
        """Slot of the t-th entry a warp visits in its batch and the mask left after it: with
        ``cull`` the set bits of the warp's vote in order, else every slot."""
        if wp.static(cull):
            return lowest_bit(mask), clear_lowest(mask)
        return t, mask

    @wp.func
    def staged_alpha(e: vec8, px: float, py: float):
        """(alpha, 1) of staged entry e at pixel centre (px, py) where the loop would blend it
        (before the transmittance test), else (0, 0): the same skips as the one-at-a-time loop."""
        sigma = gauss_exponent(wp.vec2(e[0], e[1]), wp.vec3(e[4], e[5], e[6]), px, py)
        alpha = wp.min(MAX_ALPHA, e[2] * wp.exp(-sigma))
        if sigma > SIGMA_CUTOFF or sigma < 0.0 or alpha < ALPHA_THRESHOLD:
            return float(0.0), int(0)
        return alpha, int(1)

    @wp.func
    def staged_color(slab: wp.uint64, s: int, own_color: wp.vec3, own_g: int, colors: wp.array2d(dtype=vec_t),
                     color_mode: int, n_mod: int, color_rows: wp.array(dtype=wp.int64), chunk: int,
                     n_feat: int) -> vec_t:
        """The colour chunk of slot s: staged (<= 3 channels) or read by its staged Gaussian index
        (zeros without features: the colour table is then a placeholder)."""
        if n_feat == 0:
            return vec_t()
        if wp.static(color_staged):
            c3 = fetch_color(slab, s, own_color)
            v = vec_t()
            for c in range(CH):
                v[c] = c3[c]
            return v
        return colors[color_row(fetch_id(slab, s, own_g), color_mode, n_mod, color_rows), chunk]

    @wp.func
    def blend(acc: vec_t, depth_acc: float, T: float, last: int, alpha: float, color: vec_t, z: float, k: int,
              n_feat: int, depth_mode: int):
        """One entry blended front to back: (acc, depth, T, last, done) after it; done (and the
        entry left out) where it would take T to T_EPS or below."""
        next_T = T * (1.0 - alpha)
        if next_T <= T_EPS:
            return acc, depth_acc, T, last, int(1)
        vis = alpha * T
        a = acc
        if n_feat > 0:
            a = acc + vis * color
        d = depth_acc
        if depth_mode > 0:
            d = depth_acc + vis * z
        return a, d, next_T, k, int(0)

    @wp.kernel(module="unique", enable_backward=False, launch_bounds=bounds[0], module_options={"fast_math": lanes})
    def composite_fwd(
        means2d: wp.array(dtype=wp.vec2),  # [G] projected means, flat over images
        conics: wp.array(dtype=wp.vec3),  # [G]
        opacities: wp.array(dtype=float),  # [G]
        colors: wp.array2d(dtype=vec_t),  # [rows, n_chunks] feature chunks (vector loads)
        color_mode: int,  # 0: row = g, 1: row = g % n_mod, 2: row = color_rows[g]
        n_mod: int,
        color_rows: wp.array(dtype=wp.int64),
        depths: wp.array(dtype=float),  # [G], read when depth_mode > 0
        backgrounds: wp.array(dtype=float),  # [I * n_chunks * CH], read when has_bg
        has_bg: int,
        tile_offsets: wp.array(dtype=wp.int32),  # [I * n_tiles]
        tile_order: wp.array(dtype=wp.int32),  # [I * n_tiles] launch order of the tiles, read when use_order
        use_order: int,
        flatten_ids: wp.array(dtype=wp.int32),  # [n_isects]
        entries: wp.array(dtype=vec6),  # [n_isects] packed geometry (pack_entries), read by the plain loop
        n_isects: int,
        width: int,
        height: int,
        tile_size: int,
        tile_width: int,
        n_tiles: int,
        n_chunks: int,
        n_feat: int,  # feature channels written (<= n_chunks * CH)
        out_stride: int,  # channels per pixel in `render` (n_feat, + 1 with depth)
        depth_mode: int,  # 0: none, 1: D, 2: ED; depth goes to channel n_feat
        tid_offset: int,  # lets the CPU path split one launch over threads
        render: wp.array(dtype=float),  # [I * H * W * out_stride]
        alphas: wp.array(dtype=float),  # [I * H * W]
        last_ids: wp.array(dtype=wp.int32),  # [I * H * W]
    ):
        loc = thread_pixel(wp.tid() + tid_offset, tile_size, tile_width, n_tiles, n_chunks, tile_order, use_order)
        image = loc[0]
        tile = loc[1]
        chunk = loc[2]
        i = loc[3]
        j = loc[4]
        inside = i < height and j < width
        if wp.static(not lanes):
            if not inside:
                return
        px = float(j) + 0.5
        py = float(i) + 0.5
        flat_tile = image * n_tiles + tile
        start = int(tile_offsets[flat_tile])
        end = n_isects
        if flat_tile + 1 < tile_offsets.shape[0]:
            end = int(tile_offsets[flat_tile + 1])

        acc = vec_t()
        depth_acc = float(0.0)
        T = float(1.0)
        last = int(-1)
        done = int(0)  # lanes variant: this pixel is finished, or outside the image
        if not inside:
            done = 1
        lane = lane_id()
        gl, xyl, cnl, opl = no_entry()
        zl = float(0.0)
        mask = int(0)
        if wp.static(cull):  # the box of the warp's pixel centres
            x0, x1, y0, y1 = warp_box(px, py)
        W = batch_width(end - start)  # lanes: each loads one entry of a batch and hands it round
        if wp.static(stage_fwd):
            slab = slab_base()
            # each batch loads the next one's entries while it is composited: the first one here
            gn, xyn, cnn, opn, zn, rn, cn = stage_load(start + lane, int(start + lane < end), depth_mode, n_feat,
                                                       color_mode, n_mod, color_rows, flatten_ids, means2d, conics,
                                                       opacities, depths, colors)
        for b in range(start, end, W):
            nb = end - b
            if wp.static(lanes):
                if warp_all(done) == 1:  # uniform across the warp
                    break
                if wp.static(stage_fwd):
                    gl, xyl, cnl, opl, zl, rl, cl = gn, xyn, cnn, opn, zn, rn, cn  # this batch's entry
                    stage_entry(slab, int(b + lane < end), gl, xyl, cnl, opl, zl, int(color_staged), cl, rl)
                    gn, xyn, cnn, opn, zn, rn, cn = stage_load(b + W + lane, int(b + W + lane < end), depth_mode,
                                                               n_feat, color_mode, n_mod, color_rows, flatten_ids,
                                                               means2d, conics, opacities, depths, colors)
                else:
                    if b + lane < end:
                        gl, xyl, cnl, opl = load_entry(b + lane, flatten_ids, means2d, conics, opacities)
                nb = wp.min(W, end - b)
                if wp.static(cull):  # the batch's entries that may touch this warp's pixels
                    mask = warp_ballot(int(b + lane < end) * may_touch(xyl, cnl, opl, x0, x1, y0, y1))
                    nb = bit_count(mask)
            if wp.static(stage_fwd):  # two entries at a time
                for t in range(0, nb, 2):
                    s, mask = batch_slot(t, mask)
                    s2 = s
                    two = int(t + 1 < nb)
                    if two == 1:
                        s2, mask = batch_slot(t + 1, mask)
                    if done == 1:
                        continue
                    own = pack_geometry(xyl, cnl, opl, zl)
                    e = fetch_geometry(slab, s, own)
                    e2 = fetch_geometry(slab, s2, own)
                    a1, ok1 = staged_alpha(e, px, py)
                    a2, ok2 = staged_alpha(e2, px, py)
                    if ok1 == 1:  # (colours read only for entries that blend, as the loop below)
                        c1 = staged_color(slab, s, cl, gl, colors, color_mode, n_mod, color_rows, chunk, n_feat)
                        acc, depth_acc, T, last, done = blend(acc, depth_acc, T, last, a1, c1, e[3], b + s, n_feat,
                                                              depth_mode)
                    if ok2 == 1 and two == 1 and done == 0:
                        c2 = staged_color(slab, s2, cl, gl, colors, color_mode, n_mod, color_rows, chunk, n_feat)
                        acc, depth_acc, T, last, done = blend(acc, depth_acc, T, last, a2, c2, e2[3], b + s2, n_feat,
                                                              depth_mode)
            else:
                for t in range(nb):
                    s, mask = batch_slot(t, mask)
                    k = b + s
                    if wp.static(lanes):
                        g, xy, co, op = shfl_entry(gl, xyl, cnl, opl, s)
                        if done == 1:  # a finished lane stays in step with its warp
                            continue
                    else:
                        xy, co, op = packed_entry(entries[k])
                    sigma = gauss_exponent(xy, co, px, py)
                    if sigma > SIGMA_CUTOFF:
                        continue
                    alpha = wp.min(MAX_ALPHA, op * wp.exp(-sigma))
                    if sigma < 0.0 or alpha < ALPHA_THRESHOLD:
                        continue
                    next_T = T * (1.0 - alpha)
                    if next_T <= T_EPS:
                        done = 1
                        if wp.static(lanes):  # the lanes stay in step with the warp
                            continue
                        else:
                            break
                    vis = alpha * T
                    if wp.static(not lanes):
                        g = int(flatten_ids[k])
                    if n_feat > 0:
                        acc = acc + vis * colors[color_row(g, color_mode, n_mod, color_rows), chunk]
                    if depth_mode > 0:
                        depth_acc = depth_acc + vis * depths[g]
                    last = k
                    T = next_T

        if wp.static(lanes):
            if not inside:
                return
        pix = (image * height + i) * width + j
        if has_bg == 1:
            for c in range(CH):
                acc[c] = acc[c] + T * backgrounds[(image * n_chunks + chunk) * CH + c]
        base = pix * out_stride + chunk * CH
        for c in range(CH):
            if chunk * CH + c < n_feat:
                render[base + c] = acc[c]
        if chunk == 0:
            a = 1.0 - T
            alphas[pix] = a
            last_ids[pix] = wp.int32(last)
            if depth_mode == 1:
                render[pix * out_stride + n_feat] = depth_acc
            elif depth_mode == 2:
                render[pix * out_stride + n_feat] = depth_acc / wp.max(a, ED_EPS)

    @wp.kernel(module="unique", enable_backward=False, launch_bounds=bounds[1], module_options={"fast_math": lanes})
    def composite_bwd(
        means2d: wp.array(dtype=wp.vec2),
        conics: wp.array(dtype=wp.vec3),
        opacities: wp.array(dtype=float),
        colors: bwd_colors_t,  # the table as in the forward (vector_bwd) or flat, read channel by channel
        color_mode: int,
        n_mod: int,
        color_rows: wp.array(dtype=wp.int64),
        depths: wp.array(dtype=float),
        backgrounds: wp.array(dtype=float),
        has_bg: int,
        tile_offsets: wp.array(dtype=wp.int32),
        tile_order: wp.array(dtype=wp.int32),
        use_order: int,
        flatten_ids: wp.array(dtype=wp.int32),
        entries: wp.array(dtype=vec6),
        n_isects: int,
        width: int,
        height: int,
        tile_size: int,
        tile_width: int,
        n_tiles: int,
        n_chunks: int,
        n_feat: int,
        out_stride: int,
        depth_mode: int,
        tid_offset: int,
        # forward results
        render: wp.array(dtype=float),
        alphas: wp.array(dtype=float),
        last_ids: wp.array(dtype=wp.int32),
        # incoming gradients
        v_render: wp.array(dtype=float),
        v_alphas: wp.array(dtype=float),
        # outgoing gradients (accumulated)
        v_means2d: wp.array(dtype=wp.vec2),
        v_conics: wp.array(dtype=wp.vec3),
        v_opacities: wp.array(dtype=float),
        v_colors: bwd_colors_t,  # like colors
        v_depths: wp.array(dtype=float),
        v_means2d_abs: wp.array(dtype=wp.vec2),
        want_abs: int,
    ):
        """Back to front over the contributors of one pixel, undoing T by division by (1 - alpha).

        The 32 lanes of a warp (pixels of one tile) walk the same intersections in lock step, from
        the warp's last contributor down, so that their gradients can be summed across lanes and
        written with one set of atomics per warp. Lanes therefore never leave the loop early.
        """
        loc = thread_pixel(wp.tid() + tid_offset, tile_size, tile_width, n_tiles, n_chunks, tile_order, use_order)
        image = loc[0]
        tile = loc[1]
        chunk = loc[2]
        i = loc[3]
        j = loc[4]
        inside = i < height and j < width
        flat_tile = image * n_tiles + tile
        start = int(tile_offsets[flat_tile])
        pix = (image * height + wp.min(i, height - 1)) * width + wp.min(j, width - 1)
        last = start - 1
        if inside:
            last = int(last_ids[pix])
        warp_last = warp_max(last)
        if warp_last < start:
            return
        px = float(j) + 0.5
        py = float(i) + 0.5

        v_c = vec_t()
        v_a = float(0.0)
        v_d = float(0.0)
        a_final = float(0.0)
        bg_dot = float(0.0)
        if inside:
            base = pix * out_stride + chunk * CH
            for c in range(CH):
                if chunk * CH + c < n_feat:
                    v_c[c] = v_render[base + c]
            a_final = alphas[pix]
            if chunk == 0:
                v_a = v_alphas[pix]
                if depth_mode == 1:
                    v_d = v_render[pix * out_stride + n_feat]
                elif depth_mode == 2:
                    v_ed = v_render[pix * out_stride + n_feat]
                    v_d = v_ed / wp.max(a_final, ED_EPS)
                    if a_final > ED_EPS:
                        v_a = v_a - v_ed * render[pix * out_stride + n_feat] / a_final
            if has_bg == 1:
                for c in range(CH):
                    bg_dot = bg_dot + backgrounds[(image * n_chunks + chunk) * CH + c] * v_c[c]
        T_final = 1.0 - a_final
        lane = lane_id()

        T = T_final
        buf = vec_t()
        dbuf = float(0.0)
        gl, xyl, cnl, opl = no_entry()
        zl = float(0.0)
        mask = int(0)
        if wp.static(cull):
            x0, x1, y0, y1 = warp_box(px, py)
        W = batch_width(warp_last - start + 1)  # batches from the warp's last contributor down
        if wp.static(stage_bwd):
            slab = slab_base()
        for bb in range(0, warp_last - start + 1, W):
            b = warp_last - bb
            nb = b - start + 1
            if wp.static(lanes):
                if wp.static(stage_bwd):
                    # loaded as the batch starts, not prefetched as in the forward: 12 registers
                    # fewer across the loop. H200, D = 3: forward+backward 3.34-3.38 vs 3.59-3.72 ms.
                    gl, xyl, cnl, opl, zl, rl, cl = stage_load(b - lane, int(b - lane >= start), depth_mode, n_feat,
                                                               color_mode, n_mod, color_rows, flatten_ids, means2d,
                                                               conics, opacities, depths, colors)
                    stage_entry(slab, int(b - lane >= start), gl, xyl, cnl, opl, zl, int(color_staged), cl, rl)
                nb = wp.min(W, b - start + 1)
                if wp.static(cull):
                    mask = warp_ballot(int(b - lane >= start) * may_touch(xyl, cnl, opl, x0, x1, y0, y1))
                    nb = bit_count(mask)
            for t in range(nb):
                s, mask = batch_slot(t, mask)
                k = b - s
                if wp.static(stage_bwd):
                    e = fetch_geometry(slab, s, pack_geometry(xyl, cnl, opl, zl))
                    xy = wp.vec2(e[0], e[1])
                    opac = e[2]
                    co = wp.vec3(e[4], e[5], e[6])
                else:  # the plain loop (stage_bwd is lanes)
                    xy, co, opac = packed_entry(entries[k])
                dx = xy[0] - px
                dy = xy[1] - py
                sigma = gauss_exponent(xy, co, px, py)
                valid = int(0)
                vis = float(0.0)
                alpha = float(0.0)
                if inside and k <= last and sigma >= 0.0 and sigma <= SIGMA_CUTOFF:
                    vis = wp.exp(-sigma)
                    alpha = wp.min(MAX_ALPHA, opac * vis)
                    if alpha >= ALPHA_THRESHOLD:
                        valid = 1
                if warp_any(valid) == 0:
                    continue
                if wp.static(stage_bwd):
                    g = fetch_id(slab, s, gl)
                else:
                    g = int(flatten_ids[k])
                if wp.static(stage_bwd and color_staged):
                    row = fetch_row(slab, s, rl)
                    c3 = fetch_color(slab, s, cl)
                else:
                    row = color_row(g, color_mode, n_mod, color_rows)
                cbase = (row * n_chunks + chunk) * CH
                fac = float(0.0)  # this lane's weight of the Gaussian's colour (0 where not valid)
                v_xy = wp.vec2()
                v_conic = wp.vec3()
                v_op = float(0.0)
                v_z = float(0.0)
                if valid == 1:
                    ra = 1.0 / (1.0 - alpha)
                    T = T * ra
                    fac = alpha * T
                    v_alpha = float(0.0)
                    if n_feat > 0:
                        if wp.static(not vector_bwd):
                            # Channel by channel: no CH-wide temporaries, which made the CH = 32
                            # and 64 variants spill registers on CUDA.
                            for c in range(CH):
                                if wp.static(stage_bwd and color_staged):
                                    cc = c3[c]
                                else:
                                    cc = colors[cbase + c]
                                v_alpha = v_alpha + (cc * T - buf[c] * ra) * v_c[c]
                                buf[c] = buf[c] + fac * cc
                        else:
                            cv = colors[row, chunk]
                            v_alpha = chunk_sum(wp.cw_mul(cv * T - buf * ra, v_c))
                            buf = buf + fac * cv
                    v_alpha = v_alpha + T_final * ra * (v_a - bg_dot)
                    if depth_mode > 0 and chunk == 0:
                        if wp.static(stage_bwd):
                            z = e[3]
                        else:
                            z = depths[g]
                        v_z = fac * v_d
                        v_alpha = v_alpha + (z * T - dbuf * ra) * v_d
                        dbuf = dbuf + fac * z
                    if opac * vis <= MAX_ALPHA:
                        v_sigma = -opac * vis * v_alpha
                        v_xy = wp.vec2(v_sigma * (co[0] * dx + co[1] * dy), v_sigma * (co[1] * dx + co[2] * dy))
                        v_conic = wp.vec3(0.5 * v_sigma * dx * dx, v_sigma * dx * dy, 0.5 * v_sigma * dy * dy)
                        v_op = vis * v_alpha
                # Sum over the warp's lanes (all of them reach this point) and add to the Gaussian.
                if n_feat > 0:
                    if wp.static(lanes):
                        add_channels(fac, v_c, v_colors, cbase, wp.min(CH, n_feat - chunk * CH))
                    elif wp.static(vector_bwd):  # the CPU's one-lane "warp": plain adds (per-thread buffers)
                        v_colors[row, chunk] = v_colors[row, chunk] + fac * v_c
                    else:
                        for c in range(CH):
                            v_colors[cbase + c] = v_colors[cbase + c] + fac * v_c[c]
                if want_abs == 1:  # uniform across the warp: only when absgrad is asked for
                    v_abs = wp.vec2(warp_sum(wp.abs(v_xy[0])), warp_sum(wp.abs(v_xy[1])))
                    if lane == 0:
                        wp.atomic_add(v_means2d_abs, g, v_abs)
                add_geometry(g, v_xy, v_conic, v_op, v_z, int(depth_mode > 0 and chunk == 0),
                             v_means2d, v_conics, v_opacities, v_depths)

    return composite_fwd, composite_bwd
