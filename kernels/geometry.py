"""Per-point local geometry from a kNN table: covariance, PCA frame and normal.

One thread per point. The neighbourhood of point i is its kNN row (padding ``-1`` skipped),
which for self-queries includes the point itself.
"""

from __future__ import annotations

import warp as wp


@wp.func
def _canonical_sign(v: wp.vec3):
    """Flip v so that its largest-magnitude component is positive (a device-independent sign)."""
    a = wp.abs(v)
    c = v[0]
    if a[1] > a[0] and a[1] >= a[2]:
        c = v[1]
    elif a[2] > a[0] and a[2] > a[1]:
        c = v[2]
    if c < 0.0:
        return -v
    return v


@wp.kernel(enable_backward=False)
def local_pca(
    points: wp.array(dtype=wp.vec3),
    nbr: wp.array2d(dtype=wp.int64),
    viewpoint: wp.vec3,
    use_viewpoint: int,
    mean_out: wp.array(dtype=wp.vec3),
    cov_out: wp.array(dtype=wp.mat33),
    evals_out: wp.array(dtype=wp.vec3),
    frame_out: wp.array(dtype=wp.vec4),
    normal_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    k = nbr.shape[1]
    # neighbourhood mean, then the centred covariance (two passes: stable far from the origin)
    m = wp.vec3(0.0)
    c = int(0)
    for s in range(k):
        j = nbr[i, s]
        if j >= wp.int64(0):
            m += points[int(j)]
            c += 1
    p_i = points[i]
    if c == 0:
        m = p_i
    else:
        m = m / float(c)
    cov = wp.mat33(0.0)
    for s in range(k):
        j = nbr[i, s]
        if j >= wp.int64(0):
            d = points[int(j)] - m
            cov += wp.outer(d, d)
    if c > 0:
        cov = cov / float(c)
    mean_out[i] = m
    cov_out[i] = cov

    q, ev = wp.eig3(cov)
    # order the eigenpairs by decreasing eigenvalue: columns (major, middle, minor)
    i0 = int(0)
    i2 = int(0)
    for a in range(1, 3):
        if ev[a] > ev[i0]:
            i0 = a
        if ev[a] < ev[i2]:
            i2 = a
    if i0 == i2:  # all equal (isotropic or empty): keep the solver's order
        i0 = 0
        i2 = 2
    i1 = 3 - i0 - i2
    e0 = _canonical_sign(wp.vec3(q[0, i0], q[1, i0], q[2, i0]))
    n = wp.vec3(q[0, i2], q[1, i2], q[2, i2])
    if use_viewpoint != 0:
        if wp.dot(n, viewpoint - p_i) < 0.0:
            n = -n
    else:
        n = _canonical_sign(n)
    # re-orthonormalise and make the frame right-handed: columns (e0, n x e0, n)
    n = wp.normalize(n)
    e0 = wp.normalize(e0 - wp.dot(e0, n) * n)
    e1 = wp.cross(n, e0)
    evals_out[i] = wp.vec3(wp.max(ev[i0], 0.0), wp.max(ev[i1], 0.0), wp.max(ev[i2], 0.0))
    normal_out[i] = n
    rot = wp.mat33(e0[0], e1[0], n[0], e0[1], e1[1], n[1], e0[2], e1[2], n[2])
    qr = wp.quat_from_matrix(rot)  # xyzw
    w = qr[3]
    sgn = 1.0
    if w < 0.0:
        sgn = -1.0
    frame_out[i] = wp.vec4(sgn * w, sgn * qr[0], sgn * qr[1], sgn * qr[2])
