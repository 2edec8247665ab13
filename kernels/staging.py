"""Warp-private staging of a batch of compositing entries in shared memory.

Each lane writes the entry it loaded, then every lane reads entry s of the batch with two 16-byte
broadcast loads, instead of 7 shuffles that every lane, finished or not, has to join. Chunks of at
most 3 channels also stage the entry's colour and colour row in a third 16 bytes, so the loop reads
no global memory per contributor. On the CPU (a one-lane "warp") staging is skipped and a read
returns the lane's own entry.
"""

import functools

import warp as wp

vec8 = wp.types.vector(length=8, dtype=wp.float32)
SLOT = 3  # float4s per staged entry
SLAB_BYTES_PER_WARP = 32 * SLOT * 16
# Static shared memory is limited to 48 KiB per block and Warp takes some of it (2 KiB on sm_90):
# blocks of more than 21 warps composite with shuffles instead.
MAX_SLAB_BYTES = 32 * 1024


@functools.cache
def entry_slab(warps: int):
    """``slab_base()``: address (uint64) of this warp's 32-entry staging area in shared memory,
    for blocks of ``warps`` warps (0 on the CPU)."""

    snippet = f"""
#if defined(__CUDA_ARCH__)
    __shared__ float4 slab[{warps} * 32 * {SLOT}];
    return (uint64_t)(slab + (threadIdx.x >> 5) * 32 * {SLOT});
#else
    return 0;
#endif
"""

    @wp.func_native(snippet)
    def slab_base() -> wp.uint64: ...

    return slab_base


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    float4* p = reinterpret_cast<float4*>(slab) + (threadIdx.x & 31) * 3;
    __syncwarp();  // every lane has read the previous batch
    if (valid) {
        p[0] = make_float4(xy[0], xy[1], op, z);
        p[1] = make_float4(co[0], co[1], co[2], __int_as_float(g));
        if (with_color) p[2] = make_float4(color[0], color[1], color[2], __int_as_float(row));
    }
    __syncwarp();
#endif
""")
def stage_entry(slab: wp.uint64, valid: int, g: int, xy: wp.vec2, co: wp.vec3, op: float, z: float,
                with_color: int, color: wp.vec3, row: int):
    """Writes this lane's entry (and with_color its colour and colour row) to its slot of the
    warp's slab; every lane of the warp must call it."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    const float4* p = reinterpret_cast<const float4*>(slab) + s * 3;
    const float4 a = p[0];
    const float4 b = p[1];
    wp::vec_t<8, float> r;
    r.c[0] = a.x; r.c[1] = a.y; r.c[2] = a.z; r.c[3] = a.w;
    r.c[4] = b.x; r.c[5] = b.y; r.c[6] = b.z; r.c[7] = 0.0f;
    return r;
#else
    return own;
#endif
""")
def fetch_geometry(slab: wp.uint64, s: int, own: vec8) -> vec8:
    """(x, y, opacity, depth, conic a, b, c, 0) of slot s (CUDA) or ``own`` (CPU)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __float_as_int(reinterpret_cast<const float4*>(slab)[s * 3 + 1].w);
#else
    return own;
#endif
""")
def fetch_id(slab: wp.uint64, s: int, own: int) -> int:
    """The Gaussian index of slot s (CUDA) or ``own`` (CPU)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    const float4 c = reinterpret_cast<const float4*>(slab)[s * 3 + 2];
    return wp::vec3(c.x, c.y, c.z);
#else
    return own;
#endif
""")
def fetch_color(slab: wp.uint64, s: int, own: wp.vec3) -> wp.vec3:
    """The staged colour (up to 3 channels, zero-padded) of slot s (CUDA) or ``own`` (CPU)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return __float_as_int(reinterpret_cast<const float4*>(slab)[s * 3 + 2].w);
#else
    return own;
#endif
""")
def fetch_row(slab: wp.uint64, s: int, own: int) -> int:
    """The staged colour row of slot s (CUDA) or ``own`` (CPU)."""
    ...


@wp.func
def pack_geometry(xy: wp.vec2, co: wp.vec3, op: float, z: float) -> vec8:
    return vec8(xy[0], xy[1], op, z, co[0], co[1], co[2], 0.0)


@wp.func
def no_entry():
    """The lane-loaded entry before the first batch (never read: lanes past the list's end keep it)."""
    return int(0), wp.vec2(), wp.vec3(), float(0.0)


