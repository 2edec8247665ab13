"""Warp kernels of the fused SSIM (``splatkit.losses.fused_ssim``): an 11x11 Gaussian window
(sigma 1.5) applied as two separable passes with zero padding, forward and backward.

Images are flat float32 planes (``B * C`` planes of ``H * W`` pixels, row-major), one thread per
pixel; ``offset`` is the first pixel of a launch (CPU launches are split over threads). The
per-pixel statistics are stored together (a ``vec5`` or ``vec3`` per pixel): a column pass then
reads 11 streams instead of 55 (twice as fast on the CPU). Warp's byte offsets are int32
products, so the host keeps a launch under 2**26 pixels (it splits larger batches by planes).

Forward: :func:`ssim_rows_kernel` filters the rows of x, x^2, y, y^2 and x*y;
:func:`ssim_cols_kernel` filters their columns into the local means, variances and covariance,
then writes the SSIM map and the map's partial derivatives with respect to the local statistics
of ``img1`` (mu1, E[x^2], E[xy]) that the backward needs.

Backward of the mean SSIM: the partials (zero outside the averaged region) are filtered by the
same window again (it is symmetric, so it is its own adjoint): :func:`ssim_grad_rows_kernel`, then
:func:`ssim_grad_cols_kernel`, which applies the chain rule through mu1 = w * x, E[x^2] = w * x^2
and E[xy] = w * (x y) and scales by d loss / d map (the upstream gradient over the pixel count).
"""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False})

RADIUS = 5  # the window is 2 * RADIUS + 1 = 11 taps
C1 = 0.01**2
C2 = 0.03**2

_vec11 = wp.types.vector(length=11, dtype=wp.float32)
vec5 = wp.types.vector(length=5, dtype=wp.float32)  # x, x^2, y, y^2, x*y (filtered)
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
def _inner(pos: int, size: int) -> bool:
    """Whether the whole window centred at ``pos`` lies in [0, size)."""
    return pos >= RADIUS and pos < size - RADIUS


@wp.func
def _products(a: float, b: float) -> vec5:
    return vec5(a, a * a, b, b * b, a * b)


@wp.func
def _stats_all(img1: wp.array(dtype=float), img2: wp.array(dtype=float), i: int, step: int) -> vec5:
    """x, x^2, y, y^2, x*y filtered over all 11 taps."""
    s = vec5()
    for d in range(11):
        j = i + (d - RADIUS) * step
        s += _products(img1[j], img2[j]) * _W[d]
    return s


@wp.func
def _stats_some(img1: wp.array(dtype=float), img2: wp.array(dtype=float), i: int, step: int, taps: wp.vec2i) -> vec5:
    """x, x^2, y, y^2, x*y filtered over the taps [taps[0], taps[1])."""
    s = vec5()
    for d in range(taps[0], taps[1]):
        j = i + (d - RADIUS) * step
        s += _products(img1[j], img2[j]) * _W[d]
    return s


@wp.func
def _filter_all(r: wp.array(dtype=Any), i: int, step: int):
    """``r`` (vectors) filtered over all 11 taps."""
    s = r[i] * 0.0
    for d in range(11):
        s += r[i + (d - RADIUS) * step] * _W[d]
    return s


@wp.func
def _filter_some(r: wp.array(dtype=Any), i: int, step: int, taps: wp.vec2i):
    """``r`` (vectors) filtered over the taps [taps[0], taps[1])."""
    s = r[i] * 0.0
    for d in range(taps[0], taps[1]):
        s += r[i + (d - RADIUS) * step] * _W[d]
    return s


@wp.kernel
def ssim_rows_kernel(
    offset: int,
    width: int,
    img1: wp.array(dtype=float),  # [P * H * W]
    img2: wp.array(dtype=float),
    rows: wp.array(dtype=vec5),  # [P * H * W]: x, x^2, y, y^2 and x*y filtered along rows
):
    i = wp.tid() + offset
    x = i % width
    if _inner(x, width):
        rows[i] = _stats_all(img1, img2, i, 1)
    else:
        rows[i] = _stats_some(img1, img2, i, 1, _tap_range(x, width))


@wp.kernel
def ssim_cols_kernel(
    offset: int,
    width: int,
    height: int,
    c1: float,
    c2: float,
    valid: int,  # 1: only pixels >= RADIUS from every edge are averaged (partials zero elsewhere)
    train: int,  # 1: write the partials
    rows: wp.array(dtype=vec5),  # [P * H * W] from ssim_rows_kernel
    ssim_map: wp.array(dtype=float),  # [P * H * W]
    partials: wp.array(dtype=wp.vec3),  # [P * H * W]: d map / d mu1, d map / d E[x^2], d map / d E[xy]
):
    i = wp.tid() + offset
    x = i % width
    y = (i // width) % height
    s = vec5()
    if _inner(y, height):
        s = _filter_all(rows, i, width)
    else:
        s = _filter_some(rows, i, width, _tap_range(y, height))
    m1 = s[0]
    m2 = s[2]
    mu1_sq = m1 * m1
    mu2_sq = m2 * m2
    # variances are >= 0 in exact arithmetic; float32 cancellation in flat regions can dip below
    sigma1_sq = wp.max(0.0, s[1] - mu1_sq)
    sigma2_sq = wp.max(0.0, s[3] - mu2_sq)
    sigma12 = s[4] - m1 * m2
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
        g = wp.vec3()
        if inside and not clamped:
            # d SSIM / d (mu1, E[x^2], E[xy]), where sigma1_sq = E[x^2] - mu1^2 and
            # sigma12 = E[xy] - mu1 mu2 depend on mu1 too:
            #   2 mu2 (D - C) / (A B) - 2 mu1 SSIM / A + 2 mu1 SSIM / B,  -SSIM / B,  2 C / (A B)
            g = wp.vec3(2.0 * (m2 * (D - C) * (inv_a * inv_b) + m1 * val * (inv_b - inv_a)),
                        -val * inv_b, 2.0 * C * (inv_a * inv_b))
        partials[i] = g


@wp.kernel
def ssim_grad_rows_kernel(
    offset: int,
    width: int,
    partials: wp.array(dtype=wp.vec3),  # [P * H * W] from ssim_cols_kernel
    rows: wp.array(dtype=wp.vec3),  # [P * H * W]: the partials filtered along rows
):
    i = wp.tid() + offset
    x = i % width
    if _inner(x, width):
        rows[i] = _filter_all(partials, i, 1)
    else:
        rows[i] = _filter_some(partials, i, 1, _tap_range(x, width))


@wp.kernel
def ssim_grad_cols_kernel(
    offset: int,
    width: int,
    height: int,
    rows: wp.array(dtype=wp.vec3),  # [P * H * W] from ssim_grad_rows_kernel
    img1: wp.array(dtype=float),
    img2: wp.array(dtype=float),
    scale: wp.array(dtype=float),  # [1]: d loss / d map on the averaged pixels (upstream / their count)
    grad: wp.array(dtype=float),  # [P * H * W]: d loss / d img1
):
    i = wp.tid() + offset
    y = (i // width) % height
    s = wp.vec3()
    if _inner(y, height):
        s = _filter_all(rows, i, width)
    else:
        s = _filter_some(rows, i, width, _tap_range(y, height))
    # mu1 = w * x, E[x^2] = w * x^2, E[xy] = w * (x y): the adjoint of each filter is the filter
    grad[i] = scale[0] * (s[0] + 2.0 * img1[i] * s[1] + img2[i] * s[2])
