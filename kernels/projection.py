"""Per-Gaussian kernels: quaternion + scale to covariance, and the fused EWA projection.

These kernels have no loops that carry values across iterations, so Warp's generated adjoints
(``wp.launch(..., adjoint=True)``) are exact for them; the backward pass uses those.
Semantics follow gsplat 1.5.3 (``ProjectionEWA3DGSFused.cu``).
"""

import warp as wp

from .tiles import tile_count

ALPHA_THRESHOLD = wp.constant(1.0 / 255.0)


@wp.func
def quat_to_rotmat(q: wp.vec4) -> wp.mat33:
    """Rotation matrix of a wxyz quaternion (normalised here)."""
    inv = 1.0 / wp.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w = q[0] * inv
    x = q[1] * inv
    y = q[2] * inv
    z = q[3] * inv
    return wp.mat33(
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )


@wp.func
def covar_from_quat_scale(q: wp.vec4, s: wp.vec3) -> wp.mat33:
    """Sigma = R S S^T R^T."""
    m = quat_to_rotmat(q) * wp.diag(s)
    return m * wp.transpose(m)


@wp.func
def covar_from_triu(c: wp.array2d(dtype=float), i: int) -> wp.mat33:
    return wp.mat33(
        c[i, 0], c[i, 1], c[i, 2],
        c[i, 1], c[i, 3], c[i, 4],
        c[i, 2], c[i, 4], c[i, 5],
    )


@wp.kernel
def quat_scale_to_covar_preci_kernel(
    quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3),
    covars: wp.array(dtype=wp.mat33),
    precis: wp.array(dtype=wp.mat33),
):
    i = wp.tid()
    q = quats[i]
    s = scales[i]
    r = quat_to_rotmat(q)
    m = r * wp.diag(s)
    covars[i] = m * wp.transpose(m)
    mi = r * wp.diag(wp.vec3(1.0 / s[0], 1.0 / s[1], 1.0 / s[2]))
    precis[i] = mi * wp.transpose(mi)


@wp.kernel
def fully_fused_projection_kernel(
    means: wp.array(dtype=wp.vec3),  # [N]
    covars: wp.array2d(dtype=float),  # [N, 6] upper triangle, used when use_covars
    quats: wp.array(dtype=wp.vec4),  # [N]
    scales: wp.array(dtype=wp.vec3),  # [N]
    opacities: wp.array(dtype=float),  # [N], used when use_opacities
    viewmats: wp.array(dtype=wp.mat44),  # [C]
    Ks: wp.array(dtype=wp.mat33),  # [C]
    n_gauss: int,
    width: int,
    height: int,
    eps2d: float,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    use_covars: int,
    use_opacities: int,
    calc_compensations: int,
    tile_size: int,  # > 0: also count the tiles each entry touches (saves the binning a launch)
    tile_width: int,
    tile_height: int,
    # outputs, flat over C*N
    radii: wp.array(dtype=wp.vec2i),
    means2d: wp.array(dtype=wp.vec2),
    depths: wp.array(dtype=float),
    conics: wp.array(dtype=wp.vec3),
    compensations: wp.array(dtype=float),
    tiles: wp.array(dtype=wp.int32),  # written when tile_size > 0
):
    idx = wp.tid()
    cam = idx // n_gauss
    gid = idx - cam * n_gauss

    vm = viewmats[cam]
    rot = wp.mat33(vm[0, 0], vm[0, 1], vm[0, 2], vm[1, 0], vm[1, 1], vm[1, 2], vm[2, 0], vm[2, 1], vm[2, 2])
    t = wp.vec3(vm[0, 3], vm[1, 3], vm[2, 3])
    p = rot * means[gid] + t
    z = p[2]

    valid = int(1)
    if z < near_plane or z > far_plane:
        valid = 0

    if valid == 1:
        sigma = wp.mat33()
        if use_covars == 1:
            sigma = covar_from_triu(covars, gid)
        else:
            sigma = covar_from_quat_scale(quats[gid], scales[gid])
        cov_c = rot * sigma * wp.transpose(rot)

        K = Ks[cam]
        fx = K[0, 0]
        fy = K[1, 1]
        cx = K[0, 2]
        cy = K[1, 2]
        wf = float(width)
        hf = float(height)
        # Clamp the Jacobian's evaluation point to 1.3x the field of view, as gsplat does.
        tan_fovx = 0.5 * wf / fx
        tan_fovy = 0.5 * hf / fy
        lim_x_pos = (wf - cx) / fx + 0.3 * tan_fovx
        lim_x_neg = cx / fx + 0.3 * tan_fovx
        lim_y_pos = (hf - cy) / fy + 0.3 * tan_fovy
        lim_y_neg = cy / fy + 0.3 * tan_fovy
        rz = 1.0 / z
        rz2 = rz * rz
        tx = z * wp.min(lim_x_pos, wp.max(-lim_x_neg, p[0] * rz))
        ty = z * wp.min(lim_y_pos, wp.max(-lim_y_neg, p[1] * rz))
        # J is 2x3; cov2d = J cov_c J^T written out for the two non-zero patterns of J.
        j00 = fx * rz
        j02 = -fx * tx * rz2
        j11 = fy * rz
        j12 = -fy * ty * rz2
        a = j00 * (j00 * cov_c[0, 0] + j02 * cov_c[0, 2]) + j02 * (j00 * cov_c[2, 0] + j02 * cov_c[2, 2])
        b = j00 * (j11 * cov_c[0, 1] + j12 * cov_c[0, 2]) + j02 * (j11 * cov_c[2, 1] + j12 * cov_c[2, 2])
        c = j11 * (j11 * cov_c[1, 1] + j12 * cov_c[1, 2]) + j12 * (j11 * cov_c[2, 1] + j12 * cov_c[2, 2])
        u = fx * p[0] * rz + cx
        v = fy * p[1] * rz + cy

        det_orig = a * c - b * b
        a = a + eps2d
        c = c + eps2d
        det = a * c - b * b
        comp = wp.sqrt(wp.max(0.0, det_orig / det))
        if det <= 0.0:
            valid = 0
        if valid == 1:
            extend = float(3.33)
            if use_opacities == 1:
                opac = opacities[gid]
                if calc_compensations == 1:
                    opac = opac * comp
                if opac < ALPHA_THRESHOLD:
                    valid = 0
                else:
                    extend = wp.min(extend, wp.sqrt(2.0 * wp.log(opac / ALPHA_THRESHOLD)))
            if valid == 1:
                rx = wp.ceil(extend * wp.sqrt(a))
                ry = wp.ceil(extend * wp.sqrt(c))
                if rx <= radius_clip and ry <= radius_clip:
                    valid = 0
                if u + rx <= 0.0 or u - rx >= wf or v + ry <= 0.0 or v - ry >= hf:
                    valid = 0
                if valid == 1:
                    inv_det = 1.0 / det
                    r = wp.vec2i(int(rx), int(ry))
                    radii[idx] = r
                    means2d[idx] = wp.vec2(u, v)
                    depths[idx] = z
                    conics[idx] = wp.vec3(c * inv_det, -b * inv_det, a * inv_det)
                    if calc_compensations == 1:
                        compensations[idx] = comp
                    if tile_size > 0:  # as tiles_per_gauss_kernel
                        tiles[idx] = tile_count(wp.vec2(u, v), r, tile_size, tile_width, tile_height)
    if valid == 0:  # every output is written, so the caller need not zero-fill them
        radii[idx] = wp.vec2i(0, 0)
        means2d[idx] = wp.vec2(0.0, 0.0)
        depths[idx] = 0.0
        conics[idx] = wp.vec3(0.0, 0.0, 0.0)
        if calc_compensations == 1:
            compensations[idx] = 0.0
        if tile_size > 0:
            tiles[idx] = 0


@wp.func
def packed_slot(slot: wp.array(dtype=wp.int32), idx: int) -> int:
    """Packed position of dense entry idx, or -1 where it is not visible (the inclusive scan
    ``slot`` of the visibility mask steps up exactly at the visible entries)."""
    prev = wp.int32(0)
    if idx > 0:
        prev = slot[idx - 1]
    if slot[idx] > prev:
        return int(prev)
    return -1


@wp.kernel
def compact_kernel(
    slot: wp.array(dtype=wp.int32),  # [C*N] inclusive scan of the visibility mask
    n_gauss: int,
    camera_ids: wp.array(dtype=wp.int64),
    gaussian_ids: wp.array(dtype=wp.int64),
    src_index: wp.array(dtype=wp.int32),
):
    """Packed mode: the visible (camera, Gaussian) pairs in camera-major order."""
    idx = wp.tid()
    k = packed_slot(slot, idx)
    if k >= 0:
        cam = idx // n_gauss
        camera_ids[k] = wp.int64(cam)
        gaussian_ids[k] = wp.int64(idx - cam * n_gauss)
        src_index[k] = wp.int32(idx)


@wp.kernel
def pack_gather_kernel(
    slot: wp.array(dtype=wp.int32),  # [C*N] inclusive scan of the visibility mask
    n_gauss: int,
    radii: wp.array(dtype=wp.vec2i),  # dense [C*N] inputs
    means2d: wp.array(dtype=wp.vec2),
    depths: wp.array(dtype=float),
    conics: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),  # [N]
    comps: wp.array(dtype=float),  # [C*N], read when use_comps
    use_comps: int,
    counts: wp.array(dtype=wp.int32),
    cum: wp.array(dtype=wp.int32),
    camera_ids: wp.array(dtype=wp.int64),  # [nnz] outputs
    gaussian_ids: wp.array(dtype=wp.int64),
    src_index: wp.array(dtype=wp.int32),
    out_radii: wp.array(dtype=wp.vec2i),
    out_means2d: wp.array(dtype=wp.vec2),
    out_depths: wp.array(dtype=float),
    out_conics: wp.array(dtype=wp.vec3),
    out_opacities: wp.array(dtype=float),
    out_counts: wp.array(dtype=wp.int32),
    out_cum: wp.array(dtype=wp.int32),
):
    """Packed mode in one pass over the dense entries: the visible pairs (camera-major) and every
    per-entry quantity of them."""
    idx = wp.tid()
    k = packed_slot(slot, idx)
    if k < 0:
        return
    cam = idx // n_gauss
    g = idx - cam * n_gauss
    camera_ids[k] = wp.int64(cam)
    gaussian_ids[k] = wp.int64(g)
    src_index[k] = wp.int32(idx)
    op = opacities[g]
    if use_comps == 1:
        op = op * comps[idx]
    out_radii[k] = radii[idx]
    out_means2d[k] = means2d[idx]
    out_depths[k] = depths[idx]
    out_conics[k] = conics[idx]
    out_opacities[k] = op
    out_counts[k] = counts[idx]
    out_cum[k] = cum[idx]


@wp.kernel
def scatter_packed_grad_kernel(
    src: wp.array(dtype=wp.int32),
    gids: wp.array(dtype=wp.int64),
    opacities: wp.array(dtype=float),
    comps: wp.array(dtype=float),
    use_comps: int,
    v_means2d_e: wp.array(dtype=wp.vec2),  # [nnz] incoming
    v_depths_e: wp.array(dtype=float),
    v_conics_e: wp.array(dtype=wp.vec3),
    v_opacities_e: wp.array(dtype=float),
    v_means2d: wp.array(dtype=wp.vec2),  # dense [C*N] outgoing (entries are distinct: plain stores)
    v_depths: wp.array(dtype=float),
    v_conics: wp.array(dtype=wp.vec3),
    v_opacities: wp.array(dtype=float),  # [N], summed over cameras
    v_comps: wp.array(dtype=float),  # [C*N], written when use_comps
):
    """Adjoint of :func:`pack_gather_kernel` (the index outputs have none)."""
    k = wp.tid()
    i = int(src[k])
    g = int(gids[k])
    v_means2d[i] = v_means2d_e[k]
    v_depths[i] = v_depths_e[k]
    v_conics[i] = v_conics_e[k]
    vo = v_opacities_e[k]
    if use_comps == 1:
        wp.atomic_add(v_opacities, g, vo * comps[i])
        v_comps[i] = vo * opacities[g]
    else:
        wp.atomic_add(v_opacities, g, vo)
