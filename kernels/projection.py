"""Per-Gaussian kernels: quaternion + scale to covariance, and the fused EWA projection.

The projection's backward is written by hand (one thread per Gaussian over its cameras: no
atomics, no zero-filled buffers, no replayed outputs); the covariance kernel's backward is
Warp's generated adjoint (``wp.launch(..., adjoint=True)``), exact for a kernel without loops.
Semantics follow gsplat 1.5.3 (``ProjectionEWA3DGSFused.cu``).
"""

import warp as wp

from .tiles import tile_count

ALPHA_THRESHOLD = wp.constant(1.0 / 255.0)
# Largest radius written [px]: int32 with room for a mean offset, exactly representable in float32.
MAX_RADIUS = wp.constant(float(2**30))
# Largest finite float32: a 2D covariance whose determinant overflows is culled (its gradients
# would be inf * 0).
MAX_DET = wp.constant(3.4028234663852886e38)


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


@wp.func
def view_transform(vm: wp.mat44) -> tuple[wp.mat33, wp.vec3]:
    """Rotation and translation of a world-to-camera matrix."""
    rot = wp.mat33(vm[0, 0], vm[0, 1], vm[0, 2], vm[1, 0], vm[1, 1], vm[1, 2], vm[2, 0], vm[2, 1], vm[2, 2])
    return rot, wp.vec3(vm[0, 3], vm[1, 3], vm[2, 3])


@wp.func
def jacobian_limits(K: wp.mat33, wf: float, hf: float) -> wp.vec4:
    """Where the Jacobian's evaluation point is clamped: 1.3x the field of view, as gsplat does
    (x / z in [-x_neg, x_pos], y / z in [-y_neg, y_pos])."""
    fx = K[0, 0]
    fy = K[1, 1]
    tan_fovx = 0.5 * wf / fx
    tan_fovy = 0.5 * hf / fy
    return wp.vec4((wf - K[0, 2]) / fx + 0.3 * tan_fovx, K[0, 2] / fx + 0.3 * tan_fovx,
                   (hf - K[1, 2]) / fy + 0.3 * tan_fovy, K[1, 2] / fy + 0.3 * tan_fovy)


@wp.func
def clamped_xy(p: wp.vec3, lim: wp.vec4) -> wp.vec2:
    """(tx, ty): the camera point's x and y with x / z and y / z clamped to ``lim``."""
    rz = 1.0 / p[2]
    return wp.vec2(p[2] * wp.min(lim[0], wp.max(-lim[1], p[0] * rz)), p[2] * wp.min(lim[2], wp.max(-lim[3], p[1] * rz)))


@wp.func
def ewa_jacobian(p: wp.vec3, K: wp.mat33, lim: wp.vec4) -> wp.mat33:
    """The perspective Jacobian (2 x 3, as the top rows of a 3 x 3) at the clamped point."""
    rz = 1.0 / p[2]
    rz2 = rz * rz
    t = clamped_xy(p, lim)
    return wp.mat33(K[0, 0] * rz, 0.0, -K[0, 0] * t[0] * rz2, 0.0, K[1, 1] * rz, -K[1, 1] * t[1] * rz2, 0.0, 0.0, 0.0)


@wp.func
def ewa_cov2d(J: wp.mat33, cov_c: wp.mat33) -> wp.vec3:
    """(a, b, c) of cov2d = J cov_c J^T, written out for the non-zero pattern of J."""
    j00 = J[0, 0]
    j02 = J[0, 2]
    j11 = J[1, 1]
    j12 = J[1, 2]
    a = j00 * (j00 * cov_c[0, 0] + j02 * cov_c[0, 2]) + j02 * (j00 * cov_c[2, 0] + j02 * cov_c[2, 2])
    b = j00 * (j11 * cov_c[0, 1] + j12 * cov_c[0, 2]) + j02 * (j11 * cov_c[2, 1] + j12 * cov_c[2, 2])
    c = j11 * (j11 * cov_c[1, 1] + j12 * cov_c[1, 2]) + j12 * (j11 * cov_c[2, 1] + j12 * cov_c[2, 2])
    return wp.vec3(a, b, c)


@wp.func
def footprint(
    abc: wp.vec3, u: float, v: float, eps2d: float, opacity: float, use_opacities: int, calc_compensations: int,
    radius_clip: float, wf: float, hf: float,
) -> tuple[int, float, float, wp.vec2]:
    """(valid, det of the dilated cov2d, compensation, rx, ry): gsplat's culling by determinant,
    opacity, radius clip and the image bounds, and its opacity-aware radii."""
    a = abc[0] + eps2d
    c = abc[2] + eps2d
    det = a * c - abc[1] * abc[1]
    comp = wp.sqrt(wp.max(0.0, (abc[0] * abc[2] - abc[1] * abc[1]) / det))
    valid = int(1)
    rx = float(0.0)
    ry = float(0.0)
    if not (det > 0.0 and det <= MAX_DET):  # also culls NaN (a zero quaternion) and overflow
        valid = 0
    else:
        extend = float(3.33)
        if use_opacities == 1:
            opac = opacity
            if calc_compensations == 1:
                opac = opac * comp
            if opac < ALPHA_THRESHOLD:
                valid = 0
            else:
                extend = wp.min(extend, wp.sqrt(2.0 * wp.log(opac / ALPHA_THRESHOLD)))
        if valid == 1:
            # clamped so that the int32 radii cannot overflow (a box this size covers any image)
            rx = wp.min(wp.ceil(extend * wp.sqrt(a)), MAX_RADIUS)
            ry = wp.min(wp.ceil(extend * wp.sqrt(c)), MAX_RADIUS)
            if rx <= radius_clip and ry <= radius_clip:
                valid = 0
            if rx <= 0.0 or ry <= 0.0:  # touches no tile: culled, as the tile count has it
                valid = 0
            if u + rx <= 0.0 or u - rx >= wf or v + ry <= 0.0 or v - ry >= hf:
                valid = 0
    return valid, det, comp, wp.vec2(rx, ry)


@wp.func
def gauss_covar(covars: wp.array2d(dtype=float), quats: wp.array(dtype=wp.vec4), scales: wp.array(dtype=wp.vec3),
                use_covars: int, gid: int) -> wp.mat33:
    if use_covars == 1:
        return covar_from_triu(covars, gid)
    return covar_from_quat_scale(quats[gid], scales[gid])


@wp.func
def fisheye_terms(p: wp.vec3):
    """(g, q, w, rho2) of the equidistant fisheye u = fx x g + cx, v = fy y g + cy, g = theta / r
    (theta = atan2(r, z), r = |(x, y)|): g, q = (dg/dr) / r, w = (d2g/dr2 - q) / r^2 and
    rho2 = r^2 + z^2, which give g's gradient (q x, q y, -1 / rho2) and Hessian (q + w x^2, w x y,
    q + w y^2; 2 x / rho2^2, 2 y / rho2^2, 2 z / rho2^2) without dividing by r. Near the axis
    (r^2 < 0.1 z^2, z > 0) from their series in s = r^2 / z^2, where the closed forms cancel."""
    r2 = p[0] * p[0] + p[1] * p[1]
    z = p[2]
    rho2 = r2 + z * z
    g = float(0.0)
    q = float(0.0)
    w = float(0.0)
    if z > 0.0 and r2 < 0.1 * z * z:
        s = r2 / (z * z)
        pw = float(1.0)  # s^n
        sign = float(1.0)  # (-1)^n
        for n in range(10):  # the terms fall as s^n <= 0.1^n
            fn = float(n)
            g += sign * pw / (2.0 * fn + 1.0)
            q -= sign * 2.0 * (fn + 1.0) * pw / (2.0 * fn + 3.0)
            w += sign * 4.0 * (fn + 2.0) * (fn + 1.0) * pw / (2.0 * fn + 5.0)
            pw = pw * s
            sign = -sign
        iz = 1.0 / z
        g = g * iz
        q = q * iz * iz * iz
        w = w * iz * iz * iz * iz * iz
    else:
        # On the axis behind the camera (r = 0, z <= 0) the direction has no azimuth: a floor on r
        # keeps the values finite there, as gsplat's 1e-7 does (such points are culled by the near plane).
        r2 = wp.max(r2, 1e-14)
        rho2 = r2 + z * z
        r = wp.sqrt(r2)
        theta = wp.atan2(r, z)
        g = theta / r
        q = z / (r2 * rho2) - theta / (r2 * r)
        w = (3.0 * theta / (r2 * r) - 3.0 * z / (r2 * rho2) - 2.0 * z / (rho2 * rho2)) / r2
    return g, q, w, rho2


@wp.func
def fisheye_jacobian(p: wp.vec3, K: wp.mat33, g: float, q: float, rho2: float) -> wp.mat33:
    """d(u, v) / d(x, y, z) of the fisheye (2 x 3, as the top rows of a 3 x 3)."""
    x = p[0]
    y = p[1]
    fx = K[0, 0]
    fy = K[1, 1]
    return wp.mat33(fx * (g + q * x * x), fx * q * x * y, -fx * x / rho2,
                    fy * q * x * y, fy * (g + q * y * y), -fy * y / rho2, 0.0, 0.0, 0.0)


@wp.func
def image_projection(p: wp.vec3, K: wp.mat33, lim: wp.vec4, camera: int) -> tuple[wp.vec2, wp.mat33]:
    """(pixel mean, Jacobian as the top rows of a 3 x 3) of camera point ``p`` under gsplat's model
    ``camera`` (0 pinhole, its Jacobian at the point clamped to ``lim``; 1 orthographic; 2
    equidistant fisheye)."""
    J = wp.mat33(K[0, 0], 0.0, 0.0, 0.0, K[1, 1], 0.0, 0.0, 0.0, 0.0)  # orthographic
    uv = wp.vec2(K[0, 0] * p[0] + K[0, 2], K[1, 1] * p[1] + K[1, 2])
    if camera == 2:
        g, q, w, rho2 = fisheye_terms(p)
        J = fisheye_jacobian(p, K, g, q, rho2)
        uv = wp.vec2(K[0, 0] * p[0] * g + K[0, 2], K[1, 1] * p[1] * g + K[1, 2])
    elif camera == 0:
        J = ewa_jacobian(p, K, lim)
        rz = 1.0 / p[2]
        uv = wp.vec2(K[0, 0] * p[0] * rz + K[0, 2], K[1, 1] * p[1] * rz + K[1, 2])
    return uv, J


@wp.kernel
def proj_kernel(
    means: wp.array(dtype=wp.vec3),  # [B * C * N] camera-space means
    covars: wp.array(dtype=wp.mat33),  # [B * C * N] camera-space covariances
    Ks: wp.array(dtype=wp.mat33),  # [B * C]
    n: int,  # Gaussians per camera
    wf: float,
    hf: float,
    camera: int,
    means2d: wp.array(dtype=wp.vec2),
    covars2d: wp.array(dtype=wp.mat22),
):
    """gsplat's ``proj``: J cov J^T without dilation or culling. Its backward is Warp's generated
    adjoint (fisheye_terms' one loop has a constant trip count, so it is unrolled)."""
    i = wp.tid()
    K = Ks[i // n]
    uv, J = image_projection(means[i], K, jacobian_limits(K, wf, hf), camera)
    m = J * covars[i] * wp.transpose(J)
    means2d[i] = uv
    covars2d[i] = wp.mat22(m[0, 0], m[0, 1], m[1, 0], m[1, 1])


@wp.func
def project_entry(
    mean: wp.vec3, sigma: wp.mat33, vm: wp.mat44, K: wp.mat33, opacity: float, wf: float, hf: float, eps2d: float,
    near_plane: float, far_plane: float, radius_clip: float, use_opacities: int, calc_compensations: int, camera: int,
):
    """One (camera, Gaussian) entry of the projection, shared by the forward and the backward so
    that both see the same culling: (valid, rotation, camera point, camera covariance, Jacobian
    limits, Jacobian, cov2d (a, b, c) before dilation, pixel mean, dilated det, compensation,
    radii). Outside the near / far range the other values are meaningless (valid is 0). ``camera``
    is gsplat's model: 0 pinhole, 1 orthographic (u = fx x + cx, v = fy y + cy), 2 equidistant
    fisheye (u = fx x theta / r + cx, theta = atan2(r, z)); only the pinhole clamps its Jacobian."""
    rot, t = view_transform(vm)
    p = rot * mean + t
    cov_c = rot * sigma * wp.transpose(rot)
    lim = jacobian_limits(K, wf, hf)
    uv, J = image_projection(p, K, lim, camera)
    abc = wp.vec3()
    if camera == 2:
        m = J * cov_c * wp.transpose(J)  # (J is full here: no zero pattern to exploit)
        abc = wp.vec3(m[0, 0], m[0, 1], m[1, 1])
    else:
        abc = ewa_cov2d(J, cov_c)
    valid, det, comp, rxy = footprint(abc, uv[0], uv[1], eps2d, opacity, use_opacities, calc_compensations,
                                      radius_clip, wf, hf)
    if p[2] < near_plane or p[2] > far_plane:
        valid = 0
    return valid, rot, p, cov_c, lim, J, abc, uv, det, comp, rxy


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


@wp.func
def entry_outputs(
    means: wp.array(dtype=wp.vec3), covars: wp.array2d(dtype=float), quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3), opacities: wp.array(dtype=float), viewmats: wp.array(dtype=wp.mat44),
    Ks: wp.array(dtype=wp.mat33), idx: int, n_gauss: int, n_cams: int, width: int, height: int, eps2d: float,
    near_plane: float, far_plane: float, radius_clip: float, use_covars: int, use_opacities: int,
    calc_compensations: int, camera: int,
):
    """Dense entry idx of the [B, C, N] projection: (valid, image, Gaussian row, opacity, pixel
    mean, depth, conic, compensation, radii); zeros where culled."""
    cam = idx // n_gauss
    gid = (cam // n_cams) * n_gauss + idx - cam * n_gauss  # the Gaussian's row in its batch's block
    opac = float(0.0)
    if use_opacities == 1:
        opac = opacities[gid]
    valid, rot, p, cov_c, lim, J, abc, uv, det, comp, rxy = project_entry(
        means[gid], gauss_covar(covars, quats, scales, use_covars, gid), viewmats[cam], Ks[cam], opac, float(width),
        float(height), eps2d, near_plane, far_plane, radius_clip, use_opacities, calc_compensations, camera)
    conic = wp.vec3(0.0, 0.0, 0.0)
    r = wp.vec2i(0, 0)
    depth = float(0.0)
    if valid == 1:
        inv_det = 1.0 / det
        conic = wp.vec3((abc[2] + eps2d) * inv_det, -abc[1] * inv_det, (abc[0] + eps2d) * inv_det)
        r = wp.vec2i(int(rxy[0]), int(rxy[1]))
        depth = p[2]
    else:
        uv = wp.vec2(0.0, 0.0)
        comp = 0.0
    return valid, cam, gid, opac, uv, depth, conic, comp, r


@wp.kernel
def fully_fused_projection_kernel(
    means: wp.array(dtype=wp.vec3),  # [B*N]
    covars: wp.array2d(dtype=float),  # [B*N, 6] upper triangle, used when use_covars
    quats: wp.array(dtype=wp.vec4),  # [B*N]
    scales: wp.array(dtype=wp.vec3),  # [B*N]
    opacities: wp.array(dtype=float),  # [B*N], used when use_opacities
    viewmats: wp.array(dtype=wp.mat44),  # [B*C]
    Ks: wp.array(dtype=wp.mat33),  # [B*C]
    n_gauss: int,
    n_cams: int,  # cameras per batch: image i sees the Gaussians of batch i // n_cams
    width: int,
    height: int,
    eps2d: float,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    use_covars: int,
    use_opacities: int,
    calc_compensations: int,
    camera: int,  # 0 pinhole, 1 orthographic, 2 fisheye
    tile_size: int,  # > 0: also count the tiles each entry touches (saves the binning a launch)
    tile_width: int,
    tile_height: int,
    counts_only: int,  # 1: write only the tile counts and the visibility (the packed path's first pass)
    offset: int,  # first entry of this launch (CPU launches are split over threads)
    # outputs, flat over [B, C, N] (B batches of C cameras and N Gaussians)
    radii: wp.array(dtype=wp.vec2i),
    means2d: wp.array(dtype=wp.vec2),
    depths: wp.array(dtype=float),
    conics: wp.array(dtype=wp.vec3),
    compensations: wp.array(dtype=float),
    tiles: wp.array(dtype=wp.int32),  # written when tile_size > 0
    visible: wp.array(dtype=wp.int32),  # written when tile_size > 0 or counts_only: 1 where the radii are > 0
):
    idx = wp.tid() + offset
    valid, cam, gid, opac, uv, depth, conic, comp, r = entry_outputs(
        means, covars, quats, scales, opacities, viewmats, Ks, idx, n_gauss, n_cams, width, height, eps2d, near_plane,
        far_plane, radius_clip, use_covars, use_opacities, calc_compensations, camera)
    # every output is written, so the caller need not zero-fill them
    if counts_only == 0:
        radii[idx] = r
        means2d[idx] = uv
        depths[idx] = depth
        conics[idx] = conic
        if calc_compensations == 1:
            compensations[idx] = comp
    if tile_size > 0:  # as tiles_per_gauss_kernel
        tiles[idx] = tile_count(uv, r, tile_size, tile_width, tile_height)
    if tile_size > 0 or counts_only == 1:
        visible[idx] = valid


@wp.kernel
def packed_projection_kernel(
    means: wp.array(dtype=wp.vec3),
    covars: wp.array2d(dtype=float),
    quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),
    viewmats: wp.array(dtype=wp.mat44),
    Ks: wp.array(dtype=wp.mat33),
    n_gauss: int,
    n_cams: int,
    width: int,
    height: int,
    eps2d: float,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    use_covars: int,
    use_opacities: int,
    calc_compensations: int,
    camera: int,
    slot: wp.array(dtype=wp.int32),  # [B*C*N] inclusive scan of the first pass's visibility
    tiles: wp.array(dtype=wp.int32),  # [B*C*N] the first pass's tile counts and their inclusive
    cum: wp.array(dtype=wp.int32),  # scan, read when use_tiles
    use_tiles: int,
    offset: int,  # first dense entry of this launch
    # outputs: [nnz] in (batch, camera, Gaussian) order
    image_ids: wp.array(dtype=wp.int64),
    gaussian_ids: wp.array(dtype=wp.int64),  # within the batch
    src_index: wp.array(dtype=wp.int32),  # the dense entry
    radii: wp.array(dtype=wp.vec2i),
    means2d: wp.array(dtype=wp.vec2),
    depths: wp.array(dtype=float),
    conics: wp.array(dtype=wp.vec3),
    compensations: wp.array(dtype=float),  # when calc_compensations
    opac_e: wp.array(dtype=float),  # opacity (times the compensation), when use_opacities
    counts_e: wp.array(dtype=wp.int32),  # when use_tiles
    cum_e: wp.array(dtype=wp.int32),
):
    """The packed path's second pass: each visible entry recomputed (the same function as the
    first pass, so the same entries are valid) and written to its packed slot. Memory per
    (camera, Gaussian) pair is the first pass's counts and scans only."""
    idx = wp.tid() + offset
    k = packed_slot(slot, idx)
    if k < 0:
        return
    valid, cam, gid, opac, uv, depth, conic, comp, r = entry_outputs(
        means, covars, quats, scales, opacities, viewmats, Ks, idx, n_gauss, n_cams, width, height, eps2d, near_plane,
        far_plane, radius_clip, use_covars, use_opacities, calc_compensations, camera)
    image_ids[k] = wp.int64(cam)
    gaussian_ids[k] = wp.int64(idx - cam * n_gauss)
    src_index[k] = wp.int32(idx)
    radii[k] = r
    means2d[k] = uv
    depths[k] = depth
    conics[k] = conic
    if calc_compensations == 1:
        compensations[k] = comp
    if use_opacities == 1:
        if calc_compensations == 1:
            opac = opac * comp
        opac_e[k] = opac
    if use_tiles == 1:
        counts_e[k] = tiles[idx]
        cum_e[k] = cum[idx]


@wp.func
def quat_rotmat_vjp(q: wp.vec4, v_r: wp.mat33) -> wp.vec4:
    """d loss / d q (unnormalised wxyz) from d loss / d R of :func:`quat_to_rotmat`."""
    n = wp.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w = q[0] / n
    x = q[1] / n
    y = q[2] / n
    z = q[3] / n
    gw = 2.0 * (-z * v_r[0, 1] + y * v_r[0, 2] + z * v_r[1, 0] - x * v_r[1, 2] - y * v_r[2, 0] + x * v_r[2, 1])
    gx = 2.0 * (y * v_r[0, 1] + z * v_r[0, 2] + y * v_r[1, 0] - 2.0 * x * v_r[1, 1] - w * v_r[1, 2] + z * v_r[2, 0]
                + w * v_r[2, 1] - 2.0 * x * v_r[2, 2])
    gy = 2.0 * (-2.0 * y * v_r[0, 0] + x * v_r[0, 1] + w * v_r[0, 2] + x * v_r[1, 0] + z * v_r[1, 2] - w * v_r[2, 0]
                + z * v_r[2, 1] - 2.0 * y * v_r[2, 2])
    gz = 2.0 * (-2.0 * z * v_r[0, 0] - w * v_r[0, 1] + x * v_r[0, 2] + w * v_r[1, 0] - 2.0 * z * v_r[1, 1]
                + y * v_r[1, 2] + x * v_r[2, 0] + y * v_r[2, 1])
    g = wp.vec4(gw, gx, gy, gz)
    qn = wp.vec4(w, x, y, z)
    return (g - qn * wp.dot(qn, g)) / n  # through the normalisation


@wp.kernel
def fully_fused_projection_bwd_kernel(
    means: wp.array(dtype=wp.vec3),
    covars: wp.array2d(dtype=float),
    quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3),
    opacities: wp.array(dtype=float),
    viewmats: wp.array(dtype=wp.mat44),
    Ks: wp.array(dtype=wp.mat33),
    n_gauss: int,
    n_cams: int,
    width: int,
    height: int,
    eps2d: float,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    use_covars: int,
    use_opacities: int,
    calc_compensations: int,
    camera: int,
    need_viewmats: int,
    packed: int,  # 1: the incoming gradients are of the packed pairs, found through slot
    slot: wp.array(dtype=wp.int32),  # [B*C*N] inclusive scan of the visibility, read when packed
    use_opac_grad: int,  # packed: v_opacs holds gradients of opacity (times compensation) per pair
    # incoming gradients, flat over [B, C, N] (or [nnz] when packed)
    v_means2d: wp.array(dtype=wp.vec2),
    v_depths: wp.array(dtype=float),
    v_conics: wp.array(dtype=wp.vec3),
    v_comps: wp.array(dtype=float),  # read when calc_compensations
    v_opacs: wp.array(dtype=float),  # read when use_opac_grad
    offset: int,  # first Gaussian of this launch
    # outgoing gradients: written (one thread per Gaussian, cameras in order), viewmats accumulated
    g_opacities: wp.array(dtype=float),  # written when use_opac_grad
    g_means: wp.array(dtype=wp.vec3),
    g_covars: wp.array2d(dtype=float),  # written when use_covars
    g_quats: wp.array(dtype=wp.vec4),  # written unless use_covars
    g_scales: wp.array(dtype=wp.vec3),
    g_viewmats: wp.array(dtype=wp.mat44),  # [B * C], zeroed by the caller; when need_viewmats
):
    """Backward of :func:`fully_fused_projection_kernel`, by hand: one thread per Gaussian sums
    its cameras' contributions in a fixed order (no atomics, deterministic), recomputing each
    entry's forward with the same functions, so that it sees the same culling."""
    gid = wp.tid() + offset  # over [B, N]
    batch = gid // n_gauss
    first = (batch * n_cams) * n_gauss + gid - batch * n_gauss  # entry of the batch's first camera
    mean = means[gid]
    sigma = gauss_covar(covars, quats, scales, use_covars, gid)
    opac = float(0.0)
    if use_opacities == 1:
        opac = opacities[gid]
    v_mean = wp.vec3()
    v_sigma = wp.mat33()
    v_opac_sum = float(0.0)
    seen = int(0)  # whether any camera kept this Gaussian
    for c in range(n_cams):
        cam = batch * n_cams + c
        idx = first + c * n_gauss
        K = Ks[cam]
        valid, rot, p, cov_c, lim, J, abc, uv, det, comp, rxy = project_entry(
            mean, sigma, viewmats[cam], K, opac, float(width), float(height), eps2d, near_plane, far_plane,
            radius_clip, use_opacities, calc_compensations, camera)
        if valid == 0:
            continue
        e = idx  # where this entry's incoming gradients are
        if packed == 1:
            e = packed_slot(slot, idx)
        seen = 1
        rz = 1.0 / p[2]
        a2 = abc[0] + eps2d
        b = abc[1]
        c2 = abc[2] + eps2d
        inv = 1.0 / det
        # conic = (c2, -b, a2) / det, det = a2 c2 - b^2
        g_con = v_conics[e]
        v_det = -(g_con[0] * c2 - g_con[1] * b + g_con[2] * a2) * inv * inv
        v_a = g_con[2] * inv + v_det * c2
        v_b = -g_con[1] * inv - 2.0 * b * v_det
        v_c = g_con[0] * inv + v_det * a2
        v_comp = float(0.0)
        if calc_compensations == 1:
            v_comp = v_comps[e]
        if use_opac_grad == 1:  # the pair's opacity is opac (times comp)
            vo = v_opacs[e]
            if calc_compensations == 1:
                v_opac_sum += vo * comp
                v_comp += vo * opac
            else:
                v_opac_sum += vo
        if calc_compensations == 1:  # comp = sqrt(ratio), ratio = (a c - b^2) / det
            if comp > 0.0:
                ratio = (abc[0] * abc[2] - b * b) * inv
                v_ratio = v_comp * 0.5 / comp
                v_a = v_a + v_ratio * (abc[2] - ratio * c2) * inv
                v_b = v_b - v_ratio * 2.0 * b * (1.0 - ratio) * inv
                v_c = v_c + v_ratio * (abc[0] - ratio * a2) * inv
        # cov2d = J cov_c J^T with G its (symmetric) gradient
        G = wp.mat33(v_a, 0.5 * v_b, 0.0, 0.5 * v_b, v_c, 0.0, 0.0, 0.0, 0.0)
        v_cov_c = wp.transpose(J) * G * J
        g_uv = v_means2d[e]
        fx = K[0, 0]
        fy = K[1, 1]
        v_p = wp.vec3(g_uv[0] * fx, g_uv[1] * fy, v_depths[e])  # orthographic: J is constant
        if camera == 2:
            v_J = 2.0 * G * J * cov_c
            _, fq, fw, rho2 = fisheye_terms(p)
            x = p[0]
            y = p[1]
            z = p[2]
            i4 = 1.0 / (rho2 * rho2)
            gx = fq * x
            gy = fq * y
            gz = -1.0 / rho2
            gxx = fq + fw * x * x
            gxy = fw * x * y
            gyy = fq + fw * y * y
            gxz = 2.0 * x * i4
            gyz = 2.0 * y * i4
            gzz = 2.0 * z * i4
            # Hessians of x g and y g: d J[0, j] / d p_k and d J[1, j] / d p_k
            hu = wp.mat33(2.0 * gx + x * gxx, gy + x * gxy, gz + x * gxz,
                          gy + x * gxy, x * gyy, x * gyz,
                          gz + x * gxz, x * gyz, x * gzz)
            hv = wp.mat33(y * gxx, gx + y * gxy, y * gxz,
                          gx + y * gxy, 2.0 * gy + y * gyy, gz + y * gyz,
                          y * gxz, gz + y * gyz, y * gzz)
            v_p = wp.transpose(J) * wp.vec3(g_uv[0], g_uv[1], 0.0)
            v_p = v_p + fx * (hu * wp.vec3(v_J[0, 0], v_J[0, 1], v_J[0, 2]))
            v_p = v_p + fy * (hv * wp.vec3(v_J[1, 0], v_J[1, 1], v_J[1, 2]))
            v_p[2] = v_p[2] + v_depths[e]
        if camera == 0:
            v_J = 2.0 * G * J * cov_c
            # J entries from p (the clamped coordinates move with z only)
            txy = clamped_xy(p, lim)
            tx = txy[0]
            ty = txy[1]
            v_rz = (v_J[0, 0] * fx + v_J[1, 1] * fy - 2.0 * rz * (v_J[0, 2] * fx * tx + v_J[1, 2] * fy * ty)
                    + g_uv[0] * fx * p[0] + g_uv[1] * fy * p[1])
            v_tx = -v_J[0, 2] * fx * rz * rz
            v_ty = -v_J[1, 2] * fy * rz * rz
            v_p = wp.vec3(g_uv[0] * fx * rz, g_uv[1] * fy * rz, v_depths[e] - v_rz * rz * rz)
            xs = p[0] * rz
            if xs < -lim[1] or xs > lim[0]:
                v_p[2] = v_p[2] + v_tx * tx * rz
            else:
                v_p[0] = v_p[0] + v_tx
            ys = p[1] * rz
            if ys < -lim[3] or ys > lim[2]:
                v_p[2] = v_p[2] + v_ty * ty * rz
            else:
                v_p[1] = v_p[1] + v_ty
        # cov_c = R sigma R^T, p = R mean + t
        v_sigma = v_sigma + wp.transpose(rot) * v_cov_c * rot
        v_mean = v_mean + wp.transpose(rot) * v_p
        if need_viewmats == 1:
            v_rot = 2.0 * v_cov_c * rot * sigma + wp.outer(v_p, mean)
            wp.atomic_add(g_viewmats, cam, wp.mat44(
                v_rot[0, 0], v_rot[0, 1], v_rot[0, 2], v_p[0],
                v_rot[1, 0], v_rot[1, 1], v_rot[1, 2], v_p[1],
                v_rot[2, 0], v_rot[2, 1], v_rot[2, 2], v_p[2],
                0.0, 0.0, 0.0, 0.0))
    g_means[gid] = v_mean
    if use_opac_grad == 1:
        g_opacities[gid] = v_opac_sum
    if seen == 0:  # culled everywhere: zero gradients (a zero quaternion would give 0 / 0 below)
        if use_covars == 1:
            for j in range(6):
                g_covars[gid, j] = 0.0
        else:
            g_scales[gid] = wp.vec3()
            g_quats[gid] = wp.vec4()
        return
    if use_covars == 1:
        g_covars[gid, 0] = v_sigma[0, 0]
        g_covars[gid, 1] = v_sigma[0, 1] + v_sigma[1, 0]
        g_covars[gid, 2] = v_sigma[0, 2] + v_sigma[2, 0]
        g_covars[gid, 3] = v_sigma[1, 1]
        g_covars[gid, 4] = v_sigma[1, 2] + v_sigma[2, 1]
        g_covars[gid, 5] = v_sigma[2, 2]
    else:  # sigma = M M^T, M = R(q) diag(s)
        q = quats[gid]
        s = scales[gid]
        r = quat_to_rotmat(q)
        m = r * wp.diag(s)
        v_m = (v_sigma + wp.transpose(v_sigma)) * m
        g_scales[gid] = wp.vec3(r[0, 0] * v_m[0, 0] + r[1, 0] * v_m[1, 0] + r[2, 0] * v_m[2, 0],
                                r[0, 1] * v_m[0, 1] + r[1, 1] * v_m[1, 1] + r[2, 1] * v_m[2, 1],
                                r[0, 2] * v_m[0, 2] + r[1, 2] * v_m[1, 2] + r[2, 2] * v_m[2, 2])
        g_quats[gid] = quat_rotmat_vjp(q, v_m * wp.diag(s))
