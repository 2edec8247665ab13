"""Compositing with the Gaussians evaluated in 3D along each pixel's ray (gsplat 1.5.3's
``rasterize_to_pixels_eval3d``, the 3DGUT renderer).

A Gaussian's response on a ray is its maximum along the ray: with M = diag(1 / scale) R^T,
o' = M (o - mean) and d' = M d / |M d| in the Gaussian's whitened frame, the squared distance of
the ray from the centre there is |d' x o'|^2 and the response exp(-|d' x o'|^2 / 2). The blend is
the 2D compositing's (front to back, alpha = min(0.999, opacity response) from 1/255 on, stop
before T falls to 1e-4, no exp beyond the exponent 5.55 that no opacity <= 1 survives); the
backward walks back to front and recovers T by division, as there.

One thread per pixel (image-major, row-major) walks its tile's list; features, the depth channel
included, are D floats per entry. The same loop runs on CUDA and the CPU (there split over
threads, each with its own gradient buffers).
"""

import warp as wp

from .composite import ALPHA_THRESHOLD, MAX_ALPHA, SIGMA_CUTOFF, T_EPS, tile_range


@wp.func
def safe_normalize(v: wp.vec3) -> wp.vec3:
    n = wp.length(v)
    if n > 0.0:
        return v / n
    return v


@wp.func
def gaussian_row(g: int, C: int, N: int) -> int:
    """Row in the [B * N] Gaussian tables of dense entry g = (b * C + c) * N + n."""
    return (g // (C * N)) * N + g % N


@wp.func
def ray_response(M: wp.mat33, mean: wp.vec3, o: wp.vec3, d: wp.vec3):
    """(o - mean, o' = M (o - mean), M d, d' = M d / |M d|, d' x o', sigma = |d' x o'|^2 / 2) of
    one Gaussian on one ray: its response there is exp(-sigma)."""
    om = o - mean
    gro = M * om
    grd = M * d
    grd_n = safe_normalize(grd)
    gc = wp.cross(grd_n, gro)
    return om, gro, grd, grd_n, gc, 0.5 * wp.dot(gc, gc)


@wp.func
def pixel_tile_range(t: int, width: int, height: int, tile_size: int, tile_width: int, n_tiles: int,
                     tile_offsets: wp.array(dtype=wp.int32), n_isects: int) -> wp.vec2i:
    """The intersections of the tile of pixel t (image-major, row-major)."""
    image = t // (width * height)
    i = (t // width) % height
    j = t % width
    return tile_range(tile_offsets, image * n_tiles + (i // tile_size) * tile_width + j // tile_size, n_isects)


@wp.kernel(enable_backward=False)
def eval3d_fwd(
    means: wp.array(dtype=wp.vec3),  # [B * N] world
    iscl: wp.array(dtype=wp.mat33),  # [B * N] M = diag(1 / scale) R^T
    opacities: wp.array(dtype=float),  # [B * C * N]
    colors: wp.array(dtype=float),  # [B * C * N * D]
    D: int,
    backgrounds: wp.array(dtype=float),  # [I * D], read when has_bg
    has_bg: int,
    ray_o: wp.array(dtype=wp.vec3),  # [I * H * W]
    ray_d: wp.array(dtype=wp.vec3),
    ray_ok: wp.array(dtype=wp.int32),
    tile_offsets: wp.array(dtype=wp.int32),  # [I * n_tiles]
    flatten_ids: wp.array(dtype=wp.int32),
    n_isects: int,
    width: int,
    height: int,
    tile_size: int,
    tile_width: int,
    n_tiles: int,
    C: int,
    N: int,
    tid_offset: int,
    render: wp.array(dtype=float),  # [I * H * W * D]
    alphas: wp.array(dtype=float),  # [I * H * W]
    last_ids: wp.array(dtype=wp.int32),  # [I * H * W]
):
    t = wp.tid() + tid_offset
    image = t // (width * height)
    base = t * D
    for c in range(D):
        render[base + c] = 0.0
    T = float(1.0)
    last = int(-1)
    if ray_ok[t] == 1:
        o = ray_o[t]
        d = ray_d[t]
        rng = pixel_tile_range(t, width, height, tile_size, tile_width, n_tiles, tile_offsets, n_isects)
        for k in range(rng[0], rng[1]):
            g = int(flatten_ids[k])
            row = gaussian_row(g, C, N)
            om, gro, grd, grd_n, gc, sigma = ray_response(iscl[row], means[row], o, d)
            if sigma > SIGMA_CUTOFF:  # (as the 2D loops: no opacity <= 1 reaches the threshold there)
                continue
            alpha = wp.min(MAX_ALPHA, opacities[g] * wp.exp(-sigma))
            if alpha < ALPHA_THRESHOLD:
                continue
            next_T = T * (1.0 - alpha)
            if next_T <= T_EPS:
                break
            vis = alpha * T
            for c in range(D):
                render[base + c] = render[base + c] + vis * colors[g * D + c]
            last = k
            T = next_T
    if has_bg == 1:
        for c in range(D):
            render[base + c] = render[base + c] + T * backgrounds[image * D + c]
    alphas[t] = 1.0 - T
    last_ids[t] = wp.int32(last)


@wp.kernel(enable_backward=False)
def eval3d_bwd(
    means: wp.array(dtype=wp.vec3),
    iscl: wp.array(dtype=wp.mat33),
    opacities: wp.array(dtype=float),
    colors: wp.array(dtype=float),
    D: int,
    backgrounds: wp.array(dtype=float),
    has_bg: int,
    ray_o: wp.array(dtype=wp.vec3),
    ray_d: wp.array(dtype=wp.vec3),
    ray_ok: wp.array(dtype=wp.int32),
    tile_offsets: wp.array(dtype=wp.int32),
    flatten_ids: wp.array(dtype=wp.int32),
    n_isects: int,
    width: int,
    height: int,
    tile_size: int,
    tile_width: int,
    n_tiles: int,
    C: int,
    N: int,
    tid_offset: int,
    alphas: wp.array(dtype=float),
    last_ids: wp.array(dtype=wp.int32),
    v_render: wp.array(dtype=float),  # [I * H * W * D]
    v_alphas: wp.array(dtype=float),  # [I * H * W]
    buf: wp.array(dtype=float),  # [I * H * W * D] scratch: the colour behind the current entry
    v_means: wp.array(dtype=wp.vec3),  # [B * N] (accumulated)
    v_iscl: wp.array(dtype=wp.mat33),  # [B * N]
    v_opacities: wp.array(dtype=float),  # [B * C * N]
    v_colors: wp.array(dtype=float),  # [B * C * N * D]
):
    t = wp.tid() + tid_offset
    last = int(last_ids[t])
    if ray_ok[t] == 0 or last < 0:
        return
    image = t // (width * height)
    base = t * D
    o = ray_o[t]
    d = ray_d[t]
    T_final = 1.0 - alphas[t]
    T = T_final
    bg_dot = float(0.0)
    for c in range(D):
        buf[base + c] = 0.0
        if has_bg == 1:
            bg_dot = bg_dot + backgrounds[image * D + c] * v_render[base + c]
    v_a = v_alphas[t]
    start = pixel_tile_range(t, width, height, tile_size, tile_width, n_tiles, tile_offsets, n_isects)[0]
    for kk in range(last - start + 1):
        k = last - kk
        g = int(flatten_ids[k])
        row = gaussian_row(g, C, N)
        M = iscl[row]
        om, gro, grd, grd_n, gc, sigma = ray_response(M, means[row], o, d)
        if sigma > SIGMA_CUTOFF:
            continue
        vis = wp.exp(-sigma)
        op = opacities[g]
        alpha = wp.min(MAX_ALPHA, op * vis)
        if alpha < ALPHA_THRESHOLD:
            continue
        ra = 1.0 / (1.0 - alpha)
        T = T * ra
        fac = alpha * T
        v_alpha = float(0.0)
        for c in range(D):
            cc = colors[g * D + c]
            vr = v_render[base + c]
            v_alpha = v_alpha + (cc * T - buf[base + c] * ra) * vr
            buf[base + c] = buf[base + c] + fac * cc
            wp.atomic_add(v_colors, g * D + c, fac * vr)
        v_alpha = v_alpha + T_final * ra * (v_a - bg_dot)
        if op * vis <= MAX_ALPHA:
            v_gd = -0.5 * vis * op * v_alpha  # d loss / d |d' x o'|^2
            v_gc = 2.0 * v_gd * gc
            v_grd_n = wp.cross(gro, v_gc)
            v_gro = wp.cross(v_gc, grd_n)
            v_grd = v_grd_n
            n2 = wp.dot(grd, grd)
            if n2 > 0.0:  # through the normalisation
                il = 1.0 / wp.sqrt(n2)
                v_grd = il * v_grd_n - (il * il * il * wp.dot(v_grd_n, grd)) * grd
            wp.atomic_add(v_iscl, row, wp.outer(v_grd, d) + wp.outer(v_gro, om))
            wp.atomic_add(v_means, row, -(wp.transpose(M) * v_gro))
            wp.atomic_add(v_opacities, g, vis * v_alpha)
