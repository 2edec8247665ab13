"""2D Gaussian (surfel) projection: the ray transform of each (camera, surfel) entry, its pixel
mean, box and camera-facing normal, forward and a hand-written backward (gsplat 1.5.3 semantics,
``Projection2DGSFused.cu``).

A surfel is the disc spanned by its rotation's first two axes scaled by ``scales[:2]`` around its
mean; ``scales[2]`` is not used. Its ray transform is ``T = K [s0 R r0 | s1 R r1 | p]`` (rows
stored row-major), with ``R`` the camera rotation, ``r_i`` the surfel's rotation columns and ``p``
its centre in camera coordinates; only ``fx, fy, cx, cy`` of ``K`` are read. The pixel mean and
extent solve ``T^T`` against the point (1, 1, -1) (the surfel's bounding quadric), as gsplat's.
"""

import warp as wp

from .projection import MAX_RADIUS, quat_rotmat_vjp, quat_to_rotmat, view_transform


@wp.func
def surfel_entry(mean: wp.vec3, q: wp.vec4, s: wp.vec3, vm: wp.mat44, K: wp.mat33, wf: float, hf: float,
                 near_plane: float, far_plane: float, radius_clip: float):
    """(valid, camera rotation, camera point p, surfel rotation, sign of the normal, ray
    transform T, pixel mean, radii as floats). Where valid is 0 the other values are meaningless."""
    rot, t = view_transform(vm)
    p = rot * mean + t
    r = quat_to_rotmat(q)
    a = rot * (wp.vec3(r[0, 0], r[1, 0], r[2, 0]) * s[0])
    b = rot * (wp.vec3(r[0, 1], r[1, 1], r[2, 1]) * s[1])
    n0 = rot * wp.vec3(r[0, 2], r[1, 2], r[2, 2])
    fx = K[0, 0]
    fy = K[1, 1]
    cx = K[0, 2]
    cy = K[1, 2]
    T = wp.mat33(fx * a[0] + cx * a[2], fx * b[0] + cx * b[2], fx * p[0] + cx * p[2],
                 fy * a[1] + cy * a[2], fy * b[1] + cy * b[2], fy * p[1] + cy * p[2],
                 a[2], b[2], p[2])
    valid = int(1)
    if p[2] <= near_plane or p[2] >= far_plane:
        valid = 0
    d = T[2, 0] * T[2, 0] + T[2, 1] * T[2, 1] - T[2, 2] * T[2, 2]
    inv = float(0.0)
    if d == 0.0:  # ill-conditioned (edge-on at the image centre): gsplat skips it
        valid = 0
    else:
        inv = 1.0 / d
    mx = (T[0, 0] * T[2, 0] + T[0, 1] * T[2, 1] - T[0, 2] * T[2, 2]) * inv
    my = (T[1, 0] * T[2, 0] + T[1, 1] * T[2, 1] - T[1, 2] * T[2, 2]) * inv
    ex = mx * mx - (T[0, 0] * T[0, 0] + T[0, 1] * T[0, 1] - T[0, 2] * T[0, 2]) * inv
    ey = my * my - (T[1, 0] * T[1, 0] + T[1, 1] * T[1, 1] - T[1, 2] * T[1, 2]) * inv
    # (non-finite values come only from degenerate inputs: culled rather than binned)
    if not (wp.isfinite(mx) and wp.isfinite(my) and wp.isfinite(ex) and wp.isfinite(ey)):
        valid = 0
        ex = 0.0
        ey = 0.0
    rx = wp.min(wp.ceil(3.33 * wp.sqrt(wp.max(1e-4, ex))), MAX_RADIUS)
    ry = wp.min(wp.ceil(3.33 * wp.sqrt(wp.max(1e-4, ey))), MAX_RADIUS)
    if rx <= radius_clip and ry <= radius_clip:
        valid = 0
    if mx + rx <= 0.0 or mx - rx >= wf or my + ry <= 0.0 or my - ry >= hf:
        valid = 0
    sign = float(-1.0)
    if wp.dot(-n0, p) > 0.0:  # the normal faces the camera
        sign = 1.0
    return valid, rot, p, r, sign, T, wp.vec2(mx, my), wp.vec2(rx, ry)


@wp.func
def dense_entry(idx: int, means: wp.array(dtype=wp.vec3), quats: wp.array(dtype=wp.vec4),
                scales: wp.array(dtype=wp.vec3), viewmats: wp.array(dtype=wp.mat44), Ks: wp.array(dtype=wp.mat33),
                n_gauss: int, n_cams: int, width: int, height: int, near_plane: float, far_plane: float,
                radius_clip: float):
    """:func:`surfel_entry` of dense entry idx = (image, Gaussian) over [B, C, N]: image i sees
    the Gaussians of batch i // n_cams."""
    cam = idx // n_gauss
    gid = (cam // n_cams) * n_gauss + idx - cam * n_gauss
    return surfel_entry(means[gid], quats[gid], scales[gid], viewmats[cam], Ks[cam], float(width), float(height),
                        near_plane, far_plane, radius_clip)


@wp.func
def write_entry(k: int, rot: wp.mat33, p: wp.vec3, r: wp.mat33, sign: float, T: wp.mat33, uv: wp.vec2, rxy: wp.vec2,
                radii: wp.array(dtype=wp.vec2i), means2d: wp.array(dtype=wp.vec2), depths: wp.array(dtype=float),
                ray_transforms: wp.array(dtype=wp.mat33), normals: wp.array(dtype=wp.vec3)):
    radii[k] = wp.vec2i(int(rxy[0]), int(rxy[1]))
    means2d[k] = uv
    depths[k] = p[2]
    ray_transforms[k] = T
    normals[k] = sign * (rot * wp.vec3(r[0, 2], r[1, 2], r[2, 2]))


@wp.kernel(enable_backward=False)
def visibility_2dgs_kernel(
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3),
    viewmats: wp.array(dtype=wp.mat44),
    Ks: wp.array(dtype=wp.mat33),
    n_gauss: int,
    n_cams: int,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    tid_offset: int,
    visible: wp.array(dtype=wp.int32),  # [B * C * N] 1 where the entry survives the culling
):
    """The packed projection's first pass: which entries survive (nothing else is stored)."""
    idx = wp.tid() + tid_offset
    valid, rot, p, r, sign, T, uv, rxy = dense_entry(idx, means, quats, scales, viewmats, Ks, n_gauss, n_cams, width,
                                                     height, near_plane, far_plane, radius_clip)
    visible[idx] = wp.int32(valid)


@wp.kernel(enable_backward=False)
def packed_2dgs_kernel(
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3),
    viewmats: wp.array(dtype=wp.mat44),
    Ks: wp.array(dtype=wp.mat33),
    n_gauss: int,
    n_cams: int,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    slot: wp.array(dtype=wp.int32),  # [B * C * N] inclusive scan of the first pass's visibility
    tid_offset: int,
    # outputs, [nnz]: the surviving entries in dense (batch, camera, Gaussian) order
    dense_ids: wp.array(dtype=wp.int64),
    radii: wp.array(dtype=wp.vec2i),
    means2d: wp.array(dtype=wp.vec2),
    depths: wp.array(dtype=float),
    ray_transforms: wp.array(dtype=wp.mat33),
    normals: wp.array(dtype=wp.vec3),
):
    """The second pass: each surviving entry written at its place in the scan."""
    idx = wp.tid() + tid_offset
    k = int(slot[idx]) - 1
    if k < 0 or (idx > 0 and int(slot[idx - 1]) == k + 1):
        return  # culled (the scan did not step here)
    valid, rot, p, r, sign, T, uv, rxy = dense_entry(idx, means, quats, scales, viewmats, Ks, n_gauss, n_cams, width,
                                                     height, near_plane, far_plane, radius_clip)
    dense_ids[k] = wp.int64(idx)
    write_entry(k, rot, p, r, sign, T, uv, rxy, radii, means2d, depths, ray_transforms, normals)


@wp.kernel(enable_backward=False)
def projection_2dgs_kernel(
    means: wp.array(dtype=wp.vec3),  # [B*N]
    quats: wp.array(dtype=wp.vec4),  # [B*N]
    scales: wp.array(dtype=wp.vec3),  # [B*N]
    viewmats: wp.array(dtype=wp.mat44),  # [B*C]
    Ks: wp.array(dtype=wp.mat33),  # [B*C]
    n_gauss: int,
    n_cams: int,  # cameras per batch: image i sees the Gaussians of batch i // n_cams
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    # outputs, flat over [B, C, N]; every entry is written (zeros where culled)
    radii: wp.array(dtype=wp.vec2i),
    means2d: wp.array(dtype=wp.vec2),
    depths: wp.array(dtype=float),
    ray_transforms: wp.array(dtype=wp.mat33),
    normals: wp.array(dtype=wp.vec3),
):
    idx = wp.tid()
    valid, rot, p, r, sign, T, uv, rxy = dense_entry(idx, means, quats, scales, viewmats, Ks, n_gauss, n_cams, width,
                                                     height, near_plane, far_plane, radius_clip)
    if valid == 1:
        write_entry(idx, rot, p, r, sign, T, uv, rxy, radii, means2d, depths, ray_transforms, normals)
    else:
        radii[idx] = wp.vec2i(0, 0)
        means2d[idx] = wp.vec2()
        depths[idx] = 0.0
        ray_transforms[idx] = wp.mat33()
        normals[idx] = wp.vec3()


@wp.kernel(enable_backward=False)
def projection_2dgs_bwd_kernel(
    means: wp.array(dtype=wp.vec3),
    quats: wp.array(dtype=wp.vec4),
    scales: wp.array(dtype=wp.vec3),
    viewmats: wp.array(dtype=wp.mat44),
    Ks: wp.array(dtype=wp.mat33),
    n_gauss: int,
    n_cams: int,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    need_viewmats: int,
    packed: int,  # 1: the incoming gradients are [nnz], entry e's at slot[e] - 1
    slot: wp.array(dtype=wp.int32),  # [B * C * N], read when packed
    # incoming gradients, flat over [B, C, N] (or [nnz] packed)
    v_means2d: wp.array(dtype=wp.vec2),
    v_depths: wp.array(dtype=float),
    v_ray_transforms: wp.array(dtype=wp.mat33),
    v_normals: wp.array(dtype=wp.vec3),
    # outgoing: written (one thread per Gaussian, cameras in order); viewmats accumulated
    g_means: wp.array(dtype=wp.vec3),
    g_quats: wp.array(dtype=wp.vec4),
    g_scales: wp.array(dtype=wp.vec3),
    g_viewmats: wp.array(dtype=wp.mat44),  # [B * C], zeroed by the caller; when need_viewmats
):
    """One thread per Gaussian sums its cameras' contributions in a fixed order (deterministic,
    no atomics but the viewmats'), recomputing each entry with :func:`surfel_entry`."""
    gid = wp.tid()
    batch = gid // n_gauss
    first = (batch * n_cams) * n_gauss + gid - batch * n_gauss
    mean = means[gid]
    q = quats[gid]
    s = scales[gid]
    v_mean = wp.vec3()
    v_r = wp.mat33()  # d loss / d (surfel rotation matrix)
    v_s0 = float(0.0)
    v_s1 = float(0.0)
    seen = int(0)
    for c in range(n_cams):
        cam = batch * n_cams + c
        e = first + c * n_gauss
        K = Ks[cam]
        valid, rot, p, r, sign, T, uv, rxy = surfel_entry(mean, q, s, viewmats[cam], K, float(width), float(height),
                                                          near_plane, far_plane, radius_clip)
        if valid == 0:
            continue
        seen = 1
        if packed == 1:
            e = int(slot[e]) - 1
        vT = v_ray_transforms[e]
        # means2d = (row0 . w, row1 . w) / d with w = (T20, T21, -T22), d = T20^2 + T21^2 - T22^2
        g_uv = v_means2d[e]
        d = T[2, 0] * T[2, 0] + T[2, 1] * T[2, 1] - T[2, 2] * T[2, 2]
        inv = 1.0 / d
        w = wp.vec3(T[2, 0], T[2, 1], -T[2, 2])
        r0 = wp.vec3(T[0, 0], T[0, 1], T[0, 2])
        r1 = wp.vec3(T[1, 0], T[1, 1], T[1, 2])
        nx = wp.dot(r0, w)
        ny = wp.dot(r1, w)
        # d means2d_i / d row i = w / d; d means2d_i / d row 2 = row_i (1, 1, -1) / d - 2 num_i w / d^2
        v_m = g_uv[0] * r0 + g_uv[1] * r1
        v_w = wp.vec3(v_m[0], v_m[1], -v_m[2]) * inv - 2.0 * (g_uv[0] * nx + g_uv[1] * ny) * inv * inv * w
        v_r0 = g_uv[0] * inv * w
        v_r1 = g_uv[1] * inv * w
        vT = vT + wp.mat33(v_r0[0], v_r0[1], v_r0[2],
                           v_r1[0], v_r1[1], v_r1[2],
                           v_w[0], v_w[1], v_w[2])
        # T = P [a | b | p], P = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        fx = K[0, 0]
        fy = K[1, 1]
        cx = K[0, 2]
        cy = K[1, 2]
        v_a = wp.vec3(fx * vT[0, 0], fy * vT[1, 0], cx * vT[0, 0] + cy * vT[1, 0] + vT[2, 0])
        v_b = wp.vec3(fx * vT[0, 1], fy * vT[1, 1], cx * vT[0, 1] + cy * vT[1, 1] + vT[2, 1])
        v_p = wp.vec3(fx * vT[0, 2], fy * vT[1, 2], cx * vT[0, 2] + cy * vT[1, 2] + vT[2, 2] + v_depths[e])
        v_n = sign * v_normals[e]  # normal = sign * R r2 (the sign is piecewise constant)
        rt = wp.transpose(rot)
        la = rt * v_a
        lb = rt * v_b
        ln = rt * v_n
        c0 = wp.vec3(r[0, 0], r[1, 0], r[2, 0])
        c1 = wp.vec3(r[0, 1], r[1, 1], r[2, 1])
        c2 = wp.vec3(r[0, 2], r[1, 2], r[2, 2])
        v_s0 += wp.dot(la, c0)
        v_s1 += wp.dot(lb, c1)
        v_r = v_r + wp.mat33(s[0] * la[0], s[1] * lb[0], ln[0],
                             s[0] * la[1], s[1] * lb[1], ln[1],
                             s[0] * la[2], s[1] * lb[2], ln[2])
        v_mean = v_mean + rt * v_p
        if need_viewmats == 1:
            v_rot = wp.outer(v_p, mean) + wp.outer(v_a, s[0] * c0) + wp.outer(v_b, s[1] * c1) + wp.outer(v_n, c2)
            wp.atomic_add(g_viewmats, cam, wp.mat44(
                v_rot[0, 0], v_rot[0, 1], v_rot[0, 2], v_p[0],
                v_rot[1, 0], v_rot[1, 1], v_rot[1, 2], v_p[1],
                v_rot[2, 0], v_rot[2, 1], v_rot[2, 2], v_p[2],
                0.0, 0.0, 0.0, 0.0))
    g_means[gid] = v_mean
    g_scales[gid] = wp.vec3(v_s0, v_s1, 0.0)
    if seen == 0:  # culled everywhere: zero (a zero quaternion would give 0 / 0 below)
        g_quats[gid] = wp.vec4()
    else:
        g_quats[gid] = quat_rotmat_vjp(q, v_r)
