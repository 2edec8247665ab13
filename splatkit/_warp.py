"""Glue between torch tensors and Warp launches: devices, streams, zero-copy views, CPU threads."""

from __future__ import annotations

import contextlib
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterator

import torch
import warp as wp

wp.config.log_level = wp.LOG_WARNING  # no init banner or per-module load lines
wp.init()

_EMPTY: dict[tuple, wp.array] = {}


def device_of(t: torch.Tensor) -> wp.context.Device:
    """The Warp device for a torch tensor's device (``cpu`` or ``cuda:i``)."""
    return wp.device_from_torch(t.device)


@contextlib.contextmanager
def launch_scope(t: torch.Tensor) -> Iterator[Any]:
    """Yields the Warp device and, on CUDA, runs Warp on torch's current stream."""
    dev = device_of(t)
    if dev.is_cuda:
        with wp.ScopedStream(wp.stream_from_torch(t.device)):
            yield dev
    else:
        yield dev


def wview(t: torch.Tensor, dtype: Any = None, flat: bool = True) -> wp.array:
    """Zero-copy Warp view of a tensor (no autograd link, no ``.grad`` side effects).

    With ``flat`` the result is 1-D: leading dims are merged, keeping the trailing dims that a
    vector or matrix ``dtype`` consumes.
    """
    t = t.detach()
    if not t.is_contiguous():
        t = t.contiguous()
    if flat:
        inner = tuple(getattr(dtype, "_shape_", ())) if dtype is not None else ()
        t = t.reshape((-1,) + inner)
    return wp.from_torch(t, dtype=dtype, requires_grad=False)


def dummy(dtype: Any, device: wp.context.Device, ndim: int = 1) -> wp.array:
    """A one-element placeholder for an optional array argument that the kernel will not read."""
    key = (dtype, str(device), ndim)
    if key not in _EMPTY:
        _EMPTY[key] = wp.zeros((1,) * ndim, dtype=dtype, device=device)
    return _EMPTY[key]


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
