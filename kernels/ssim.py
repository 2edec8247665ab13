"""Warp kernels of the fused SSIM (``splatkit.losses.fused_ssim``): an 11x11 Gaussian window
(sigma 1.5) applied as two separable passes with zero padding, forward and backward.

Images are flat float32 planes (``B * C`` planes of ``H * W`` pixels, row-major), one thread per
pixel; ``offset`` is the first pixel of a launch (CPU launches are split over threads). Every
buffer is its own 1-D array: Warp's byte offsets are int32 products, so the host keeps each
launch's buffers under 2**29 floats (it splits larger batches by planes).

Forward: :func:`ssim_rows_kernel` filters the rows of x, x^2, y, y^2 and x*y into five buffers;
:func:`ssim_cols_kernel` filters their columns into the local means, variances and covariance,
then writes the SSIM map and the map's partial derivatives with respect to the local statistics
of ``img1`` (mu1, E[x^2], E[xy]) that the backward needs.

Backward of the mean SSIM: the partials (zero outside the averaged region) are filtered by the
same window again (it is symmetric, so it is its own adjoint): :func:`ssim_grad_rows_kernel`, then
:func:`ssim_grad_cols_kernel`, which applies the chain rule through mu1 = w * x, E[x^2] = w * x^2
and E[xy] = w * (x y) and scales by d loss / d map (the upstream gradient over the pixel count).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

RADIUS = 5  # the window is 2 * RADIUS + 1 = 11 taps
C1 = 0.01**2
C2 = 0.03**2

_vec11 = wp.types.vector(length=11, dtype=wp.float32)
# exp(-(d - 5)^2 / (2 * 1.5^2)) normalised to sum 1, as float32 (the classic pytorch-ssim window
# computed in float32, whose values the fused-ssim package uses; taps 4 and 6 sit one float32 ulp
# below the float64 normalisation rounded)
GAUSS = (
    0.001028380123898387,
    0.0075987582094967365,
    0.036000773310661316,
    0.10936068743467331,
    0.21300552785396576,
    0.26601171493530273,
    0.21300552785396576,
    0.10936068743467331,
    0.036000773310661316,
    0.0075987582094967365,
    0.001028380123898387,
)
_W = wp.constant(_vec11(*GAUSS))


# Each filter sums its taps in one of two loops: all 11 (a literal range, which Warp unrolls into
# constant weights: 2-3x faster on the CPU) where the window lies inside the image, else only the
# taps inside (zero padding). ``step`` is 1 along rows and the width along columns.


@wp.func
def _tap_range(pos: int, size: int) -> wp.vec2i:
    """The taps [lo, hi) of the window centred at ``pos`` that fall inside [0, size)."""
    return wp.vec2i(wp.max(0, RADIUS - pos), wp.min(2 * RADIUS + 1, size + RADIUS - pos))


@wp.func
def _stats_all(img1: wp.array(dtype=float), img2: wp.array(dtype=float), i: int, step: int):
    """Filtered x, x^2, y, y^2, x*y over all 11 taps."""
    s0 = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    s3 = float(0.0)
    s4 = float(0.0)
    for d in range(11):
        w = _W[d]
        a = img1[i + (d - RADIUS) * step]
        b = img2[i + (d - RADIUS) * step]
        s0 += a * w
        s1 += (a * a) * w
        s2 += b * w
        s3 += (b * b) * w
        s4 += (a * b) * w
    return s0, s1, s2, s3, s4


@wp.func
def _stats_some(img1: wp.array(dtype=float), img2: wp.array(dtype=float), i: int, step: int, taps: wp.vec2i):
    """Filtered x, x^2, y, y^2, x*y over the taps [taps[0], taps[1])."""
    s0 = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    s3 = float(0.0)
    s4 = float(0.0)
    for d in range(taps[0], taps[1]):
        w = _W[d]
        a = img1[i + (d - RADIUS) * step]
        b = img2[i + (d - RADIUS) * step]
        s0 += a * w
        s1 += (a * a) * w
        s2 += b * w
        s3 += (b * b) * w
        s4 += (a * b) * w
    return s0, s1, s2, s3, s4


@wp.func
def _filter5_all(r0: wp.array(dtype=float), r1: wp.array(dtype=float), r2: wp.array(dtype=float),
                 r3: wp.array(dtype=float), r4: wp.array(dtype=float), i: int, step: int):
    s0 = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    s3 = float(0.0)
    s4 = float(0.0)
    for d in range(11):
        w = _W[d]
        j = i + (d - RADIUS) * step
        s0 += r0[j] * w
        s1 += r1[j] * w
        s2 += r2[j] * w
        s3 += r3[j] * w
        s4 += r4[j] * w
    return s0, s1, s2, s3, s4


@wp.func
def _filter5_some(r0: wp.array(dtype=float), r1: wp.array(dtype=float), r2: wp.array(dtype=float),
                  r3: wp.array(dtype=float), r4: wp.array(dtype=float), i: int, step: int, taps: wp.vec2i):
    s0 = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    s3 = float(0.0)
    s4 = float(0.0)
    for d in range(taps[0], taps[1]):
        w = _W[d]
        j = i + (d - RADIUS) * step
        s0 += r0[j] * w
        s1 += r1[j] * w
        s2 += r2[j] * w
        s3 += r3[j] * w
        s4 += r4[j] * w
    return s0, s1, s2, s3, s4


@wp.func
def _filter3_all(p0: wp.array(dtype=float), p1: wp.array(dtype=float), p2: wp.array(dtype=float), i: int, step: int):
    s0 = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    for d in range(11):
        w = _W[d]
        j = i + (d - RADIUS) * step
        s0 += p0[j] * w
        s1 += p1[j] * w
        s2 += p2[j] * w
    return s0, s1, s2


@wp.func
def _filter3_some(p0: wp.array(dtype=float), p1: wp.array(dtype=float), p2: wp.array(dtype=float), i: int, step: int,
                  taps: wp.vec2i):
    s0 = float(0.0)
    s1 = float(0.0)
    s2 = float(0.0)
    for d in range(taps[0], taps[1]):
        w = _W[d]
        j = i + (d - RADIUS) * step
        s0 += p0[j] * w
        s1 += p1[j] * w
        s2 += p2[j] * w
    return s0, s1, s2


@wp.func
def _inner(pos: int, size: int) -> bool:
    """Whether the whole window centred at ``pos`` lies in [0, size)."""
    return pos >= RADIUS and pos < size - RADIUS


@wp.kernel
def ssim_rows_kernel(
    offset: int,
    width: int,
    img1: wp.array(dtype=float),  # [P * H * W]
    img2: wp.array(dtype=float),
    r0: wp.array(dtype=float),  # [P * H * W] each: x, x^2, y, y^2 and x*y filtered along rows
    r1: wp.array(dtype=float),
    r2: wp.array(dtype=float),
    r3: wp.array(dtype=float),
    r4: wp.array(dtype=float),
):
    i = wp.tid() + offset
    x = i % width
    if _inner(x, width):
        s0, s1, s2, s3, s4 = _stats_all(img1, img2, i, 1)
    else:
        s0, s1, s2, s3, s4 = _stats_some(img1, img2, i, 1, _tap_range(x, width))
    r0[i] = s0
    r1[i] = s1
    r2[i] = s2
    r3[i] = s3
    r4[i] = s4


@wp.kernel
def ssim_cols_kernel(
    offset: int,
    width: int,
    height: int,
    c1: float,
    c2: float,
    valid: int,  # 1: only pixels >= RADIUS from every edge are averaged (partials zero elsewhere)
    train: int,  # 1: write the partials
    r0: wp.array(dtype=float),  # [P * H * W] each, from ssim_rows_kernel
    r1: wp.array(dtype=float),
    r2: wp.array(dtype=float),
    r3: wp.array(dtype=float),
    r4: wp.array(dtype=float),
    ssim_map: wp.array(dtype=float),  # [P * H * W]
    p0: wp.array(dtype=float),  # [P * H * W] each: d map / d mu1, d map / d E[x^2], d map / d E[xy]
    p1: wp.array(dtype=float),
    p2: wp.array(dtype=float),
):
    i = wp.tid() + offset
    x = i % width
    y = (i // width) % height
    if _inner(y, height):
        m1, e11, m2, e22, e12 = _filter5_all(r0, r1, r2, r3, r4, i, width)
    else:
        m1, e11, m2, e22, e12 = _filter5_some(r0, r1, r2, r3, r4, i, width, _tap_range(y, height))
    mu1_sq = m1 * m1
    mu2_sq = m2 * m2
    # variances are >= 0 in exact arithmetic; float32 cancellation in flat regions can dip below
    sigma1_sq = wp.max(0.0, e11 - mu1_sq)
    sigma2_sq = wp.max(0.0, e22 - mu2_sq)
    sigma12 = e12 - m1 * m2
    A = mu1_sq + mu2_sq + c1
    B = sigma1_sq + sigma2_sq + c2
    C = 2.0 * m1 * m2 + c1
    D = 2.0 * sigma12 + c2
    inv_a = 1.0 / A
    inv_b = 1.0 / B
    val = C * D * (inv_a * inv_b)  # SSIM = C D / (A B)
    # |SSIM| <= 1 in exact arithmetic; a rounded value outside is clamped, with no gradient there
    clamped = val < -1.0 or val > 1.0
    ssim_map[i] = wp.clamp(val, -1.0, 1.0)
    if train == 1:
        inside = True
        if valid == 1:
            inside = _inner(x, width) and _inner(y, height)
        g_mu = float(0.0)
        g_e11 = float(0.0)
        g_e12 = float(0.0)
        if inside and not clamped:
            # d SSIM / d (mu1, E[x^2], E[xy]), where sigma1_sq = E[x^2] - mu1^2 and
            # sigma12 = E[xy] - mu1 mu2 depend on mu1 too:
            #   2 mu2 (D - C) / (A B) - 2 mu1 SSIM / A + 2 mu1 SSIM / B,  -SSIM / B,  2 C / (A B)
            g_mu = 2.0 * (m2 * (D - C) * (inv_a * inv_b) + m1 * val * (inv_b - inv_a))
            g_e11 = -val * inv_b
            g_e12 = 2.0 * C * (inv_a * inv_b)
        p0[i] = g_mu
        p1[i] = g_e11
        p2[i] = g_e12


@wp.kernel
def ssim_grad_rows_kernel(
    offset: int,
    width: int,
    p0: wp.array(dtype=float),  # [P * H * W] each, from ssim_cols_kernel
    p1: wp.array(dtype=float),
    p2: wp.array(dtype=float),
    q0: wp.array(dtype=float),  # [P * H * W] each: p0, p1, p2 filtered along rows
    q1: wp.array(dtype=float),
    q2: wp.array(dtype=float),
):
    i = wp.tid() + offset
    x = i % width
    if _inner(x, width):
        s0, s1, s2 = _filter3_all(p0, p1, p2, i, 1)
    else:
        s0, s1, s2 = _filter3_some(p0, p1, p2, i, 1, _tap_range(x, width))
    q0[i] = s0
    q1[i] = s1
    q2[i] = s2


@wp.kernel
def ssim_grad_cols_kernel(
    offset: int,
    width: int,
    height: int,
    q0: wp.array(dtype=float),  # [P * H * W] each, from ssim_grad_rows_kernel
    q1: wp.array(dtype=float),
    q2: wp.array(dtype=float),
    img1: wp.array(dtype=float),
    img2: wp.array(dtype=float),
    scale: wp.array(dtype=float),  # [1]: d loss / d map on the averaged pixels (upstream / their count)
    grad: wp.array(dtype=float),  # [P * H * W]: d loss / d img1
):
    i = wp.tid() + offset
    y = (i // width) % height
    if _inner(y, height):
        s0, s1, s2 = _filter3_all(q0, q1, q2, i, width)
    else:
        s0, s1, s2 = _filter3_some(q0, q1, q2, i, width, _tap_range(y, height))
    # mu1 = w * x, E[x^2] = w * x^2, E[xy] = w * (x y): the adjoint of each filter is the filter
    grad[i] = scale[0] * (s0 + 2.0 * img1[i] * s1 + img2[i] * s2)
