"""The unscented-transform (UT) projection of 3D Gaussians through distorting lenses.

One thread per (batch, camera, Gaussian) entry. Semantics follow gsplat 1.5.3
(``ProjectionUT3DGSFused.cu`` and the camera models of ``Cameras.cuh``): the 7 sigma points of
the Gaussian go through the camera model, their weighted mean and covariance are the 2D Gaussian,
then gsplat's blur, culling and radii. With a rolling shutter each sigma point is projected at
the pose of the moment its image row (or column) is read, found by gsplat's 10 fixed-point
steps between the start and end poses. Not differentiable.
"""

import warp as wp

from .projection import ALPHA_THRESHOLD, MAX_DET, MAX_RADIUS, quat_to_rotmat, view_transform
from .tiles import tile_count

FLT_MAX = wp.constant(3.4028234663852886e38)
FLT_EPSILON = wp.constant(1.1920928955078125e-07)
PI_F = wp.constant(3.14159265358979323846)


@wp.func
def in_image_margin(pt: wp.vec2, wf: float, hf: float, margin: float) -> int:
    """1 where the point lies in [-m W, (1 + m) W) x [-m H, (1 + m) H) (m = margin factor)."""
    mx = wf * margin
    my = hf * margin
    if -mx <= pt[0] and pt[0] < wf + mx and -my <= pt[1] and pt[1] < hf + my:
        return 1
    return 0


@wp.func
def opencv_distort(x: float, y: float, rad_a: wp.vec3, rad_b: wp.vec3, tang: wp.vec2, prism: wp.vec4):
    """(icD, xd, yd): OpenCV's distortion of normalised point (x, y), icD = (1 + k1 r2 + k2 r2^2 +
    k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3), xd = icD x + 2 p1 x y + p2 (r2 + 2 x^2) + s1 r2 +
    s2 r2^2, yd = icD y + p1 (r2 + 2 y^2) + 2 p2 x y + s3 r2 + s4 r2^2."""
    x2 = x * x
    y2 = y * y
    r2 = x2 + y2
    a1 = 2.0 * x * y
    a2 = r2 + 2.0 * x2
    a3 = r2 + 2.0 * y2
    num = 1.0 + r2 * (rad_a[0] + r2 * (rad_a[1] + r2 * rad_a[2]))
    den = 1.0 + r2 * (rad_b[0] + r2 * (rad_b[1] + r2 * rad_b[2]))
    icd = num / den
    dx = tang[0] * a1 + tang[1] * a2 + r2 * (prism[0] + r2 * prism[1])
    dy = tang[0] * a3 + tang[1] * a1 + r2 * (prism[2] + r2 * prism[3])
    return icd, icd * x + dx, icd * y + dy


@wp.func
def opencv_pinhole_point(p: wp.vec3, K: wp.mat33, rad_a: wp.vec3, rad_b: wp.vec3, tang: wp.vec2, prism: wp.vec4,
                         wf: float, hf: float, margin: float):
    """(image point, valid) of a camera point through the OpenCV pinhole model: rational radial
    (k1..k3 over k4..k6), tangential (p1, p2) and thin prism (s1..s4) distortion. Invalid behind
    the camera (the point is then (0, 0)), where the radial factor is <= 0.8 (near a flip) or
    outside the image with its margin. Zero coefficients give the perfect pinhole exactly."""
    if p[2] <= 0.0:
        return wp.vec2(0.0, 0.0), 0
    icd, xd, yd = opencv_distort(p[0] / p[2], p[1] / p[2], rad_a, rad_b, tang, prism)
    pt = wp.vec2(xd * K[0, 0] + K[0, 2], yd * K[1, 1] + K[1, 2])
    valid = int(0)
    if icd > 0.8:
        valid = in_image_margin(pt, wf, hf, margin)
    return pt, valid


@wp.func
def fisheye_max_angle_cubic(a: float, b: float, c: float) -> float:
    """The smallest positive root of 1 + a x + b x^2 + c x^3 (x = theta^2), FLT_MAX if none
    (gsplat's ``compute_opencv_fisheye_max_angle``, branch for branch)."""
    if c == 0.0:
        if b == 0.0:
            if a >= 0.0:
                return FLT_MAX
            return -1.0 / a
        delta = a * a - 4.0 * b
        if delta >= 0.0:
            delta = wp.sqrt(delta) - a
            if delta > 0.0:
                return 2.0 / delta
        return FLT_MAX
    boc = b / c
    boc2 = boc * boc
    t1 = (9.0 * a * boc - 2.0 * b * boc2 - 27.0) / c
    t2 = 3.0 * a / c - boc2
    delta = t1 * t1 + 4.0 * t2 * t2 * t2
    if delta >= 0.0:
        d2 = wp.sqrt(delta)
        cube_root = wp.cbrt((d2 + t1) / 2.0)
        if cube_root != 0.0:
            soln = (cube_root - (t2 / cube_root) - boc) / 3.0
            if soln > 0.0:
                return soln
        return FLT_MAX
    # three real roots
    theta = wp.atan2(wp.sqrt(-delta), t1) / 3.0
    t3 = 2.0 * wp.sqrt(-t2)
    soln = FLT_MAX
    for i in range(3):
        s = (t3 * wp.cos(theta + float(i - 1) * (2.0 * PI_F / 3.0)) - boc) / 3.0
        if s > 0.0:
            soln = wp.min(soln, s)
    return soln


@wp.func
def fisheye_max_angle(k: wp.vec4, K: wp.mat33, wf: float, hf: float) -> float:
    """The largest angle off the axis the OpenCV fisheye model maps (theta is clamped to it):
    where theta (1 + k1 theta^2 + ... + k4 theta^8) stops increasing (closed form without k4,
    20 Newton steps from 1.57 with it, FLT_MAX where none is found), and at most the angle
    max(R / fx, R / fy) with R the principal point's distance to the farthest image corner."""
    max_angle = float(0.0)
    if k[3] == 0.0:
        max_angle = wp.sqrt(fisheye_max_angle_cubic(3.0 * k[0], 5.0 * k[1], 7.0 * k[2]))
    else:
        x = float(1.57)
        converged = int(0)
        for _ in range(20):
            x2 = x * x
            dfdx = x * (6.0 * k[0] + x2 * (20.0 * k[1] + x2 * (42.0 * k[2] + x2 * 72.0 * k[3])))
            f = 1.0 + x2 * (3.0 * k[0] + x2 * (5.0 * k[1] + x2 * (7.0 * k[2] + x2 * 9.0 * k[3])))
            dx = f / dfdx
            x = x - dx
            if wp.abs(dx) < 1.0e-6:
                converged = 1
                break
        max_angle = x
        if converged == 0 or not (max_angle > 0.0):
            max_angle = FLT_MAX
    mdx = wp.max(wf - K[0, 2], K[0, 2])
    mdy = wp.max(hf - K[1, 2], K[1, 2])
    max_r = wp.sqrt(mdx * mdx + mdy * mdy)
    return wp.min(max_angle, wp.max(max_r / K[0, 0], max_r / K[1, 1]))


@wp.func
def xy_norm(p: wp.vec3) -> float:
    """|(x, y)| without overflow (gsplat's ``numerically_stable_norm2``), FLT_EPSILON for 0."""
    ax = wp.abs(p[0])
    ay = wp.abs(p[1])
    lo = wp.min(ax, ay)
    hi = wp.max(ax, ay)
    norm = float(0.0)
    if hi > 0.0:
        ratio = lo / hi
        norm = hi * wp.sqrt(1.0 + ratio * ratio)
    if norm <= 0.0:
        norm = FLT_EPSILON
    return norm


# The ftheta camera's parameters (gsplat's FThetaCameraDistortionParameters, shared by all
# cameras) as 17 floats: the reference polynomial (0: pixel distance to angle, 1: angle to pixel
# distance), the 6 coefficients of each polynomial (constant first), max_angle, and c, d, e.
FT_P2A = wp.constant(1)
FT_A2P = wp.constant(7)
FT_MAX_ANGLE = wp.constant(13)
FT_CDE = wp.constant(14)


@wp.func
def poly6(ft: wp.array(dtype=float), o: int, x: float) -> float:
    return ft[o] + x * (ft[o + 1] + x * (ft[o + 2] + x * (ft[o + 3] + x * (ft[o + 4] + x * ft[o + 5]))))


@wp.func
def poly6_inverse(ft: wp.array(dtype=float), ref: int, approx: int, y: float):
    """(x, converged) with poly(ref)(x) = y: 3 Newton steps from poly(approx)(y), converged once a
    step is below 1e-6 (gsplat's ``eval_poly_inverse_horner_newton`` for the ftheta camera)."""
    x = poly6(ft, approx, y)
    converged = int(0)
    for _ in range(3):
        df = ft[ref + 1] + x * (2.0 * ft[ref + 2] + x * (3.0 * ft[ref + 3] + x * (4.0 * ft[ref + 4]
                                                                              + x * 5.0 * ft[ref + 5])))
        dx = (poly6(ft, ref, x) - y) / df
        x = x - dx
        if wp.abs(dx) < 1.0e-6:
            converged = 1
            break
    return x, converged


@wp.func
def ftheta_point(p: wp.vec3, K: wp.mat33, ft: wp.array(dtype=float), wf: float, hf: float, margin: float):
    """(image point, valid) through the ftheta model: pixel distance delta(theta) by the forward
    polynomial (or the inverse of the backward one), the affine [c d; e 1], around the principal
    point + 0.5 (ftheta's pixel origin is the first pixel's centre). theta is clamped to
    max_angle. Invalid behind the camera, where the inversion does not converge, or outside the
    image with its margin."""
    if p[2] <= 0.0:
        return wp.vec2(0.0, 0.0), 0
    norm = xy_norm(p)
    theta = wp.atan2(norm, p[2])
    max_angle = ft[FT_MAX_ANGLE]
    if not (theta < max_angle):
        theta = max_angle
    delta = float(0.0)
    ok = int(1)
    if ft[0] == 0.0:
        delta, ok = poly6_inverse(ft, FT_P2A, FT_A2P, theta)
    else:
        delta = poly6(ft, FT_A2P, theta)
    if ok == 0:
        return wp.vec2(0.0, 0.0), 0
    u = delta * p[0] / norm
    v = delta * p[1] / norm
    pt = wp.vec2(ft[FT_CDE] * u + ft[FT_CDE + 1] * v + K[0, 2] + 0.5, ft[FT_CDE + 2] * u + v + K[1, 2] + 0.5)
    valid = in_image_margin(pt, wf, hf, margin)
    if not (theta <= max_angle):
        valid = 0
    return pt, valid


@wp.func
def fisheye_point(p: wp.vec3, K: wp.mat33, k: wp.vec4, max_angle: float, wf: float, hf: float, margin: float):
    """(image point, valid) through the OpenCV fisheye model: r_d = theta (1 + k1 theta^2 + k2
    theta^4 + k3 theta^6 + k4 theta^8), theta = atan2(|(x, y)|, z) clamped to ``max_angle``.
    Invalid behind the camera or where r_d <= 0 (the point is then (0, 0)), or outside the image
    with its margin."""
    if p[2] <= 0.0:
        return wp.vec2(0.0, 0.0), 0
    norm = xy_norm(p)
    theta = wp.atan2(norm, p[2])
    if not (theta < max_angle):
        theta = max_angle
    t2 = theta * theta
    delta = theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) / norm
    if not (delta > 0.0):
        return wp.vec2(0.0, 0.0), 0
    pt = wp.vec2(K[0, 0] * delta * p[0] + K[0, 2], K[1, 1] * delta * p[1] + K[1, 2])
    valid = in_image_margin(pt, wf, hf, margin)
    if not (theta <= max_angle):
        valid = 0
    return pt, valid


@wp.func
def camera_point(p: wp.vec3, K: wp.mat33, camera: int, rad_a: wp.vec3, rad_b: wp.vec3, tang: wp.vec2,
                 prism: wp.vec4, max_angle: float, ft: wp.array(dtype=float), wf: float, hf: float, margin: float):
    """(image point, valid) of a camera point through the entry's model (the fisheye's k1..k4 are
    rad_a and rad_b[0]; ``ft`` the ftheta parameters)."""
    pt = wp.vec2(0.0, 0.0)
    ok = int(0)
    if camera == 2:
        pt, ok = fisheye_point(p, K, wp.vec4(rad_a[0], rad_a[1], rad_a[2], rad_b[0]), max_angle, wf, hf, margin)
    elif camera == 3:
        pt, ok = ftheta_point(p, K, ft, wf, hf, margin)
    else:
        pt, ok = opencv_pinhole_point(p, K, rad_a, rad_b, tang, prism, wf, hf, margin)
    return pt, ok


GLOBAL_SHUTTER = wp.constant(4)  # splatkit.cameras.RollingShutterType.GLOBAL


@wp.func
def shutter_time(pt: wp.vec2, rs_type: int, wf: float, hf: float) -> float:
    """Relative read-out time of image point ``pt`` in [0, 1] across the frame (extrapolated off
    the image), by gsplat's rolling-shutter types 0-3 (top to bottom, left to right, bottom to
    top, right to left)."""
    if rs_type == 0:
        return wp.floor(pt[1]) / (hf - 1.0)
    if rs_type == 1:
        return wp.floor(pt[0]) / (wf - 1.0)
    if rs_type == 2:
        return (hf - wp.ceil(pt[1])) / (hf - 1.0)
    if rs_type == 3:
        return (wf - wp.ceil(pt[0])) / (wf - 1.0)
    return 0.0


@wp.func
def slerp(a: wp.quat, b: wp.quat, t: float) -> wp.quat:
    """Shortest-path spherical interpolation, normalised (glm's ``slerp``: linear within 1e-7 of
    equal rotations)."""
    c = wp.dot(a, b)
    z = b
    if c < 0.0:
        z = -b
        c = -c
    r = wp.quat()
    if c > 1.0 - FLT_EPSILON:
        r = (1.0 - t) * a + t * z
    else:
        ang = wp.acos(c)
        r = (wp.sin((1.0 - t) * ang) * a + wp.sin(t * ang) * z) / wp.sin(ang)
    return wp.normalize(r)


@wp.func
def shutter_pose(q0: wp.quat, t0: wp.vec3, q1: wp.quat, t1: wp.vec3, t: float):
    """World-to-camera (rotation, translation) at relative time t: translation linear, rotation
    slerped."""
    return slerp(q0, q1, t), (1.0 - t) * t0 + t * t1


@wp.func
def shutter_point(pw: wp.vec3, q0: wp.quat, t0: wp.vec3, q1: wp.quat, t1: wp.vec3, rs_type: int, K: wp.mat33,
                  camera: int, rad_a: wp.vec3, rad_b: wp.vec3, tang: wp.vec2, prism: wp.vec4, max_angle: float,
                  ft: wp.array(dtype=float), wf: float, hf: float, margin: float):
    """(image point, valid) of world point pw through a rolling shutter (gsplat's
    ``world_point_to_image_point_shutter_pose``): start from its start-pose projection (else the
    end pose's; invalid if neither is valid), then 10 times re-project at the pose of the time
    of the last image point. Valid once started, as gsplat's."""
    ps, vs = camera_point(wp.quat_rotate(q0, pw) + t0, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf,
                          margin)
    pe, ve = camera_point(wp.quat_rotate(q1, pw) + t1, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf,
                          margin)
    if vs == 0 and ve == 0:
        return pe, 0
    prev = pe
    if vs == 1:
        prev = ps
    for _ in range(10):
        q, t = shutter_pose(q0, t0, q1, t1, shutter_time(prev, rs_type, wf, hf))
        prev, ok = camera_point(wp.quat_rotate(q, pw) + t, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf,
                                margin)
    return prev, 1


@wp.kernel
def projection_ut_kernel(
    means: wp.array(dtype=wp.vec3),  # [B*N]
    quats: wp.array(dtype=wp.vec4),  # [B*N] wxyz, normalised here
    scales: wp.array(dtype=wp.vec3),  # [B*N]
    opacities: wp.array(dtype=float),  # [B*N], used when use_opacities
    viewmats: wp.array(dtype=wp.mat44),  # [B*C]
    viewmats_rs: wp.array(dtype=wp.mat44),  # [B*C] end-of-frame poses, read when rs_type != GLOBAL_SHUTTER
    rs_type: int,  # splatkit.cameras.RollingShutterType's value
    Ks: wp.array(dtype=wp.mat33),  # [B*C]
    radial: wp.array2d(dtype=float),  # [B*C, 6] (pinhole) or [B*C, 4] (fisheye), used when has_radial
    tangential: wp.array(dtype=wp.vec2),  # [B*C], used when has_tangential
    thin_prism: wp.array(dtype=wp.vec4),  # [B*C], used when has_thin_prism
    ft: wp.array(dtype=float),  # [17] the ftheta camera's parameters (FT_*), read when camera == 3
    n_gauss: int,
    n_cams: int,  # cameras per batch: image i sees the Gaussians of batch i // n_cams
    width: int,
    height: int,
    eps2d: float,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
    use_opacities: int,
    calc_compensations: int,
    camera: int,  # 0 pinhole (OpenCV distortion), 2 fisheye (OpenCV fisheye), 3 ftheta
    has_radial: int,
    has_tangential: int,
    has_thin_prism: int,
    ut_alpha: float,
    ut_beta: float,
    ut_kappa: float,
    margin: float,  # in_image_margin_factor
    require_all: int,  # require_all_sigma_points_valid
    tile_size: int,  # > 0: also count the tiles each entry touches and write the visibility
    tile_width: int,
    tile_height: int,
    offset: int,  # first entry of this launch (CPU launches are split over threads)
    # outputs, flat over [B, C, N]
    radii: wp.array(dtype=wp.vec2i),
    means2d: wp.array(dtype=wp.vec2),
    depths: wp.array(dtype=float),
    conics: wp.array(dtype=wp.vec3),
    compensations: wp.array(dtype=float),  # written when calc_compensations
    tiles: wp.array(dtype=wp.int32),  # written when tile_size > 0
    visible: wp.array(dtype=wp.int32),  # written when tile_size > 0: 1 where both radii are > 0
):
    idx = wp.tid() + offset
    cam = idx // n_gauss
    gid = (cam // n_cams) * n_gauss + idx - cam * n_gauss
    wf = float(width)
    hf = float(height)
    K = Ks[cam]
    rot, t = view_transform(viewmats[cam])
    mc = rot * means[gid] + t
    q0 = wp.quat_identity()
    q1 = wp.quat_identity()
    t1 = wp.vec3(0.0, 0.0, 0.0)
    if rs_type != GLOBAL_SHUTTER:  # the mean's depth at mid-frame, as gsplat's
        q0 = wp.quat_from_matrix(rot)
        rot1, t1 = view_transform(viewmats_rs[cam])
        q1 = wp.quat_from_matrix(rot1)
        qh, th = shutter_pose(q0, t, q1, t1, 0.5)
        mc = wp.quat_rotate(qh, means[gid]) + th

    valid = int(1)
    uv = wp.vec2(0.0, 0.0)
    cov = wp.vec3(0.0, 0.0, 0.0)  # (xx, xy, yy) before the blur
    if mc[2] < near_plane or mc[2] > far_plane:
        valid = 0

    if valid == 1:
        rad_a = wp.vec3(0.0, 0.0, 0.0)
        rad_b = wp.vec3(0.0, 0.0, 0.0)
        if has_radial == 1:
            rad_a = wp.vec3(radial[cam, 0], radial[cam, 1], radial[cam, 2])
            if camera == 0:
                rad_b = wp.vec3(radial[cam, 3], radial[cam, 4], radial[cam, 5])
            else:  # the fisheye's k4
                rad_b = wp.vec3(radial[cam, 3], 0.0, 0.0)
        tang = wp.vec2(0.0, 0.0)
        if has_tangential == 1:
            tang = tangential[cam]
        prism = wp.vec4(0.0, 0.0, 0.0, 0.0)
        if has_thin_prism == 1:
            prism = thin_prism[cam]
        max_angle = float(0.0)
        if camera == 2:
            max_angle = fisheye_max_angle(wp.vec4(rad_a[0], rad_a[1], rad_a[2], rad_b[0]), K, wf, hf)

        # sigma points mean +- sqrt(3 + lambda) s_i R[:, i] (the covariance's closed-form SVD),
        # offset from the camera-space mean rather than rebuilt in world space (same points,
        # without the world coordinates' rounding)
        lam = ut_alpha * ut_alpha * (3.0 + ut_kappa) - 3.0
        gamma = wp.sqrt(3.0 + lam)
        wi = 1.0 / (2.0 * (3.0 + lam))
        Rw = quat_to_rotmat(quats[gid])  # (world frame; R in the camera's)
        R = rot * Rw
        s = scales[gid]
        d0 = gamma * s[0] * wp.vec3(R[0, 0], R[1, 0], R[2, 0])
        d1 = gamma * s[1] * wp.vec3(R[0, 1], R[1, 1], R[2, 1])
        d2 = gamma * s[2] * wp.vec3(R[0, 2], R[1, 2], R[2, 2])

        p0 = wp.vec2(0.0, 0.0)
        p1 = wp.vec2(0.0, 0.0)
        p2 = wp.vec2(0.0, 0.0)
        p3 = wp.vec2(0.0, 0.0)
        p4 = wp.vec2(0.0, 0.0)
        p5 = wp.vec2(0.0, 0.0)
        p6 = wp.vec2(0.0, 0.0)
        v0 = int(0)
        v1 = int(0)
        v2 = int(0)
        v3 = int(0)
        v4 = int(0)
        v5 = int(0)
        v6 = int(0)
        if rs_type == GLOBAL_SHUTTER:
            p0, v0 = camera_point(mc, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf, margin)
            p1, v1 = camera_point(mc + d0, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf, margin)
            p2, v2 = camera_point(mc + d1, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf, margin)
            p3, v3 = camera_point(mc + d2, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf, margin)
            p4, v4 = camera_point(mc - d0, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf, margin)
            p5, v5 = camera_point(mc - d1, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf, margin)
            p6, v6 = camera_point(mc - d2, K, camera, rad_a, rad_b, tang, prism, max_angle, ft, wf, hf, margin)
        else:  # the same points in world space, each at its read-out pose
            w0 = gamma * s[0] * wp.vec3(Rw[0, 0], Rw[1, 0], Rw[2, 0])
            w1 = gamma * s[1] * wp.vec3(Rw[0, 1], Rw[1, 1], Rw[2, 1])
            w2 = gamma * s[2] * wp.vec3(Rw[0, 2], Rw[1, 2], Rw[2, 2])
            mw = means[gid]
            p0, v0 = shutter_point(mw, q0, t, q1, t1, rs_type, K, camera, rad_a, rad_b, tang, prism, max_angle, ft,
                                   wf, hf, margin)
            p1, v1 = shutter_point(mw + w0, q0, t, q1, t1, rs_type, K, camera, rad_a, rad_b, tang, prism, max_angle, ft,
                                   wf, hf, margin)
            p2, v2 = shutter_point(mw + w1, q0, t, q1, t1, rs_type, K, camera, rad_a, rad_b, tang, prism, max_angle, ft,
                                   wf, hf, margin)
            p3, v3 = shutter_point(mw + w2, q0, t, q1, t1, rs_type, K, camera, rad_a, rad_b, tang, prism, max_angle, ft,
                                   wf, hf, margin)
            p4, v4 = shutter_point(mw - w0, q0, t, q1, t1, rs_type, K, camera, rad_a, rad_b, tang, prism, max_angle, ft,
                                   wf, hf, margin)
            p5, v5 = shutter_point(mw - w1, q0, t, q1, t1, rs_type, K, camera, rad_a, rad_b, tang, prism, max_angle, ft,
                                   wf, hf, margin)
            p6, v6 = shutter_point(mw - w2, q0, t, q1, t1, rs_type, K, camera, rad_a, rad_b, tang, prism, max_angle, ft,
                                   wf, hf, margin)
        n_ok = v0 + v1 + v2 + v3 + v4 + v5 + v6
        if require_all == 1:
            if n_ok < 7:
                valid = 0
        elif n_ok == 0:
            valid = 0
        if valid == 1:
            # The weights sum to 1, so with e_i = p_i - p0 and o = sum_i w_i e_i the mean is p0 + o
            # and the covariance sum_i wc_i (p_i - mean)(p_i - mean)^T is sum_i w_i e_i e_i^T +
            # (beta - alpha^2) o o^T: the same values without the cancellation of w0 = -99 and
            # wc0 = -96 (the defaults) against the other six weights.
            e1 = p1 - p0
            e2 = p2 - p0
            e3 = p3 - p0
            e4 = p4 - p0
            e5 = p5 - p0
            e6 = p6 - p0
            off = wi * (e1 + e2 + e3 + e4 + e5 + e6)
            uv = p0 + off
            wo = ut_beta - ut_alpha * ut_alpha
            sxx = wi * (e1[0] * e1[0] + e2[0] * e2[0] + e3[0] * e3[0] + e4[0] * e4[0] + e5[0] * e5[0]
                        + e6[0] * e6[0]) + wo * off[0] * off[0]
            sxy = wi * (e1[0] * e1[1] + e2[0] * e2[1] + e3[0] * e3[1] + e4[0] * e4[1] + e5[0] * e5[1]
                        + e6[0] * e6[1]) + wo * off[0] * off[1]
            syy = wi * (e1[1] * e1[1] + e2[1] * e2[1] + e3[1] * e3[1] + e4[1] * e4[1] + e5[1] * e5[1]
                        + e6[1] * e6[1]) + wo * off[1] * off[1]
            cov = wp.vec3(sxx, sxy, syy)

    r = wp.vec2i(0, 0)
    conic = wp.vec3(0.0, 0.0, 0.0)
    comp = float(0.0)
    if valid == 1:
        a = cov[0] + eps2d
        c = cov[2] + eps2d
        det = a * c - cov[1] * cov[1]
        comp = wp.sqrt(wp.max(0.0, (cov[0] * cov[2] - cov[1] * cov[1]) / det))
        if not (det > 0.0 and det <= MAX_DET):  # also culls NaN
            valid = 0
        extend = float(3.33)
        if valid == 1 and use_opacities == 1:
            # gsplat's UT kernel scales by the compensation whether or not it is returned
            opac = opacities[gid] * comp
            if opac < ALPHA_THRESHOLD:
                valid = 0
            else:
                extend = wp.min(extend, wp.sqrt(2.0 * wp.log(opac / ALPHA_THRESHOLD)))
        if valid == 1:
            b = 0.5 * (a + c)
            lmax = b + wp.sqrt(wp.max(0.01, b * b - det))  # the larger eigenvalue
            r1 = extend * wp.sqrt(lmax)
            rx = wp.min(wp.ceil(wp.min(extend * wp.sqrt(a), r1)), MAX_RADIUS)
            ry = wp.min(wp.ceil(wp.min(extend * wp.sqrt(c), r1)), MAX_RADIUS)
            if rx <= radius_clip and ry <= radius_clip:
                valid = 0
            if uv[0] + rx <= 0.0 or uv[0] - rx >= wf or uv[1] + ry <= 0.0 or uv[1] - ry >= hf:
                valid = 0
            if valid == 1:
                r = wp.vec2i(int(rx), int(ry))
                inv = 1.0 / det
                conic = wp.vec3(c * inv, -cov[1] * inv, a * inv)
    depth = float(0.0)
    if valid == 1:
        depth = mc[2]
    else:  # culled entries are written as zeros
        uv = wp.vec2(0.0, 0.0)
        comp = 0.0
    radii[idx] = r
    means2d[idx] = uv
    depths[idx] = depth
    conics[idx] = conic
    if calc_compensations == 1:
        compensations[idx] = comp
    if tile_size > 0:
        tiles[idx] = tile_count(uv, r, tile_size, tile_width, tile_height)
        vis = int(0)
        if r[0] > 0 and r[1] > 0:
            vis = 1
        visible[idx] = vis
