"""Glue between torch tensors and Warp launches: devices, streams, zero-copy views, CPU threads."""

from __future__ import annotations

import contextlib
import ctypes
import functools
import math
import os
import struct
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator, NamedTuple, Optional

import torch
import warp as wp

try:  # wp.launch takes this ctypes descriptor verbatim; it is not public API (see lean_launch_ok)
    from warp._src.types import array_t, is_array
except ImportError:  # pragma: no cover - other Warp layouts
    array_t = None

    def is_array(t: Any) -> bool:
        return isinstance(t, wp.array)

#: Warp releases (major, minor), inclusive, whose private launch and sort entry points the lean
#: CUDA path was tested with (pyproject.toml declares the same range). Another Warp runs every
#: launch through ``wp.launch`` (correct, more host time per call), with a warning.
TESTED_WARP = ((1, 19), (1, 19))

_EMPTY: dict[tuple, torch.Tensor] = {}  # (dtype, device, ndim) -> placeholder

# Warp starts on first use, not at import, and splatkit leaves Warp's settings as the host
# application has them: its own init and first module loads run with Warp's INFO lines (the banner,
# one line per module load) off for their duration only.
_LOCK = threading.RLock()
_READY = False
# what Warp's native init prints on a machine without an NVIDIA driver, where it is only noise
_NO_DRIVER = b"Warp CUDA warning: Could not find or load the NVIDIA CUDA driver"


@contextlib.contextmanager
def _stderr_without(noise: bytes) -> Iterator[None]:
    """Runs the block with file descriptor 2 captured, then writes back all but lines holding ``noise``
    (native code writes to the descriptor, past ``sys.stderr``)."""
    import sys
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            kept = [line for line in tmp.read().splitlines(keepends=True) if noise not in line]
            if kept:
                os.write(2, b"".join(kept))


def init() -> None:
    """Initialises Warp once (every splatkit entry point calls it before its first Warp call)."""
    global _READY
    if _READY:
        return
    with _LOCK:
        if not _READY:
            cpu_only = not torch.cuda.is_available()
            with _stderr_without(_NO_DRIVER) if cpu_only else contextlib.nullcontext(), quiet():
                wp.init()
            _READY = True


_QUIET = [0, 0]  # [blocks inside quiet() now, the log level to restore when the last one ends]


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """Warp's INFO lines (module loads, the init banner) off inside the block, restored after the
    last block that is open (in any thread) ends. No lock is held inside the block."""
    with _LOCK:
        if _QUIET[0] == 0:
            _QUIET[1] = wp.config.log_level
            wp.config.log_level = max(_QUIET[1], wp.LOG_WARNING)
        _QUIET[0] += 1
    try:
        yield
    finally:
        with _LOCK:
            _QUIET[0] -= 1
            if _QUIET[0] == 0:
                wp.config.log_level = _QUIET[1]


def load_module(module: Any, device: Any) -> None:
    """Loads (compiles or reads from the kernel cache) a Warp module on ``device``, quietly."""
    with quiet():
        wp.load_module(module, device=device)


_DEVICES: dict[torch.device, Any] = {}


def device_of(t: torch.Tensor) -> wp.context.Device:
    """The Warp device for a torch tensor's device (``cpu`` or ``cuda:i``)."""
    d = _DEVICES.get(t.device)
    if d is None:
        init()
        d = _DEVICES[t.device] = wp.device_from_torch(t.device)
    return d


_STREAMS: dict[tuple[int, int], Any] = {}
# torch's raw current-stream handle (CUDA builds of torch), without building a torch.cuda.Stream
_raw_stream = getattr(torch._C, "_cuda_getCurrentRawStream", None)


def _torch_stream(t: torch.Tensor) -> Any:
    """Warp's handle on torch's current stream of ``t``'s device, cached by stream handle."""
    index = t.device.index if t.device.index is not None else torch.cuda.current_device()
    if _raw_stream is not None:
        key = (index, _raw_stream(index))
        s = _STREAMS.get(key)
        if s is not None:
            return s
    ts = torch.cuda.current_stream(index)
    key = (index, ts.cuda_stream)
    s = _STREAMS.get(key)
    if s is None:
        s = _STREAMS[key] = wp.stream_from_torch(ts)
    return s


_SCOPE = threading.local()  # the stream of this thread's enclosing launch_scope


@contextlib.contextmanager
def launch_scope(t: torch.Tensor) -> Iterator[Any]:
    """Yields the Warp device and, on CUDA, runs Warp on torch's current stream.

    Everything splatkit launches goes on torch's stream, so entering needs no wait on Warp's own
    stream (``sync_enter=False`` saves an event record and wait per call). A scope nested in one
    on the same stream (``rasterization`` opens one around all of its ops) costs nothing more.
    """
    dev = device_of(t)
    if not dev.is_cuda:
        yield dev
        return
    stream = _torch_stream(t)
    outer = getattr(_SCOPE, "stream", None)
    if outer is stream:
        yield dev
        return
    _SCOPE.stream = stream
    try:
        with wp.ScopedStream(stream, sync_enter=False):
            yield dev
    finally:
        _SCOPE.stream = outer


if array_t is not None:

    class _ArrayArg(array_t):
        """A kernel-argument descriptor of a tensor; keeps the tensor alive while it is referenced."""

        owner: Any = None

        def __init__(self, data: int, shape: tuple, strides: tuple) -> None:  # lean: no grad, no flags
            self.data = data
            self.ndim = len(shape)
            for i, (n, st) in enumerate(zip(shape, strides)):
                self.shape[i] = n
                self.strides[i] = st


_TORCH_DTYPE = {wp.float32: torch.float32, wp.int32: torch.int32, wp.int64: torch.int64, wp.float64: torch.float64,
                wp.uint32: torch.uint32, wp.uint64: torch.uint64, wp.uint8: torch.uint8, wp.int8: torch.int8}


class _ArraySpec(NamedTuple):
    """What a kernel's array parameter takes: dimensions, the trailing tensor dims one element
    consumes (a vec3 takes (3,)), their product, the torch dtype and the element size in bytes."""

    ndim: int
    inner: tuple
    n_inner: int
    dtype: torch.dtype | None
    elem: int


@functools.cache
def _spec(dtype: Any, ndim: int | None) -> _ArraySpec:
    inner = tuple(getattr(dtype, "_shape_", ())) if dtype is not None else ()
    scalar = getattr(dtype, "_wp_scalar_type_", dtype)
    tdt = _TORCH_DTYPE.get(scalar) if dtype is not None else None
    item = torch.empty((), dtype=tdt).element_size() if tdt is not None else 0
    return _ArraySpec(ndim or 0, inner, math.prod(inner), tdt, item * math.prod(inner))


def _layout(t: torch.Tensor, spec: _ArraySpec) -> tuple[tuple, tuple]:
    """(shape, byte strides) of contiguous ``t`` as an array of ``spec``: the trailing dims form
    one element; the outer dims are kept, or their leading ones merged down to ``spec.ndim``."""
    shape, inner = tuple(t.shape), spec.inner
    if inner and shape[len(shape) - len(inner):] != inner:
        raise ValueError(f"trailing shape {shape} does not hold elements of shape {inner}")
    outer = shape[: len(shape) - len(inner)]
    k = spec.ndim or len(outer)
    if len(outer) < k:
        raise ValueError(f"shape {shape} has fewer than {k} dimensions outside its elements {inner}")
    if len(outer) > k:
        outer = (math.prod(outer[: len(outer) - k + 1]),) + outer[len(outer) - k + 1:]
    item = t.element_size() * spec.n_inner
    strides, acc = [], item
    for n in reversed(outer):
        strides.append(acc)
        acc *= n
    return outer, tuple(reversed(strides))


def wview(t: torch.Tensor, dtype: Any = None, ndim: int | None = 1) -> Any:
    """Zero-copy view of a tensor as a Warp array argument (no autograd link, no ``.grad``), for
    ``wp.launch`` and Warp APIs (``launch`` takes the tensors themselves).

    The trailing dims that a vector or matrix ``dtype`` consumes form one element; the outer dims
    are merged into ``ndim`` (None keeps them all). The result is an array descriptor, which
    ``wp.launch`` takes as it is: building a ``wp.array`` per argument cost more host time than
    most launches (see :func:`warray` where a ``wp.array`` is needed).
    """
    if not t.is_contiguous():
        t = t.contiguous()
    spec = _spec(dtype, ndim)
    if array_t is None:
        shape, _ = _layout(t, spec)
        return wp.from_torch(t.detach().reshape(shape + spec.inner), dtype=dtype, requires_grad=False)
    if t.dtype not in _TORCH_DTYPE.values():
        raise TypeError(f"wview: unsupported dtype {t.dtype}")
    d = _ArrayArg(t.data_ptr(), *_layout(t, spec))
    d.owner = t  # the storage stays alive while the descriptor does (no autograd link is kept)
    return d


def warray(t: torch.Tensor, dtype: Any = None) -> wp.array:
    """A flat ``wp.array`` view of a contiguous tensor, for Warp APIs that need one (radix sort)."""
    return wp.from_torch(t.detach().reshape((-1,) + _spec(dtype, 1).inner), dtype=dtype, requires_grad=False)


@functools.cache
def _kernel_specs(kernel: wp.Kernel) -> tuple:
    """Per parameter of ``kernel``: its :class:`_ArraySpec`, or None for a value parameter."""
    return tuple(_spec(a.type.dtype, a.type.ndim) if is_array(a.type) else None for a in kernel.adj.args)


def _check_dtype(kernel: wp.Kernel, i: int, t: torch.Tensor, spec: _ArraySpec) -> None:
    if spec.dtype is not None and t.dtype is not spec.dtype:
        raise TypeError(f"{kernel.key}: argument {kernel.adj.args[i].label} expects {spec.dtype}, got {t.dtype}")


def _warp_args(kernel: wp.Kernel, values: list, first: int) -> list:
    """``values`` (parameters ``first``... of ``kernel``) with tensors as array descriptors."""
    specs = _kernel_specs(kernel)
    out = []
    for i, a in enumerate(values, first):
        if isinstance(a, torch.Tensor):
            _check_dtype(kernel, i, a, specs[i])
            a = wview(a, kernel.adj.args[i].type.dtype, specs[i].ndim)
        out.append(a)
    return out


class _ParamBlock:
    """The CUDA parameter block of one kernel (launch bounds, then each argument; for Warp's
    adjoint the arguments, then their adjoints), laid out once with one ``struct`` format and
    filled by one ``pack_into`` per launch: tensors straight from their data pointer and shape,
    array descriptors and ``wp.array`` from their fields, values by their C type. ``ptrs`` is the
    kernel-parameter pointer array. The launch copies the parameters, so the buffer is reused."""

    def __init__(self, kernel: wp.Kernel, adjoint: bool) -> None:
        specs = list(_kernel_specs(kernel))
        for i, arg in enumerate(kernel.adj.args):
            if specs[i] is None:
                if isinstance(arg.type, type) and issubclass(arg.type, ctypes.Array | ctypes.Structure):
                    raise NotCovered("composite value argument")  # a vector or struct value (wp.launch packs it)
                ctype = getattr(arg.type, "_type_", None)
                code = getattr(ctype, "_type_", None)
                if not isinstance(code, str) or struct.calcsize("@" + code) != ctypes.sizeof(ctype):
                    raise NotCovered("composite value argument")  # not used by splatkit's kernels
                specs[i] = code
            elif specs[i].dtype is None:
                raise NotCovered("array of an unmapped dtype")
        self.kernel, self.n_args = kernel, len(specs)
        self.specs = specs * (2 if adjoint else 1)
        fmt, offsets, off = ["@I4xQQ"], [0], 24  # launch_bounds_t<1>: shape[1], size, coord_mult
        for s in self.specs:
            offsets.append(off)
            if isinstance(s, str):  # a value, in an 8-byte slot
                fmt.append(f"{s}{8 - struct.calcsize('@' + s)}x")
                off += 8
            else:  # array_t: data, grad, shape[4], strides[4] (int32), ndim, flags (uint16)
                k, pad = s.ndim, 4 * (4 - s.ndim)
                fmt.append(f"Q8x{k}i{pad}x{k}i{pad}xH6x")
                off += 56
        self.struct = struct.Struct("".join(fmt))
        if self.struct.size != off or array_t is None or ctypes.sizeof(array_t) != 56:
            raise RuntimeError("Warp's kernel parameter layout is not the one splatkit packs")
        self.offsets = offsets
        self.buf = ctypes.create_string_buffer(off)
        base = ctypes.addressof(self.buf)
        self.ptrs = (ctypes.c_void_p * len(offsets))(*[base + o for o in offsets])
        # fill(dim, values): packs dim and one value per parameter; returns the contiguous copies
        # made of non-contiguous tensors, which must stay alive until the launch is queued
        self.fill = self._compile_fill()

    def _fields(self, i: int, a: Any, keep: list) -> tuple:
        """The packed fields of argument ``i`` (any kind: tensor, None, descriptor, wp.array)."""
        s = self.specs[i]
        if isinstance(a, torch.Tensor):
            if a.dtype is not s.dtype:
                _check_dtype(self.kernel, i % self.n_args, a, s)
            if not a.is_contiguous():
                a = a.contiguous()
                keep.append(a)
            if s.ndim == 1 and (not s.inner or a.shape[a.dim() - len(s.inner):] == s.inner):
                return (a.data_ptr(), a.numel() // s.n_inner, s.elem, 1)
            shape, strides = _layout(a, s)
            return (a.data_ptr(), *shape, *strides, s.ndim)
        if a is None:  # a null array, as Warp packs one
            return (0,) * (1 + 2 * s.ndim) + (s.ndim,)
        d = a if isinstance(a, array_t) else a.__ctype__()  # an array descriptor or a wp.array
        if d.ndim != s.ndim:
            raise ValueError(f"{self.kernel.key}: argument {i % self.n_args} has {d.ndim} dimensions, "
                             f"expected {s.ndim}")
        return (d.data, *d.shape[: s.ndim], *d.strides[: s.ndim], d.ndim)

    def _compile_fill(self) -> Callable[[int, list], list]:
        """``fill`` as straight-line code for this parameter list: a plain contiguous tensor of
        the right dtype in a 1-D array slot is packed inline, anything else by ``_fields``. The
        per-argument loop and dispatch cost more host time than the packing itself."""
        env: dict[str, Any] = {"T": torch.Tensor, "fields": self._fields, "pack": self.struct.pack_into,
                               "buf": self.buf}
        lines = ["def fill(dim, v):", "    keep = []"]
        parts = ["dim", "dim", "1"]
        for i, s in enumerate(self.specs):
            if s.__class__ is str:
                lines.append(f"    x{i} = v[{i}]")
                parts.append(f"0 if x{i} is None else x{i}")
                continue
            lines.append(f"    a = v[{i}]")
            if s.ndim == 1 and len(s.inner) <= 1:
                env[f"D{i}"] = s.dtype
                cond = f"a.__class__ is T and a.dtype is D{i} and a.is_contiguous()"
                if s.inner:
                    cond += f" and a.dim() > 0 and a.shape[-1] == {s.inner[0]}"
                lines += [f"    if {cond}:",
                          f"        f{i} = (a.data_ptr(), a.numel() // {s.n_inner}, {s.elem}, 1)",
                          "    else:",
                          f"        f{i} = fields({i}, a, keep)"]
            else:
                lines.append(f"    f{i} = fields({i}, a, keep)")
            parts.append(f"*f{i}")
        lines += [f"    pack(buf, 0, {', '.join(parts)})", "    return keep"]
        exec("\n".join(lines), env)  # noqa: S102 - generated from the kernel's own parameter specs
        return env["fill"]


class _CudaLauncher:
    """The launch of one kernel on one CUDA device, without ``wp.launch``'s per-argument dispatch
    (which cost ~100 us of host time per launch with ~30 arguments on the H100 host): its
    parameter blocks (:class:`_ParamBlock`) are reused, a lock keeping threads apart. Built only
    for plain 1-D kernels; anything else (and graph capture) goes through ``wp.launch``.
    """

    def __init__(self, kernel: wp.Kernel, device: wp.context.Device, block_dim: int) -> None:
        from warp._src import context as wpc

        self.runtime = wpc.runtime
        self.kernel, self.device, self.block_dim = kernel, device, block_dim
        self.blocks = {False: _ParamBlock(kernel, False)}
        self.n_args = self.blocks[False].n_args
        self.exec = kernel.module.load(device, block_dim)  # first: it sets kernel.adj.kernel_dim
        if kernel.adj.kernel_dim != 1 or kernel.is_generic:
            raise NotCovered("not a plain 1-D kernel")
        self.hooks = self.exec.get_kernel_hooks(kernel)
        det = getattr(self.hooks, "det_launch_meta", None)
        if self.hooks.forward is None or (det is not None and det.needs_deterministic):
            raise NotCovered("no plain forward hook")
        self.grid_stride = int(kernel.grid_stride)
        self.lock = threading.Lock()

    def __call__(self, dim: int, args: list, adj_args: list | None = None) -> None:
        adjoint = adj_args is not None
        block = self.blocks.get(adjoint)
        if block is None:
            block = self.blocks[adjoint] = _ParamBlock(self.kernel, adjoint)
        h = self.hooks
        hook, smem = (h.backward, h.backward_smem_bytes) if adjoint else (h.forward, h.forward_smem_bytes)
        with self.lock:
            keep = block.fill(dim, [*args, *adj_args] if adjoint else args)  # noqa: F841 - alive until queued
            if self.runtime.core.wp_cuda_launch_kernel(
                self.device.context, hook, dim, 0, self.block_dim, self.grid_stride, h.cluster_dim,
                smem, block.ptrs, self.device.stream.cuda_stream, None,
            ):
                raise RuntimeError(f"CUDA launch of {self.kernel.key} failed")


class NotCovered(TypeError):
    """A kernel the lean launcher does not pack (it goes through ``wp.launch``, by design)."""


_LAUNCHERS: dict[tuple, Any] = {}
_LEAN: Optional[bool] = None


def _fall_back(reason: str) -> None:
    global _LEAN
    _LEAN = False
    warnings.warn(f"splatkit: launching through wp.launch (more host time per call): {reason}", RuntimeWarning,
                  stacklevel=3)


def lean_launch_ok() -> bool:
    """Whether CUDA launches and sorts take the lean path, which calls Warp's private entry points
    (H100 host: a forward's Python time 2.4-2.6 -> 1.8 ms, docs/benchmarks.md). Checked once: a
    Warp outside :data:`TESTED_WARP` or without the entry points falls back, with a warning."""
    global _LEAN
    if _LEAN is None:
        version = tuple(int(x) for x in wp.config.version.split(".")[:2])
        if not TESTED_WARP[0] <= version <= TESTED_WARP[1]:
            _fall_back(f"Warp {wp.config.version} is outside the tested range "
                       f"{'.'.join(map(str, TESTED_WARP[0]))}-{'.'.join(map(str, TESTED_WARP[1]))}")
        elif array_t is None:
            _fall_back("this Warp has no warp._src.types.array_t")
        else:
            _LEAN = True
    return _LEAN


def launch(
    kernel: wp.Kernel,
    dim: int,
    inputs: list = (),
    outputs: list = (),
    device: Any = None,
    block_dim: int | None = None,
    adj_inputs: list = (),
    adj_outputs: list = (),
    adjoint: bool = False,
) -> None:
    """``wp.launch`` of a 1-D kernel (same arguments), where array arguments may also be torch
    tensors (zero-copy, typed by the kernel's parameters; contiguous copies of others). On CUDA
    it goes through a cached lean launcher; the CPU, graph capture, and anything the launcher
    does not cover use ``wp.launch`` itself."""
    if dim <= 0:
        return
    args = [*inputs, *outputs]
    if device is not None and device.is_cuda and lean_launch_ok():
        bd = block_dim or 256
        key = (kernel, device.context, bd)
        fn = _LAUNCHERS.get(key)
        # (a reload is seen by the exec's identity; option changes that keep the same exec are not)
        if fn is None or (fn and kernel.module.execs.get((device.context, bd)) is not fn.exec):  # new or reloaded
            try:
                with quiet():  # it loads the module
                    fn = _CudaLauncher(kernel, device, bd)
            except NotCovered:
                fn = False
            except Exception as e:  # noqa: BLE001 - an unfamiliar Warp: the public path, said once
                _fall_back(f"the lean launcher failed on {kernel.key} ({type(e).__name__}: {e})")
                fn = False
            _LAUNCHERS[key] = fn
        adj_args = [*adj_inputs, *adj_outputs] if adjoint else None
        # wp.launch keeps what the lean path skips: tid-range checks (dim >= 2**31), verify_cuda,
        # graph-capture bookkeeping
        if (fn and dim < 2**31 and not wp.config.verify_cuda and len(args) == fn.n_args
                and (adj_args is None or len(adj_args) == len(args))
                and (not adjoint or fn.hooks.backward is not None) and len(fn.runtime.captures) == 0):
            fn(dim, args, adj_args)
            return
    n_in = len(inputs)
    key = (kernel, None if device is None else device.alias, block_dim)
    with contextlib.nullcontext() if key in _LAUNCHED else quiet():  # the first launch loads the module
        wp.launch(kernel, dim=dim, inputs=_warp_args(kernel, inputs, 0), outputs=_warp_args(kernel, outputs, n_in),
                  adj_inputs=_warp_args(kernel, adj_inputs, 0), adj_outputs=_warp_args(kernel, adj_outputs, n_in),
                  adjoint=adjoint, device=device, block_dim=block_dim)
    _LAUNCHED.add(key)


_LAUNCHED: set = set()  # (kernel, device, block_dim) launched through wp.launch at least once


_SORT_NATIVE = {torch.int64: "wp_radix_sort_pairs_int64_device", torch.int32: "wp_radix_sort_pairs_int_device"}


def sort_pairs(keys: torch.Tensor, values: torch.Tensor, count: int, end_bit: int) -> None:
    """In-place radix sort of int64 or int32 ``keys`` with int32 ``values`` by key bits
    [0, end_bit), as ``wp.utils.radix_sort_pairs`` (both tensors hold 2 * count). On CUDA it
    calls Warp's native sort on the tensors' pointers, skipping two ``wp.array`` views (host time)."""
    if count == 0:
        return
    if keys.is_cuda and lean_launch_ok():
        from warp._src import context as wpc

        native = getattr(wpc.runtime.core, _SORT_NATIVE.get(keys.dtype, ""), None)
        capture = getattr(wpc, "_get_apic_capture_for_device", None)
        if native is None or capture is None:
            _fall_back("this Warp lacks the native radix sort entry points")
        elif capture(device_of(keys)) is None:
            native(keys.data_ptr(), values.data_ptr(), count, 0, end_bit, 4)
            return
    wp.utils.radix_sort_pairs(warray(keys), warray(values), count, end_bit=end_bit)


def dummy(dtype: Any, device: wp.context.Device, ndim: int = 1) -> torch.Tensor:
    """A one-element placeholder tensor for an optional array argument that the kernel will not
    read (made once per dtype, device and ndim)."""
    key = (dtype, device.alias, ndim)
    t = _EMPTY.get(key)
    if t is None:
        spec = _spec(dtype, ndim)
        t = _EMPTY[key] = torch.zeros((1,) * ndim + spec.inner, dtype=spec.dtype, device=wp.device_to_torch(device))
    return t


def cpu_threads() -> int:
    """Threads used to split CPU launches (``SPLATKIT_CPU_THREADS``; default: the usable cores)."""
    env = os.environ.get("SPLATKIT_CPU_THREADS")
    if env:
        try:
            n = int(env)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"SPLATKIT_CPU_THREADS: expected an integer >= 1, got {env!r}")
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


_POOL: ThreadPoolExecutor | None = None


def _forget_pool() -> None:
    # A forked child has none of the parent's worker threads: its copy of the pool would wait
    # forever on futures nobody runs. The child makes its own on first use.
    global _POOL
    _POOL = None


os.register_at_fork(after_in_child=_forget_pool)


def split_range(total: int, device: wp.context.Device, min_per_thread: int = 4096) -> list[tuple[int, int]]:
    """Contiguous (offset, count) pieces of ``[0, total)``: one per CPU thread, one on CUDA."""
    n = cpu_threads() if device.is_cpu else 1
    n = max(1, min(n, total // max(1, min_per_thread)))
    step = (total + n - 1) // n if total else 0
    return [(s, min(step, total - s)) for s in range(0, total, step)] if total else []


def run_pieces(launch: Callable[[int, int, int], None], pieces: list[tuple[int, int]]) -> None:
    """Runs ``launch(piece, offset, count)`` for every piece.

    Warp's CPU backend runs a launch on one thread but releases the GIL, so on CPU the pieces are
    launched from a thread pool. Pieces must write disjoint outputs or per-piece buffers.
    """
    global _POOL
    if len(pieces) <= 1:
        for p, (o, c) in enumerate(pieces):
            launch(p, o, c)
        return
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=max(2, cpu_threads()))
    futures = [_POOL.submit(launch, p, o, c) for p, (o, c) in enumerate(pieces)]
    for f in futures:
        f.result()


def launch_split(kernel: wp.Kernel, total: int, inputs: list, outputs: list, dev: wp.context.Device,
                 min_per_thread: int = 4096) -> None:
    """``launch`` of a 1-D ``kernel`` over indices [0, total) whose last input is the first index
    of the launch: on the CPU one contiguous piece per thread (``split_range``, ``run_pieces``),
    so each piece must write only its own indices' outputs; on CUDA one launch from 0."""
    if total <= 0:
        return
    if not dev.is_cpu:
        launch(kernel, dim=total, inputs=[*inputs, 0], outputs=outputs, device=dev)
        return
    pieces = split_range(total, dev, min_per_thread)
    if len(pieces) > 1:
        load_module(kernel.module, dev)  # once, before the threads start
        # tensors turned into array arguments once, not per piece (that work holds the GIL, so
        # the pieces would wait on each other's)
        inputs, outputs = _warp_args(kernel, inputs, 0), _warp_args(kernel, outputs, len(inputs) + 1)
    run_pieces(lambda p, o, n: launch(kernel, dim=n, inputs=[*inputs, o], outputs=outputs, device=dev), pieces)
