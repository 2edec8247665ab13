"""Glue between torch tensors and Warp launches: devices, streams, zero-copy views, CPU threads."""

from __future__ import annotations

import contextlib
import ctypes
import functools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator

import torch
import warp as wp

try:  # wp.launch takes this ctypes descriptor verbatim; it is not public API, hence the fallback
    from warp._src.types import array_t, is_array, launch_bounds_t
except ImportError:  # pragma: no cover - other Warp layouts
    array_t = None

wp.config.log_level = wp.LOG_WARNING  # no init banner or per-module load lines
wp.init()

_EMPTY: dict[tuple, tuple] = {}  # (dtype, device, ndim) -> (placeholder array, its descriptor)


_DEVICES: dict[torch.device, Any] = {}


def device_of(t: torch.Tensor) -> wp.context.Device:
    """The Warp device for a torch tensor's device (``cpu`` or ``cuda:i``)."""
    d = _DEVICES.get(t.device)
    if d is None:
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


_TORCH_ITEMSIZE = {torch.float32: 4, torch.int32: 4, torch.int64: 8, torch.float64: 8}


def wview(t: torch.Tensor, dtype: Any = None, flat: bool = True) -> Any:
    """Zero-copy view of a tensor as a Warp kernel argument (no autograd link, no ``.grad``).

    With ``flat`` the result is 1-D: leading dims are merged, keeping the trailing dims that a
    vector or matrix ``dtype`` consumes. The result is an array descriptor, which ``wp.launch``
    takes as it is: building a full ``wp.array`` per argument cost more host time than most
    launches (see :func:`warray` where a ``wp.array`` is needed).
    """
    if not t.is_contiguous():
        t = t.contiguous()
    inner = _inner_shape(dtype)
    if array_t is None:
        t = t.detach()
        return wp.from_torch(t.reshape((-1,) + inner) if flat else t, dtype=dtype, requires_grad=False)
    item = _TORCH_ITEMSIZE.get(t.dtype)
    if item is None:
        raise TypeError(f"wview: unsupported dtype {t.dtype}")
    shape = t.shape
    if inner:
        if tuple(shape[len(shape) - len(inner):]) != inner:
            raise ValueError(f"wview: trailing shape {tuple(shape)} does not hold {dtype}")
        outer = shape[: len(shape) - len(inner)]
    else:
        outer = shape
    elem = item * math.prod(inner)
    if flat:  # the common case: one dimension
        d = _ArrayArg(t.data_ptr(), (math.prod(outer),), (elem,))
    else:
        strides, acc = [], elem
        for n in reversed(outer):
            strides.append(acc)
            acc *= n
        d = _ArrayArg(t.data_ptr(), tuple(outer), tuple(reversed(strides)))
    d.owner = t  # the storage stays alive while the descriptor does (no autograd link is kept)
    return d


@functools.cache
def _inner_shape(dtype: Any) -> tuple:
    return tuple(getattr(dtype, "_shape_", ())) if dtype is not None else ()


def warray(t: torch.Tensor, dtype: Any = None) -> wp.array:
    """A flat ``wp.array`` view of a contiguous tensor, for Warp APIs that need one (radix sort)."""
    return wp.from_torch(t.detach().reshape((-1,) + _inner_shape(dtype)), dtype=dtype, requires_grad=False)


class _CudaLauncher:
    """The forward launch of one kernel on one CUDA device, without ``wp.launch``'s per-argument
    dispatch (which cost ~100 us of host time per launch with ~30 arguments on the H100 host).

    Arguments are packed by type once: array descriptors pass as they are, ``wp.array`` through
    its descriptor, scalars through their ctypes type. Built only for plain 1-D kernels; anything
    else (and graph capture) goes through ``wp.launch``.
    """

    def __init__(self, kernel: wp.Kernel, device: wp.context.Device, block_dim: int) -> None:
        from warp._src import context as wpc

        self.runtime = wpc.runtime
        self.kernel, self.device, self.block_dim = kernel, device, block_dim
        self.packers = []
        for arg in kernel.adj.args:
            if is_array(arg.type):
                self.packers.append(_pack_array)
            elif isinstance(arg.type, type) and issubclass(arg.type, ctypes.Array | ctypes.Structure):
                raise TypeError("composite value argument")  # not used by splatkit's kernels
            else:
                self.packers.append(arg.type._type_)
        self.exec = kernel.module.load(device, block_dim)  # first: it sets kernel.adj.kernel_dim
        if kernel.adj.kernel_dim != 1 or kernel.is_generic:
            raise TypeError("not a plain 1-D kernel")
        self.hooks = self.exec.get_kernel_hooks(kernel)
        det = getattr(self.hooks, "det_launch_meta", None)
        if self.hooks.forward is None or (det is not None and det.needs_deterministic):
            raise TypeError("no plain forward hook")

    def __call__(self, dim: int, args: list, adj_args: list | None = None) -> None:
        params = [launch_bounds_t((dim,))]
        params += [pack(a) for pack, a in zip(self.packers, args)]
        h = self.hooks
        hook, smem = h.forward, h.forward_smem_bytes
        if adj_args is not None:  # Warp's generated adjoint: the same arguments, then their adjoints
            params += [pack(0 if a is None and pack is not _pack_array else a) for pack, a in zip(self.packers, adj_args)]
            hook, smem = h.backward, h.backward_smem_bytes
        ptrs = (ctypes.c_void_p * len(params))(*[ctypes.addressof(p) for p in params])
        if self.runtime.core.wp_cuda_launch_kernel(
            self.device.context, hook, dim, 0, self.block_dim, int(self.kernel.grid_stride), h.cluster_dim,
            smem, ptrs, self.device.stream.cuda_stream, None,
        ):
            raise RuntimeError(f"CUDA launch of {self.kernel.key} failed")


def _pack_array(a: Any) -> Any:
    if isinstance(a, array_t):
        return a
    return array_t() if a is None else a.__ctype__()


_LAUNCHERS: dict[tuple, Any] = {}
# The lean CUDA path (this launcher and the direct sort); SPLATKIT_LEAN_LAUNCH=0 keeps wp.launch.
# H100 host: a forward's Python time 2.4-2.6 -> 1.8 ms (docs/benchmarks.md).
LEAN_LAUNCH = os.environ.get("SPLATKIT_LEAN_LAUNCH", "1") == "1"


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
    """``wp.launch`` of a 1-D kernel (same arguments), through a cached lean launcher on CUDA;
    the CPU, graph capture, and anything the launcher does not cover use ``wp.launch`` itself."""
    if dim <= 0:
        return
    args = [*inputs, *outputs]
    if LEAN_LAUNCH and device is not None and device.is_cuda and array_t is not None:
        bd = block_dim or 256
        key = (kernel, device.context, bd)
        fn = _LAUNCHERS.get(key)
        # (a reload is seen by the exec's identity; option changes that keep the same exec are not)
        if fn is None or (fn and kernel.module.execs.get((device.context, bd)) is not fn.exec):  # new or reloaded
            try:
                fn = _CudaLauncher(kernel, device, bd)
            except Exception:  # noqa: BLE001 - not covered, or an unfamiliar Warp: keep the public path
                fn = False
            _LAUNCHERS[key] = fn
        adj_args = [*adj_inputs, *adj_outputs] if adjoint else None
        # wp.launch keeps what the lean path skips: tid-range checks (dim >= 2**31), verify_cuda,
        # graph-capture bookkeeping
        if (fn and dim < 2**31 and not wp.config.verify_cuda and len(args) == len(fn.packers)
                and (adj_args is None or len(adj_args) == len(args))
                and (not adjoint or fn.hooks.backward is not None) and len(fn.runtime.captures) == 0):
            fn(dim, args, adj_args)
            return
    wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, adj_inputs=adj_inputs, adj_outputs=adj_outputs,
              adjoint=adjoint, device=device, block_dim=block_dim)


def sort_pairs_i64(keys: torch.Tensor, values: torch.Tensor, count: int, end_bit: int) -> None:
    """In-place radix sort of int64 ``keys`` with int32 ``values`` by key bits [0, end_bit), as
    ``wp.utils.radix_sort_pairs`` (both tensors hold 2 * count). On CUDA it calls Warp's native
    sort on the tensors' pointers, skipping two ``wp.array`` views (host time)."""
    if count == 0:
        return
    if LEAN_LAUNCH and keys.is_cuda and array_t is not None:
        from warp._src import context as wpc

        native = getattr(wpc.runtime.core, "wp_radix_sort_pairs_int64_device", None)
        capture = getattr(wpc, "_get_apic_capture_for_device", None)
        if native is not None and capture is not None and capture(device_of(keys)) is None:
            native(keys.data_ptr(), values.data_ptr(), count, 0, end_bit, 4)
            return
    wp.utils.radix_sort_pairs(warray(keys), warray(values), count, end_bit=end_bit)


def dummy(dtype: Any, device: wp.context.Device, ndim: int = 1) -> Any:
    """A one-element placeholder for an optional array argument that the kernel will not read
    (its kernel-argument descriptor, made once; the array stays alive in the cache)."""
    key = (dtype, device.alias, ndim)
    e = _EMPTY.get(key)
    if e is None:
        arr = wp.zeros((1,) * ndim, dtype=dtype, device=device)
        e = _EMPTY[key] = (arr, arr if array_t is None else arr.__ctype__())
    return e[1]


def cpu_threads() -> int:
    """Threads used to split CPU launches (``SPLATKIT_CPU_THREADS``; default: the usable cores)."""
    env = os.environ.get("SPLATKIT_CPU_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


_POOL: ThreadPoolExecutor | None = None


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
