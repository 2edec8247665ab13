"""Kernels of ``splatkit.optimizers``: the selective Adam step of gsplat 1.5.3 (``AdamCUDA.cu``)."""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def selective_adam_kernel(
    param: wp.array(dtype=float),  # [N * D], updated in place
    grad: wp.array(dtype=float),  # [N * D]
    exp_avg: wp.array(dtype=float),  # [N * D], updated in place
    exp_avg_sq: wp.array(dtype=float),  # [N * D], updated in place
    valid: wp.array(dtype=wp.uint8),  # [N], read when use_valid
    use_valid: int,
    d: int,  # values per row
    lr: float,
    b1: float,
    b2: float,
    eps: float,
):
    """One Adam step of the rows marked valid, the others left as they are (parameter and both
    moments). As gsplat's: no bias correction, no weight decay."""
    i = wp.tid()
    if use_valid == 1:
        if valid[i / d] == wp.uint8(0):
            return
    g = grad[i]
    m = b1 * exp_avg[i] + (1.0 - b1) * g
    v = b2 * exp_avg_sq[i] + (1.0 - b2) * g * g
    param[i] = param[i] + (-lr * m / (wp.sqrt(v) + eps))
    exp_avg[i] = m
    exp_avg_sq[i] = v
