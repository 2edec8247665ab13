"""Tile binning: intersections per Gaussian, sort keys, and per-tile offsets (gsplat 1.5.3 layout).

A key is ``image_id << (32 + tile_bits) | tile_id << 32 | depth_bits`` where ``depth_bits`` is the
float32 depth reinterpreted as uint32 (order-preserving for positive depths).
"""

import warp as wp


@wp.func
def tile_rect(mean: wp.vec2, radius: wp.vec2i, tile_size: int, tile_width: int, tile_height: int) -> wp.vec4i:
    """[x_min, y_min, x_max, y_max) of the tiles a Gaussian's box touches, clamped to the grid."""
    ts = float(tile_size)
    rx = float(radius[0]) / ts
    ry = float(radius[1]) / ts
    tx = mean[0] / ts
    ty = mean[1] / ts
    x0 = wp.clamp(int(wp.floor(tx - rx)), 0, tile_width)
    y0 = wp.clamp(int(wp.floor(ty - ry)), 0, tile_height)
    x1 = wp.clamp(int(wp.ceil(tx + rx)), 0, tile_width)
    y1 = wp.clamp(int(wp.ceil(ty + ry)), 0, tile_height)
    return wp.vec4i(x0, y0, x1, y1)


@wp.func
def tile_count(mean: wp.vec2, radius: wp.vec2i, tile_size: int, tile_width: int, tile_height: int) -> int:
    """Tiles a Gaussian's box touches (0 unless both radii are positive)."""
    if radius[0] <= 0 or radius[1] <= 0:
        return 0
    rect = tile_rect(mean, radius, tile_size, tile_width, tile_height)
    return (rect[2] - rect[0]) * (rect[3] - rect[1])


@wp.kernel
def tiles_per_gauss_kernel(
    means2d: wp.array(dtype=wp.vec2),
    radii: wp.array(dtype=wp.vec2i),
    tile_size: int,
    tile_width: int,
    tile_height: int,
    counts: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    counts[i] = tile_count(means2d[i], radii[i], tile_size, tile_width, tile_height)


@wp.kernel
def isect_fill_kernel(
    means2d: wp.array(dtype=wp.vec2),
    radii: wp.array(dtype=wp.vec2i),
    depth_bits: wp.array(dtype=wp.int32),
    cum_counts: wp.array(dtype=wp.int32),  # inclusive scan of tiles per Gaussian
    image_ids: wp.array(dtype=wp.int64),  # packed mode: image of each entry
    packed: int,
    n_per_image: int,  # unpacked mode: Gaussians per image
    tile_size: int,
    tile_width: int,
    tile_height: int,
    tile_bits: int,
    isect_ids: wp.array(dtype=wp.int64),
    flatten_ids: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    r = radii[i]
    if r[0] <= 0 or r[1] <= 0:
        return
    rect = tile_rect(means2d[i], r, tile_size, tile_width, tile_height)
    iid = wp.int64(0)
    if packed == 1:
        iid = image_ids[i]
    else:
        iid = wp.int64(i // n_per_image)
    base = (iid << wp.int64(32 + tile_bits)) | (wp.int64(depth_bits[i]) & wp.int64(0xFFFFFFFF))
    cur = int(0)
    if i > 0:
        cur = int(cum_counts[i - 1])
    for ty in range(rect[1], rect[3]):
        for tx in range(rect[0], rect[2]):
            tile_id = wp.int64(ty * tile_width + tx)
            isect_ids[cur] = base | (tile_id << wp.int64(32))
            flatten_ids[cur] = wp.int32(i)
            cur = cur + 1


@wp.kernel
def isect_offset_kernel(
    isect_ids: wp.array(dtype=wp.int64),
    n_isects: int,
    n_tiles: int,
    tile_bits: int,
    offsets: wp.array(dtype=wp.int32),  # [I * n_tiles]
):
    """offsets[t] = first sorted intersection of (image, tile) t; empty tiles point at the next one."""
    i = wp.tid()
    key = isect_ids[i]
    tile_mask = (wp.int64(1) << wp.int64(tile_bits)) - wp.int64(1)
    cur = int((key >> wp.int64(32 + tile_bits))) * n_tiles + int((key >> wp.int64(32)) & tile_mask)
    if i == 0:
        for t in range(0, cur + 1):
            offsets[t] = 0
    else:
        prev_key = isect_ids[i - 1]
        prev = int((prev_key >> wp.int64(32 + tile_bits))) * n_tiles + int((prev_key >> wp.int64(32)) & tile_mask)
        for t in range(prev + 1, cur + 1):
            offsets[t] = wp.int32(i)
    if i == n_isects - 1:
        for t in range(cur + 1, offsets.shape[0]):
            offsets[t] = wp.int32(n_isects)


@wp.kernel
def tile_order_keys_kernel(
    offsets: wp.array(dtype=wp.int32),  # [T] flat isect_offsets
    n_tiles_all: int,
    n_isects: int,
    keys: wp.array(dtype=wp.int32),  # [2 T] (the sort's scratch behind)
    tiles: wp.array(dtype=wp.int32),  # [2 T]
):
    """Sort key of tile t that puts the busiest tiles first (n_isects - its intersections), and t."""
    t = wp.tid()
    end = n_isects
    if t + 1 < n_tiles_all:
        end = int(offsets[t + 1])
    keys[t] = wp.int32(n_isects - (end - int(offsets[t])))
    tiles[t] = wp.int32(t)
