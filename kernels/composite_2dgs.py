"""Per-pixel compositing of 2D Gaussians (surfels), forward and a hand-written backward
(gsplat 1.5.3 semantics, ``RasterizeToPixels2DGSFwd.cu`` / ``Bwd.cu``).

Each thread owns one pixel and walks its tile's depth-sorted list. A surfel's weight at pixel
centre (px, py) is exp(-0.5 min(|s|^2, 2 |mean2d - (px, py)|^2)), where s is the ray-splat
intersection in the surfel's (u, v) frame, found from its ray transform rows (u_M, v_M, w_M) as
the cross product of the planes px w_M - u_M and py w_M - v_M; the second term is the 2D
low-pass filter that keeps surfels seen edge-on visible. Besides the colours [D] and alpha, a
pixel gets the blended camera-space normal, the distortion (the L1 form of Mip-NeRF 360's loss,
over the last colour channel as depth) and the median depth (the last channel of the last surfel
met while the transmittance was above 0.5).

The backward walks each pixel's list back to front from the last contributing entry, recovering
the transmittance by division, with scalar running sums of the later entries' contributions.
"""

import functools

import warp as wp

from .composite import ALPHA_THRESHOLD, MAX_ALPHA, T_EPS, thread_pixel, tile_range

# gsplat's FILTER_INV_SQUARE_2DGS: the 2D filter's exponent is 2 |d|^2 (a Gaussian of variance 1/2 px^2)
FILTER_INV_SQUARE = wp.constant(2.0)
# 2 x 5.55: exp(-5.55) < 1/255 (ln 255 = 5.5413; the margin covers rounding)
CULL_W = wp.constant(11.1)


@wp.func
def surfel_hit(M: wp.mat33, xy: wp.vec2, opac: float, px: float, py: float):
    """(hit, |s|^2, 2 |d|^2, s, h_u, h_v, cross) of one surfel at a pixel centre. hit is 0 where
    the ray misses the surfel's plane, or where both exponent terms exceed CULL_W: there no
    opacity <= 1 reaches the alpha threshold, so the loops would skip the surfel anyway (the
    test needs no division, and the exp is skipped)."""
    w_M = wp.vec3(M[2, 0], M[2, 1], M[2, 2])
    h_u = px * w_M - wp.vec3(M[0, 0], M[0, 1], M[0, 2])
    h_v = py * w_M - wp.vec3(M[1, 0], M[1, 1], M[1, 2])
    cr = wp.cross(h_u, h_v)
    dx = xy[0] - px
    dy = xy[1] - py
    w2 = FILTER_INV_SQUARE * (dx * dx + dy * dy)
    hit = int(cr[2] != 0.0)
    if opac <= 1.0 and w2 > CULL_W and cr[0] * cr[0] + cr[1] * cr[1] > CULL_W * (cr[2] * cr[2]):
        hit = 0
    s = wp.vec2(0.0, 0.0)
    if hit == 1:
        s = wp.vec2(cr[0] / cr[2], cr[1] / cr[2])
    return hit, s[0] * s[0] + s[1] * s[1], w2, s, h_u, h_v, cr


#: colour widths with a compiled variant that keeps the pixel's colours in registers (colours
#: are zero-padded to the next one); wider colours use the variant of width 0, which
#: accumulates in the output array
CHUNKS = (1, 2, 3, 4, 8, 16, 32)


def chunk_for(n_feat: int) -> int:
    """The kernel variant's colour width for ``n_feat`` channels (0: the unbounded variant)."""
    for ch in CHUNKS:
        if ch >= n_feat:
            return ch
    return 0


vec12 = wp.types.vector(length=12, dtype=wp.float32)


@wp.kernel(enable_backward=False)
def pack_surfels(
    flatten_ids: wp.array(dtype=wp.int32),
    ray_transforms: wp.array(dtype=wp.mat33),
    means2d: wp.array(dtype=wp.vec2),
    opacities: wp.array(dtype=float),
    k_start: int,
    entries: wp.array(dtype=vec12),
):
    """entries[k] = (ray transform row-major, mean x, y, opacity) of sorted intersection k: the
    packed (CPU) loops walk their tile's list in this copy, one sequential load per entry instead
    of a chain of dependent ones through ``flatten_ids``."""
    k = wp.tid() + k_start
    g = flatten_ids[k]
    M = ray_transforms[g]
    xy = means2d[g]
    entries[k] = vec12(M[0, 0], M[0, 1], M[0, 2], M[1, 0], M[1, 1], M[1, 2], M[2, 0], M[2, 1], M[2, 2],
                       xy[0], xy[1], opacities[g])


@functools.cache
def composite_2dgs_kernels(CH: int, packed: bool = False):
    """(forward, backward) compositing kernels for colours padded to ``CH`` channels per row
    (``CH`` 0: ``n_feat`` per row, any number). With ``packed`` (the CPU's) the loops read each
    entry's geometry from ``entries`` (:func:`pack_surfels`) and its Gaussian id only where it
    blends. CPU, 20k surfels, 256x256, RGB+ED, one thread, three alternations: forward kernel
    122-131 against 162-174 ms, backward 150-186 against 182-194 ms; renders and gradients
    bitwise the same."""
    vec_t = wp.types.vector(length=max(CH, 1), dtype=float)

    @wp.func
    def entry_geometry(
        k: int,
        entries: wp.array(dtype=vec12),
        flatten_ids: wp.array(dtype=wp.int32),
        ray_transforms: wp.array(dtype=wp.mat33),
        means2d: wp.array(dtype=wp.vec2),
        opacities: wp.array(dtype=float),
    ):
        """(Gaussian, ray transform, mean, opacity) of sorted intersection k. The packed loops
        get -1 for the Gaussian and read it from ``flatten_ids`` only where the entry blends."""
        if wp.static(packed):
            e = entries[k]
            M = wp.mat33(e[0], e[1], e[2], e[3], e[4], e[5], e[6], e[7], e[8])
            return int(-1), M, wp.vec2(e[9], e[10]), e[11]
        g = int(flatten_ids[k])
        return g, ray_transforms[g], means2d[g], opacities[g]

    @wp.kernel(module="unique", enable_backward=False)
    def composite_2dgs_fwd_kernel(
        means2d: wp.array(dtype=wp.vec2),  # [G] flat over images (or packed)
        ray_transforms: wp.array(dtype=wp.mat33),  # [G]
        colors: wp.array(dtype=float),  # [G * stride]
        opacities: wp.array(dtype=float),  # [G]
        normals: wp.array(dtype=wp.vec3),  # [G]
        backgrounds: wp.array(dtype=float),  # [I * stride], read when use_bg
        use_bg: int,
        tile_offsets: wp.array(dtype=wp.int32),  # [I * th * tw]
        tile_order: wp.array(dtype=wp.int32),  # launch order of the flat tiles, read when use_order
        use_order: int,
        flatten_ids: wp.array(dtype=wp.int32),
        entries: wp.array(dtype=vec12),  # [n_isects] packed geometry, read by the packed loops
        n_isects: int,
        width: int,
        height: int,
        tile_size: int,
        tile_width: int,
        n_tiles: int,
        n_feat: int,
        offset: int,  # first thread of this launch (CPU pieces)
        # outputs per pixel, flat over [I, H, W]
        render: wp.array(dtype=float),  # [P * D]
        alphas: wp.array(dtype=float),
        render_normals: wp.array(dtype=wp.vec3),
        distort: wp.array(dtype=float),
        median: wp.array(dtype=float),
        last_ids: wp.array(dtype=wp.int32),  # last contributing intersection (-1: none)
        median_ids: wp.array(dtype=wp.int32),  # intersection giving the median (-1: none)
    ):
        tid = wp.tid() + offset
        loc = thread_pixel(tid, tile_size, tile_width, n_tiles, 1, tile_order, use_order)
        image = loc[0]
        i = loc[3]
        j = loc[4]
        if i >= height or j >= width:
            return
        pix = (image * height + i) * width + j
        rng = tile_range(tile_offsets, image * n_tiles + loc[1], n_isects)
        px = float(j) + 0.5
        py = float(i) + 0.5
        base = pix * n_feat
        stride = n_feat  # colour row width (padded to CH in the register variants)
        acc = vec_t()
        if wp.static(CH > 0):
            stride = CH
        else:
            for c in range(n_feat):
                render[base + c] = 0.0
        T = float(1.0)
        nrm = wp.vec3()
        dist = float(0.0)
        acc_vd = float(0.0)  # sum of weight * depth so far
        med = float(0.0)
        med_id = int(-1)
        cur = int(-1)
        for k in range(rng[0], rng[1]):
            g, M, xy, opac = entry_geometry(k, entries, flatten_ids, ray_transforms, means2d, opacities)
            hit, w3, w2, s, h_u, h_v, cr = surfel_hit(M, xy, opac, px, py)
            if hit == 0:
                continue
            sigma = 0.5 * wp.min(w3, w2)
            alpha = wp.min(MAX_ALPHA, opac * wp.exp(-sigma))
            if sigma < 0.0 or alpha < ALPHA_THRESHOLD:
                continue
            next_T = T * (1.0 - alpha)
            if next_T <= T_EPS:
                break
            if wp.static(packed):
                g = int(flatten_ids[k])
            vis = alpha * T
            cb = g * stride
            if wp.static(CH > 0):
                for c in range(CH):
                    acc[c] = acc[c] + colors[cb + c] * vis
            else:
                for c in range(n_feat):
                    render[base + c] += colors[cb + c] * vis
            nrm = nrm + normals[g] * vis
            depth = colors[cb + n_feat - 1]
            dist += 2.0 * (vis * depth * (1.0 - T) - vis * acc_vd)
            acc_vd += vis * depth
            if T > 0.5:
                med = depth
                med_id = k
            cur = k
            T = next_T
        if wp.static(CH > 0):
            for c in range(CH):
                if c < n_feat:
                    out = acc[c]
                    if use_bg == 1:
                        out += T * backgrounds[image * stride + c]
                    render[base + c] = out
        elif use_bg == 1:
            for c in range(n_feat):
                render[base + c] += T * backgrounds[image * stride + c]
        alphas[pix] = 1.0 - T
        render_normals[pix] = nrm
        distort[pix] = dist
        median[pix] = med
        last_ids[pix] = cur
        median_ids[pix] = med_id


    @wp.kernel(module="unique", enable_backward=False)
    def composite_2dgs_bwd_kernel(
        means2d: wp.array(dtype=wp.vec2),
        ray_transforms: wp.array(dtype=wp.mat33),
        colors: wp.array(dtype=float),
        opacities: wp.array(dtype=float),
        normals: wp.array(dtype=wp.vec3),
        backgrounds: wp.array(dtype=float),
        use_bg: int,
        tile_offsets: wp.array(dtype=wp.int32),
        tile_order: wp.array(dtype=wp.int32),
        use_order: int,
        flatten_ids: wp.array(dtype=wp.int32),
        entries: wp.array(dtype=vec12),  # [n_isects] packed geometry, read by the packed loops
        n_isects: int,
        width: int,
        height: int,
        tile_size: int,
        tile_width: int,
        n_tiles: int,
        n_feat: int,
        offset: int,
        # forward outputs
        render: wp.array(dtype=float),
        alphas: wp.array(dtype=float),
        last_ids: wp.array(dtype=wp.int32),
        median_ids: wp.array(dtype=wp.int32),
        # incoming gradients per pixel
        v_render: wp.array(dtype=float),  # [P * D]
        v_alphas: wp.array(dtype=float),
        v_render_normals: wp.array(dtype=wp.vec3),
        v_distort: wp.array(dtype=float),
        v_median: wp.array(dtype=float),
        want_abs: int,
        # outgoing gradients per entry, accumulated (atomics; per-thread buffers on the CPU)
        g_means2d: wp.array(dtype=wp.vec2),
        g_ray_transforms: wp.array(dtype=wp.mat33),
        g_colors: wp.array(dtype=float),  # [G * stride]
        g_opacities: wp.array(dtype=float),
        g_normals: wp.array(dtype=wp.vec3),
        g_abs: wp.array(dtype=wp.vec2),  # |d loss / d means2d| per pixel, summed; when want_abs
    ):
        tid = wp.tid() + offset
        loc = thread_pixel(tid, tile_size, tile_width, n_tiles, 1, tile_order, use_order)
        image = loc[0]
        i = loc[3]
        j = loc[4]
        if i >= height or j >= width:
            return
        pix = (image * height + i) * width + j
        last = int(last_ids[pix])
        rng = tile_range(tile_offsets, image * n_tiles + loc[1], n_isects)
        if last < rng[0]:
            return  # nothing was blended here
        px = float(j) + 0.5
        py = float(i) + 0.5
        base = pix * n_feat
        med_id = int(median_ids[pix])
        T_final = 1.0 - alphas[pix]
        T = T_final
        v_a = v_alphas[pix]
        v_n = v_render_normals[pix]
        v_dist = v_distort[pix]
        v_med = v_median[pix]
        stride = n_feat
        vr = vec_t()  # this pixel's colour gradient (register variants)
        if wp.static(CH > 0):
            stride = CH
            for c in range(CH):
                if c < n_feat:
                    vr[c] = v_render[base + c]
        bg_dot = float(0.0)
        if use_bg == 1:
            for c in range(n_feat):
                bg_dot += backgrounds[image * stride + c] * v_render[base + c]
        # the blended depth, without the background (gsplat reads the rendered channel, background
        # included, which is the same where that channel's background is 0, as rasterization_2dgs pads it)
        acc_d = render[base + n_feat - 1]
        if use_bg == 1:
            acc_d -= T_final * backgrounds[image * stride + n_feat - 1]
        acc_w = 1.0 - T_final
        acc_d_buf = acc_d
        acc_w_buf = acc_w
        dist_buf = float(0.0)
        buf_c = float(0.0)  # sum over later entries of weight * (colour . v_render)
        buf_n = float(0.0)  # the same for normals
        k = last
        while k >= rng[0]:
            g, M, xy, opac = entry_geometry(k, entries, flatten_ids, ray_transforms, means2d, opacities)
            hit, w3, w2, s, h_u, h_v, cr = surfel_hit(M, xy, opac, px, py)
            sigma = 0.5 * wp.min(w3, w2)
            vis = float(0.0)
            alpha = float(0.0)
            if hit == 1:
                vis = wp.exp(-sigma)
                alpha = wp.min(MAX_ALPHA, opac * vis)
            if hit == 1 and sigma >= 0.0 and alpha >= ALPHA_THRESHOLD:
                if wp.static(packed):
                    g = int(flatten_ids[k])
                ra = 1.0 / (1.0 - alpha)
                T = T * ra
                fac = alpha * T
                cb = g * stride
                cv = float(0.0)
                if wp.static(CH > 0):
                    for c in range(CH):
                        if c < n_feat:
                            cv += colors[cb + c] * vr[c]
                            wp.atomic_add(g_colors, cb + c, fac * vr[c])
                else:
                    for c in range(n_feat):
                        vc = v_render[base + c]
                        cv += colors[cb + c] * vc
                        wp.atomic_add(g_colors, cb + c, fac * vc)
                depth = colors[cb + n_feat - 1]
                v_depth = float(0.0)
                if k == med_id:
                    v_depth += v_med
                nv = wp.dot(normals[g], v_n)
                wp.atomic_add(g_normals, g, fac * v_n)
                v_alpha = cv * T - buf_c * ra + nv * T - buf_n * ra + T_final * ra * v_a
                if use_bg == 1:
                    v_alpha -= T_final * ra * bg_dot
                # distortion: d/d w_k of sum_{i>j} 2 w_i w_j (d_i - d_j), with buffers of the later entries
                dl_dw = 2.0 * (2.0 * (depth * acc_w_buf - acc_d_buf) + (acc_d - depth * acc_w))
                v_alpha += (dl_dw * T - dist_buf * ra) * v_dist
                acc_d_buf -= fac * depth
                acc_w_buf -= fac
                dist_buf += dl_dw * fac
                v_depth += 2.0 * fac * (2.0 - 2.0 * T - acc_w + fac) * v_dist
                wp.atomic_add(g_colors, cb + n_feat - 1, v_depth)
                if opac * vis <= MAX_ALPHA:  # alpha not clipped
                    v_G = opac * v_alpha
                    if w3 <= w2:  # the ray-splat intersection was used
                        v_s = -v_G * vis * s
                        iz = 1.0 / cr[2]
                        v_cr = wp.vec3(v_s[0] * iz, v_s[1] * iz, -(v_s[0] * s[0] + v_s[1] * s[1]) * iz)
                        v_hu = wp.cross(h_v, v_cr)
                        v_hv = wp.cross(v_cr, h_u)
                        v_wM = px * v_hu + py * v_hv
                        wp.atomic_add(g_ray_transforms, g, wp.mat33(-v_hu[0], -v_hu[1], -v_hu[2],
                                                                    -v_hv[0], -v_hv[1], -v_hv[2],
                                                                    v_wM[0], v_wM[1], v_wM[2]))
                    else:  # the 2D filter was used
                        f = -v_G * vis * FILTER_INV_SQUARE
                        v_xy = wp.vec2(f * (xy[0] - px), f * (xy[1] - py))
                        wp.atomic_add(g_means2d, g, v_xy)
                        if want_abs == 1:
                            wp.atomic_add(g_abs, g, wp.vec2(wp.abs(v_xy[0]), wp.abs(v_xy[1])))
                    wp.atomic_add(g_opacities, g, vis * v_alpha)
                buf_c += cv * fac
                buf_n += nv * fac
            k -= 1

    return composite_2dgs_fwd_kernel, composite_2dgs_bwd_kernel


@wp.kernel(enable_backward=False)
def indices_in_range_2dgs_kernel(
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
    ray_transforms: wp.array(dtype=wp.mat33),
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
    """One thread per pixel walks its tile's intersections in the range as the compositing
    forward does (same skips, same stop), from the given transmittance."""
    tid = wp.tid() + offset
    hw = width * height
    image = tid // hw
    pix = tid - image * hw
    i = pix // width
    j = pix - i * width
    rng = tile_range(tile_offsets, image * tile_width * tile_height + (i // tile_size) * tile_width + j // tile_size,
                     n_isects)
    lo = wp.min(rng[0] + range_start * batch, rng[1])
    hi = wp.min(rng[0] + range_end * batch, rng[1])
    T = transmittances[tid]
    px = float(j) + 0.5
    py = float(i) + 0.5
    base = wp.int64(0)
    if write == 1:
        base = starts[tid]
    cnt = int(0)
    for k in range(lo, hi):
        g = int(flatten_ids[k])
        opac = opacities[g]
        hit, w3, w2, s, h_u, h_v, cr = surfel_hit(ray_transforms[g], means2d[g], opac, px, py)
        if hit == 0:
            continue
        sigma = 0.5 * wp.min(w3, w2)
        alpha = wp.min(MAX_ALPHA, opac * wp.exp(-sigma))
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
