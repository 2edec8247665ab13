"""The one host read of a rasterization: two scan totals and a finiteness flag per input.

One launch writes them all into one int64 buffer, read back with one copy. Torch's way (a fused
norm over the inputs, then a stack and a cat with the totals) cost about 80 us of host time per
call on the H100 host, on the critical path of a forward at few channels.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

N_INPUTS = 9  # means, quats, scales, covars, opacities, colors, viewmats, Ks, backgrounds


@wp.func
def flag_if_bad(a: wp.array(dtype=float), n: int, first: int, step: int, count: int,
                out: wp.array(dtype=wp.int64), slot: int):
    """Sets out[slot] to 1 if a[first + j * step] is NaN or infinite for some j < count (indices
    past n are skipped); any thread may write the same 1, so the race is harmless."""
    if first >= n:  # (m below would be <= 0 anyway: this only saves the work)
        return
    m = wp.min(count, (n - 1 - first) // step + 1)
    # x * 0 is 0 for a finite x and NaN otherwise: one branch-free sum instead of a test per
    # element (the module is compiled without fast math, which may fold it away)
    acc = float(0.0)
    for j in range(m):
        acc += a[first + j * step] * 0.0
    if acc != acc:
        out[slot] = wp.int64(1)


@wp.func
def last_of(scan: wp.array(dtype=wp.int32), n: int) -> wp.int64:
    if n > 0:
        return wp.int64(scan[n - 1])
    return wp.int64(0)


@wp.kernel
def host_stats_kernel(
    scan0: wp.array(dtype=wp.int32),
    n0: int,
    exact0: wp.array(dtype=wp.int64),
    use_exact0: int,
    scan1: wp.array(dtype=wp.int32),
    n1: int,
    a0: wp.array(dtype=float),
    m0: int,
    a1: wp.array(dtype=float),
    m1: int,
    a2: wp.array(dtype=float),
    m2: int,
    a3: wp.array(dtype=float),
    m3: int,
    a4: wp.array(dtype=float),
    m4: int,
    a5: wp.array(dtype=float),
    m5: int,
    a6: wp.array(dtype=float),
    m6: int,
    a7: wp.array(dtype=float),
    m7: int,
    a8: wp.array(dtype=float),
    m8: int,
    per_thread: int,
    thread_step: int,
    elem_step: int,
    offset: int,
    out: wp.array(dtype=wp.int64),
):
    """out (zeroed, int64 [2 + N_INPUTS]): [0] the last value of scan0 (or exact0[0] where the
    int32 scan could overflow), [1] the last value of scan1, [2 + k] 1 where a_k holds a NaN or
    an infinity. Thread t checks the elements t * thread_step + j * elem_step, j < per_thread:
    on CUDA neighbouring threads read neighbouring elements (thread_step 1), on the CPU a thread
    walks a contiguous run (elem_step 1), which costs far less than one thread per element."""
    t = wp.tid() + offset
    i = t * thread_step
    if t == 0:
        if use_exact0 != 0:
            out[0] = exact0[0]
        else:
            out[0] = last_of(scan0, n0)
        out[1] = last_of(scan1, n1)
    flag_if_bad(a0, m0, i, elem_step, per_thread, out, 2)
    flag_if_bad(a1, m1, i, elem_step, per_thread, out, 3)
    flag_if_bad(a2, m2, i, elem_step, per_thread, out, 4)
    flag_if_bad(a3, m3, i, elem_step, per_thread, out, 5)
    flag_if_bad(a4, m4, i, elem_step, per_thread, out, 6)
    flag_if_bad(a5, m5, i, elem_step, per_thread, out, 7)
    flag_if_bad(a6, m6, i, elem_step, per_thread, out, 8)
    flag_if_bad(a7, m7, i, elem_step, per_thread, out, 9)
    flag_if_bad(a8, m8, i, elem_step, per_thread, out, 10)
