"""Warp kernel of ``rasterize_to_indices_in_range``: which Gaussians each pixel blends, in order."""

from __future__ import annotations

import warp as wp

from .composite import ALPHA_THRESHOLD, MAX_ALPHA, SIGMA_CUTOFF, T_EPS, gauss_exponent


@wp.kernel
def indices_in_range_kernel(
    offset: int,  # first pixel of this launch (flat over [I, H, W])
    range_start: int,  # batches of ``batch`` intersections of each tile, [range_start, range_end)
    range_end: int,
    batch: int,
    n_gauss: int,
    n_isects: int,
    width: int,
    height: int,
    tile_size: int,
    tile_width: int,
    tile_height: int,
    means2d: wp.array(dtype=wp.vec2),  # [I * N]
    conics: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),
    tile_offsets: wp.array(dtype=wp.int32),  # [I * th * tw]
    flatten_ids: wp.array(dtype=wp.int32),
    transmittances: wp.array(dtype=float),  # [I * H * W]
    starts: wp.array(dtype=wp.int64),  # [I * H * W] first output slot of each pixel (write pass)
    write: int,  # 0: count, 1: write
    counts: wp.array(dtype=wp.int32),  # [I * H * W] written by the count pass
    gaussian_ids: wp.array(dtype=wp.int64),  # written by the write pass
    pixel_ids: wp.array(dtype=wp.int64),  # flat over [I, H, W]
):
    """One thread per pixel walks its tile's intersections in the range as the compositing loops
    do (same skips, same stop where T would reach T_EPS), from the given transmittance."""
    tid = wp.tid() + offset
    hw = width * height
    image = tid // hw
    pix = tid - image * hw
    i = pix // width
    j = pix - i * width
    n_tiles = tile_width * tile_height
    tile = image * n_tiles + (i // tile_size) * tile_width + j // tile_size
    start = int(tile_offsets[tile])
    end = n_isects
    if tile + 1 < tile_offsets.shape[0]:
        end = int(tile_offsets[tile + 1])
    lo = wp.min(start + range_start * batch, end)
    hi = wp.min(start + range_end * batch, end)
    T = transmittances[tid]
    px = float(j) + 0.5
    py = float(i) + 0.5
    base = wp.int64(0)
    if write == 1:
        base = starts[tid]
    cnt = int(0)
    for k in range(lo, hi):
        g = int(flatten_ids[k])
        sigma = gauss_exponent(means2d[g], conics[g], px, py)
        if sigma > SIGMA_CUTOFF:
            continue
        alpha = wp.min(MAX_ALPHA, opacities[g] * wp.exp(-sigma))
        if sigma < 0.0 or alpha < ALPHA_THRESHOLD:
            continue
        next_T = T * (1.0 - alpha)
        if next_T <= T_EPS:
            break
        if write == 1:
            gaussian_ids[base + wp.int64(cnt)] = wp.int64(g % n_gauss)
            pixel_ids[base + wp.int64(cnt)] = wp.int64(tid)
        cnt += 1
        T = next_T
    if write == 0:
        counts[tid] = cnt
