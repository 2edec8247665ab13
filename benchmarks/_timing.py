"""Wall-clock timing shared by the benchmark scripts (CUDA work is synchronised around each call)."""

from __future__ import annotations

import time
from typing import Any, Callable

import torch


def sync(device: str) -> None:
    """Wait for queued CUDA work (no-op on the CPU)."""
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def wall_times(fn: Callable[[], Any], device: str, repeats: int, warmup: int = 1) -> tuple[list[float], Any]:
    """Seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones, and the last result."""
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return times, out
