"""Kernels of the densification strategies (``splatkit.strategy``): the MCMC relocation of
"3D Gaussian Splatting as Markov Chain Monte Carlo" (Kheradmand et al. 2024, eq. 9) and the MCMC
position noise. Semantics follow gsplat 1.5.3 (``RelocationCUDA.cu``, ``strategy/ops.py``).
"""

import warp as wp

from .projection import covar_from_quat_scale

wp.set_module_options({"enable_backward": False})


@wp.kernel
def relocation_kernel(
    offset: int,  # first Gaussian of this launch
    opacities: wp.array(dtype=float),  # [N] in [0, 1]
    scales: wp.array(dtype=wp.vec3),  # [N] standard deviations
    ratios: wp.array(dtype=wp.int32),  # [N] copies each Gaussian is split into, >= 1
    new_opacities: wp.array(dtype=float),  # [N]
    new_scales: wp.array(dtype=wp.vec3),  # [N]
):
    """n copies of opacity o' = 1 - (1 - o)^(1/n) and scale s' = s * o / D, where (eq. 9)
    D = sum_{i=1..n} sum_{k=0..i-1} C(i-1, k) (-1)^k o'^(k+1) / sqrt(k + 1)
      = sum_{j=1..n} C(n, j) (-1)^(j-1) o'^j / sqrt(j)      (sum over i of C(i-1, j-1) is C(n, j)).

    D alternates with terms up to ~1e5 for n near 50 and o near 1, so it is summed in float64 with
    C(n, j) built exactly (C(n, j) (n - j) < 2**53 for n <= 55); gsplat's float32 table rounds
    C(n, j) above 2**24, which costs up to 1e-4 of D there and all of it at o = 1."""
    g = wp.tid() + offset
    n = int(ratios[g])
    o = wp.float64(opacities[g])
    one = wp.float64(1.0)
    x = one - wp.pow(one - o, one / wp.float64(n))
    denom = wp.float64(0.0)
    c = one  # C(n, j)
    xj = one  # o'^j
    sign = one
    for j in range(1, n + 1):
        c = c * wp.float64(n - j + 1) / wp.float64(j)
        xj = xj * x
        denom += sign * c * xj / wp.sqrt(wp.float64(j))
        sign = -sign
    # o -> 0 gives o' -> o / n and D -> n o' -> o: the scale is kept (its limit), not 0 / 0
    coeff = one
    if denom != wp.float64(0.0):
        coeff = o / denom
    new_opacities[g] = float(x)
    new_scales[g] = scales[g] * float(coeff)


@wp.func
def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + wp.exp(-x))


@wp.kernel
def position_noise_kernel(
    offset: int,
    quats: wp.array(dtype=wp.vec4),  # [N] wxyz, any norm
    log_scales: wp.array(dtype=wp.vec3),  # [N] log standard deviations
    opacity_logits: wp.array(dtype=float),  # [N]
    noise: wp.array(dtype=wp.vec3),  # [N] standard normal draws
    scaler: float,
    delta: wp.array(dtype=wp.vec3),  # [N] out: the step added to the means
):
    """delta = Sigma (z * w * scaler), Sigma = R S S^T R^T, w = sigmoid(100 (1 - o - 0.995)):
    only nearly transparent Gaussians (o below about 0.005) move by much."""
    g = wp.tid() + offset
    o = _sigmoid(opacity_logits[g])
    s = log_scales[g]
    cov = covar_from_quat_scale(quats[g], wp.vec3(wp.exp(s[0]), wp.exp(s[1]), wp.exp(s[2])))
    w = 1.0 / (1.0 + wp.exp(-100.0 * ((1.0 - o) - 0.995)))
    delta[g] = cov * (noise[g] * w * scaler)
