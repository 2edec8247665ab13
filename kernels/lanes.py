"""Warp-wide CUDA intrinsics for the lane-batched compositing loops: lane ids, votes, bit
tricks on vote masks, shuffles and warp-wide sums. On the CPU (Warp's CPU device runs a "warp" as
one thread) each is the identity of its one lane.
"""

import functools

import warp as wp


@functools.cache
def chunk_vector(CH: int):
    """The float32 vector type of one channel chunk."""
    return wp.types.vector(length=CH, dtype=wp.float32)


def _butterfly(ctype: str, combine: str) -> str:
    """CUDA body of a warp-wide reduction of ``x`` (every lane gets the result): ``combine`` joins
    this lane's ``v`` with its partner's ``p`` at each butterfly step. The identity on the CPU."""
    return f"""
#if defined(__CUDA_ARCH__)
    {ctype} v = x;
    for (int o = 16; o > 0; o >>= 1) {{ const {ctype} p = __shfl_xor_sync(0xffffffff, v, o); v = {combine}; }}
    return v;
#else
    return x;
#endif
"""


# Warp-level (32-lane) helpers for the backward pass. On CUDA they reduce across the lanes of a
# warp so that one lane issues the atomics for all 32 pixels (as gsplat does); on the CPU a
# "warp" is a single thread and they are the identity.
@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return (int)(threadIdx.x & 31);
#else
    return 0;
#endif
""")
def lane_id() -> int: ...


@wp.func_native(_butterfly("float", "v + p"))
def warp_sum(x: float) -> float: ...


@wp.func_native(_butterfly("int", "max(v, p)"))
def warp_max(x: int) -> int: ...


@wp.func_native(_butterfly("float", "fminf(v, p)"))
def warp_min_f(x: float) -> float: ...


@wp.func_native(_butterfly("float", "fmaxf(v, p)"))
def warp_max_f(x: float) -> float: ...


# A warp's vote as a bit mask (lane l's vote in bit l; on the CPU one lane, bit 0), and the
# bit walk over it: lowest set bit, then the mask without it.
@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return (int)__ballot_sync(0xffffffff, x != 0);
#else
    return x != 0 ? 1 : 0;
#endif
""")
def warp_ballot(x: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __ffs(m) - 1;
#else
    return __builtin_ctz((unsigned)m);
#endif
""")
def lowest_bit(m: int) -> int: ...


@wp.func_native("""
    return (int)((unsigned)m & ((unsigned)m - 1u));
""")
def clear_lowest(m: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __popc(m);
#else
    return __builtin_popcount((unsigned)m);
#endif
""")
def bit_count(m: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __any_sync(0xffffffff, x != 0) ? 1 : 0;
#else
    return x != 0 ? 1 : 0;
#endif
""")
def warp_any(x: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __all_sync(0xffffffff, x != 0) ? 1 : 0;
#else
    return x != 0 ? 1 : 0;
#endif
""")
def warp_all(x: int) -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return 32;
#else
    return 1;
#endif
""")
def warp_width() -> int: ...


# Broadcast lane ``src``'s value to the whole warp (the identity on the CPU, where src is 0).
@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __shfl_sync(0xffffffff, x, src);
#else
    return x;
#endif
""")
def shfl_f(x: float, src: int) -> float: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __shfl_sync(0xffffffff, x, src);
#else
    return x;
#endif
""")
def shfl_i(x: int, src: int) -> int: ...


@wp.func
def shfl_vec2(v: wp.vec2, src: int) -> wp.vec2:
    return wp.vec2(shfl_f(v[0], src), shfl_f(v[1], src))


@wp.func
def shfl_vec3(v: wp.vec3, src: int) -> wp.vec3:
    return wp.vec3(shfl_f(v[0], src), shfl_f(v[1], src), shfl_f(v[2], src))


@wp.func
def warp_box(px: float, py: float):
    """(x0, x1, y0, y1): the box of the pixel centres of the warp's lanes (every lane must call)."""
    return warp_min_f(px), warp_max_f(px), warp_min_f(py), warp_max_f(py)


@wp.func
def shfl_entry(g: int, xy: wp.vec2, co: wp.vec3, op: float, src: int):
    """Lane ``src``'s loaded intersection, broadcast to the warp."""
    return shfl_i(g, src), shfl_vec2(xy, src), shfl_vec3(co, src), shfl_f(op, src)


# Warp-wide sums by "transposition" (recursive halving): at each butterfly step every lane keeps
# half of its values and swaps the other half with its partner, so that P values are summed over
# 32 lanes with P - 1 + log2(32 / P) shuffles (31 for P = 32) instead of 5 P, and lane l ends up
# holding the total of value l >> (5 - log2 P). The totals then go out as one atomic instruction
# per warp, which for a colour chunk is a single coalesced write.
def _halving(P: int, values: list[str]) -> str:
    """Straight-line CUDA for the halving sums of ``values`` (P expressions, P a power of two
    <= 32), generated here so that every value stays in a named register."""
    lines = ["const int lane = threadIdx.x & 31;"]
    lines += [f"float a{i} = {v};" for i, v in enumerate(values)]
    L, o = P, 16
    while o > 0:
        if L > 1:
            h = L // 2
            lines.append(f"{{ const bool up = (lane & {o}) != 0;")
            for i in range(h):
                lines.append(
                    f"  {{ const float s = up ? a{i} : a{i + h}; const float k = up ? a{i + h} : a{i};"
                    f" a{i} = k + __shfl_xor_sync(0xffffffffu, s, {o}); }}"
                )
            lines.append("}")
            L = h
        else:
            lines.append(f"a0 += __shfl_xor_sync(0xffffffffu, a0, {o});")
        o //= 2
    shift = 5 - (P.bit_length() - 1)
    lines.append(f"const int slot = lane >> {shift};")
    lines.append(f"const bool writer = (lane & {(1 << shift) - 1}) == 0;")
    return "\n".join(lines)


@functools.cache
def channel_adder(CH: int):
    """``add_channels(fac, v, dst, base, n)``: dst[base + c] += sum over the warp of fac * v[c],
    for c < n (n <= CH). Every lane of the warp must call it (on the CPU a warp is one thread)."""
    vec_t = chunk_vector(CH)
    P = min(32, 1 << (CH - 1).bit_length())
    blocks = "\n".join(
        "{" + _halving(P, [f"fac * v[{b0 + i}]" if b0 + i < CH else "0.0f" for i in range(P)])
        + f"\nif (writer && {b0} + slot < n) atomicAdd(wp::address(dst, base + {b0} + slot), a0);\n}}"
        for b0 in range(0, CH, 32)
    )
    snippet = f"""
#if defined(__CUDA_ARCH__)
{blocks}
#else
    for (int c = 0; c < n; ++c) *wp::address(dst, base + c) += fac * v[c];
#endif
"""

    @wp.func_native(snippet)
    def add_channels(fac: float, v: vec_t, dst: wp.array(dtype=float), base: int, n: int): ...

    return add_channels


_GEOM = f"""
#if defined(__CUDA_ARCH__)
{_halving(8, ["v_xy[0]", "v_xy[1]", "v_conic[0]", "v_conic[1]", "v_conic[2]", "v_op", "v_z", "0.0f"])}
    float* dst = nullptr;
    if (slot < 2) dst = reinterpret_cast<float*>(wp::address(v_means2d, g)) + slot;
    else if (slot < 5) dst = reinterpret_cast<float*>(wp::address(v_conics, g)) + (slot - 2);
    else if (slot == 5) dst = wp::address(v_opacities, g);
    else if (slot == 6 && with_z) dst = wp::address(v_depths, g);
    if (writer && dst) atomicAdd(dst, a0);
#else
    auto* m = wp::address(v_means2d, g);
    *m = wp::add(*m, v_xy);
    auto* q = wp::address(v_conics, g);
    *q = wp::add(*q, v_conic);
    *wp::address(v_opacities, g) += v_op;
    if (with_z) *wp::address(v_depths, g) += v_z;
#endif
"""


@wp.func_native(_GEOM)
def add_geometry(
    g: int,
    v_xy: wp.vec2,
    v_conic: wp.vec3,
    v_op: float,
    v_z: float,
    with_z: int,
    v_means2d: wp.array(dtype=wp.vec2),
    v_conics: wp.array(dtype=wp.vec3),
    v_opacities: wp.array(dtype=float),
    v_depths: wp.array(dtype=float),
):
    """Adds the warp's sums of one Gaussian's 2D-mean, conic, opacity and (with_z) depth
    gradients to entry g; every lane of the warp must call it."""
    ...
