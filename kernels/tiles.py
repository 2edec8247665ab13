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
    offset: int,  # first entry of this launch (CPU launches are split over threads)
    counts: wp.array(dtype=wp.int32),
):
    i = wp.tid() + offset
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
    offset: int,  # first entry of this launch
    isect_ids: wp.array(dtype=wp.int64),
    flatten_ids: wp.array(dtype=wp.int32),
):
    i = wp.tid() + offset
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


@wp.func
def tile_prefix(t: int, n_tiles: int, tile_bits: int) -> wp.int64:
    """The smallest key of flat tile t (tile t % n_tiles of image t // n_tiles)."""
    image = t // n_tiles
    return (wp.int64(image) << wp.int64(32 + tile_bits)) | (wp.int64(t - image * n_tiles) << wp.int64(32))


@wp.func
def lower_bound(keys: wp.array(dtype=wp.int64), n: int, target: wp.int64) -> int:
    """First index of the sorted keys[:n] whose key is >= target (n if none)."""
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < target:
            lo = mid + 1
        else:
            hi = mid
    return lo


@wp.kernel
def tile_offsets_kernel(
    isect_ids: wp.array(dtype=wp.int64),  # sorted keys
    n_isects: int,
    n_tiles: int,
    tile_bits: int,
    with_order: int,
    offset: int,  # first flat tile of this launch
    offsets: wp.array(dtype=wp.int32),  # [I * n_tiles]
    order_keys: wp.array(dtype=wp.int32),  # written when with_order: [I * n_tiles] (+ the sort's scratch)
    order_tiles: wp.array(dtype=wp.int32),
):
    """offsets[t] = first sorted intersection of flat tile t (empty tiles point at the next one),
    by binary search; with_order also the key that sorts the busiest tiles first (n_isects minus
    the tile's intersections) and t."""
    t = wp.tid() + offset
    start = lower_bound(isect_ids, n_isects, tile_prefix(t, n_tiles, tile_bits))
    offsets[t] = wp.int32(start)
    if with_order == 1:
        end = lower_bound(isect_ids, n_isects, tile_prefix(t + 1, n_tiles, tile_bits))
        order_keys[t] = wp.int32(n_isects - (end - start))
        order_tiles[t] = wp.int32(t)
