"""Camera rays of pixel centres (gsplat 1.5.3's ``image_point_to_world_ray_shutter_pose``).

Inverse of the camera models of ``projection_ut``: OpenCV pinhole with rational radial,
tangential and thin-prism distortion (undistorted by Newton's method, at most 5 steps, as
gsplat's), the OpenCV fisheye (theta from the distorted radius by Newton's method from the
equidistant guess, at most 20 steps) and the ftheta camera (its backward polynomial, or 3
Newton steps inverting the forward one). A ray that does not converge, flips the image or leaves the
fisheye's field of view is invalid: the pixel composites nothing. With a rolling shutter the ray
leaves the camera at the pose of the moment its row (or column) is read.
"""

import warp as wp

from .projection_ut import (FT_A2P, FT_CDE, FT_P2A, GLOBAL_SHUTTER, fisheye_max_angle, opencv_distort, poly6,
                           poly6_inverse, shutter_pose, shutter_time)


@wp.func
def undistort_pinhole(xd: float, yd: float, rad_a: wp.vec3, rad_b: wp.vec3, tang: wp.vec2, prism: wp.vec4):
    """(x, y, converged): the normalised point that the OpenCV pinhole model distorts to (xd, yd)
    (gsplat's ``compute_undistortion_newton``: the residual of the projection's model and its
    Jacobian written out, steps stop below 1e-6 in both coordinates)."""
    k1 = rad_a[0]
    k2 = rad_a[1]
    k3 = rad_a[2]
    k4 = rad_b[0]
    k5 = rad_b[1]
    k6 = rad_b[2]
    p1 = tang[0]
    p2 = tang[1]
    x = xd
    y = yd
    converged = int(0)
    for _ in range(5):
        d, dist_x, dist_y = opencv_distort(x, y, rad_a, rad_b, tang, prism)  # the projection's model
        if not (d > 0.0):  # a flip no real lens makes
            break
        fx = dist_x - xd  # the residual, and below its Jacobian
        fy = dist_y - yd
        r = x * x + y * y
        alpha = 1.0 + r * (k1 + r * (k2 + r * k3))
        beta = 1.0 + r * (k4 + r * (k5 + r * k6))
        alpha_r = k1 + r * (2.0 * k2 + r * (3.0 * k3))
        beta_r = k4 + r * (2.0 * k5 + r * (3.0 * k6))
        d_r = (alpha_r * beta - alpha * beta_r) / (beta * beta)
        d_x = 2.0 * x * d_r
        d_y = 2.0 * y * d_r
        fx_x = d + d_x * x + 2.0 * p1 * y + 6.0 * p2 * x + 2.0 * x * (prism[0] + 2.0 * prism[1] * r)
        fx_y = d_y * x + 2.0 * p1 * x + 2.0 * p2 * y + 2.0 * y * (prism[0] + 2.0 * prism[1] * r)
        fy_x = d_x * y + 2.0 * p2 * y + 2.0 * p1 * x + 2.0 * x * (prism[2] + 2.0 * prism[3] * r)
        fy_y = d + d_y * y + 2.0 * p2 * x + 6.0 * p1 * y + 2.0 * y * (prism[2] + 2.0 * prism[3] * r)
        det = fx_y * fy_x - fx_x * fy_y
        if wp.abs(det) < 1.0e-6:
            break
        dx = (fx * fy_y - fy * fx_y) / det
        dy = (fy * fx_x - fx * fy_x) / det
        x = x + dx
        y = y + dy
        if wp.abs(dx) < 1.0e-6 and wp.abs(dy) < 1.0e-6:
            converged = 1
            break
    return x, y, converged


@wp.func
def fisheye_ray(u: float, v: float, k: wp.vec4, max_angle: float, max_dist: float):
    """(camera direction, valid) of normalised image point (u, v) through the OpenCV fisheye."""
    delta = wp.sqrt(u * u + v * v)
    theta = delta * max_angle / max_dist  # the equidistant guess
    converged = int(0)
    for _ in range(20):
        t2 = theta * theta
        f = theta * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
        df = 1.0 + t2 * (3.0 * k[0] + t2 * (5.0 * k[1] + t2 * (7.0 * k[2] + t2 * 9.0 * k[3])))
        dt = (f - delta) / df
        theta = theta - dt
        if wp.abs(dt) < 1.0e-6:
            converged = 1
            break
    if theta < 0.0 or theta >= max_angle or converged == 0:
        return wp.vec3(0.0, 0.0, 1.0), 0
    if delta >= 1.0e-6:
        s = wp.sin(theta) / delta
        return wp.vec3(s * u, s * v, wp.cos(theta)), 1
    return wp.vec3(0.0, 0.0, 1.0), 1


@wp.func
def ftheta_ray(px: float, py: float, K: wp.mat33, ft: wp.array(dtype=float)):
    """(camera direction, valid) of pixel point (px, py) through the ftheta model (gsplat's
    ``FThetaCameraModel::image_point_to_camera_ray``): the affine undone, theta by the backward
    polynomial (or the inverse of the forward one)."""
    c = ft[FT_CDE]
    d = ft[FT_CDE + 1]
    e = ft[FT_CDE + 2]
    x = px - (K[0, 2] + 0.5)
    y = py - (K[1, 2] + 0.5)
    u = (x - d * y) / (c - e * d)
    v = (-e * x + c * y) / (c - e * d)
    delta = wp.sqrt(u * u + v * v)
    theta = float(0.0)
    ok = int(1)
    if ft[0] == 0.0:
        theta = poly6(ft, FT_P2A, delta)
    else:
        theta, ok = poly6_inverse(ft, FT_A2P, FT_P2A, delta)
    if ok == 0:
        return wp.vec3(0.0, 0.0, 1.0), 0
    if delta >= 1.0e-6:
        s = wp.sin(theta) / delta
        return wp.vec3(s * u, s * v, wp.cos(theta)), 1
    return wp.vec3(0.0, 0.0, 1.0), 1


@wp.kernel(enable_backward=False)
def camera_rays(
    viewmats: wp.array(dtype=wp.mat44),  # [I] world-to-camera (at the frame's start)
    viewmats_rs: wp.array(dtype=wp.mat44),  # [I] at its end, read when rs_type != GLOBAL_SHUTTER
    rs_type: int,
    Ks: wp.array(dtype=wp.mat33),  # [I]
    radial: wp.array2d(dtype=float),  # [I, 6] (pinhole) or [I, 4] (fisheye), read when has_radial
    tangential: wp.array(dtype=wp.vec2),  # [I], read when has_tangential
    prism: wp.array(dtype=wp.vec4),  # [I], read when has_prism
    ftheta: wp.array(dtype=float),  # [17] the ftheta parameters (projection_ut's FT_*), read when camera == 3
    width: int,
    height: int,
    camera: int,  # 0 pinhole (OpenCV distortion), 2 fisheye (OpenCV fisheye), 3 ftheta
    has_radial: int,
    has_tangential: int,
    has_prism: int,
    tid_offset: int,
    origins: wp.array(dtype=wp.vec3),  # [I * H * W] world
    dirs: wp.array(dtype=wp.vec3),  # [I * H * W] world, unit
    valid: wp.array(dtype=wp.int32),  # [I * H * W]
):
    t = wp.tid() + tid_offset
    img = t // (width * height)
    pix = t % (width * height)
    px = float(pix % width) + 0.5
    py = float(pix // width) + 0.5
    K = Ks[img]
    u = (px - K[0, 2]) / K[0, 0]
    v = (py - K[1, 2]) / K[1, 1]
    d = wp.vec3(0.0, 0.0, 1.0)
    ok = int(1)
    if camera == 2:
        k = wp.vec4(0.0, 0.0, 0.0, 0.0)
        if has_radial == 1:
            k = wp.vec4(radial[img, 0], radial[img, 1], radial[img, 2], radial[img, 3])
        wf = float(width)
        hf = float(height)
        max_angle = fisheye_max_angle(k, K, wf, hf)
        max_dist = wp.max(wf / 2.0 / K[0, 0], hf / 2.0 / K[1, 1])
        d, ok = fisheye_ray(u, v, k, max_angle, max_dist)
    elif camera == 3:
        d, ok = ftheta_ray(px, py, K, ftheta)
    else:
        if has_radial == 1 or has_tangential == 1 or has_prism == 1:
            rad_a = wp.vec3(0.0, 0.0, 0.0)
            rad_b = wp.vec3(0.0, 0.0, 0.0)
            tang = wp.vec2(0.0, 0.0)
            pr = wp.vec4(0.0, 0.0, 0.0, 0.0)
            if has_radial == 1:
                rad_a = wp.vec3(radial[img, 0], radial[img, 1], radial[img, 2])
                rad_b = wp.vec3(radial[img, 3], radial[img, 4], radial[img, 5])
            if has_tangential == 1:
                tang = tangential[img]
            if has_prism == 1:
                pr = prism[img]
            x, y, ok = undistort_pinhole(u, v, rad_a, rad_b, tang, pr)
            d = wp.vec3(x, y, 1.0)
        else:
            d = wp.vec3(u, v, 1.0)
        d = d / wp.length(d)
    V = viewmats[img]
    # world ray of the camera ray: R^T d from the centre -R^T t
    rot = wp.mat33(V[0, 0], V[0, 1], V[0, 2], V[1, 0], V[1, 1], V[1, 2], V[2, 0], V[2, 1], V[2, 2])
    tr = wp.vec3(V[0, 3], V[1, 3], V[2, 3])
    if rs_type == GLOBAL_SHUTTER:
        Rt = wp.transpose(rot)
        origins[t] = -(Rt * tr)
        dirs[t] = Rt * d
    else:
        V1 = viewmats_rs[img]
        rot1 = wp.mat33(V1[0, 0], V1[0, 1], V1[0, 2], V1[1, 0], V1[1, 1], V1[1, 2], V1[2, 0], V1[2, 1], V1[2, 2])
        q, tq = shutter_pose(wp.quat_from_matrix(rot), tr, wp.quat_from_matrix(rot1), wp.vec3(V1[0, 3], V1[1, 3], V1[2, 3]),
                             shutter_time(wp.vec2(px, py), rs_type, float(width), float(height)))
        origins[t] = -wp.quat_rotate_inv(q, tq)
        dirs[t] = wp.quat_rotate_inv(q, d)
    valid[t] = wp.int32(ok)
