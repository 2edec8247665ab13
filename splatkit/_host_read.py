"""The one host read of a rasterization: the intersection count, the packed size and which
inputs hold NaN or infinite values, gathered by one launch (``kernels/stats.py``) and read back
with one copy."""

from __future__ import annotations

from typing import Optional

import torch
import warp as wp
from torch import Tensor

from splatkit import _ops
from splatkit._warp import dummy, launch, launch_scope, run_pieces, split_range
from splatkit.kernels import stats as K

GRID = 1 << 18  # CUDA threads at most (about one wave of an H100: 132 SMs x 2048)
CPU_RUN = 1 << 14  # elements per CPU thread index
MAX_ELEMENTS = 2**31 - 1  # the kernel's sizes are int32


def _layout(longest: int, grid: bool, grid_threads: int, cpu_run: int) -> tuple[int, list[int]]:
    """(threads, [per_thread, thread_step, elem_step]) that cover ``longest`` elements: on CUDA
    (``grid``) at most ``grid_threads`` threads, neighbours reading neighbouring elements; on the
    CPU runs of ``cpu_run`` elements, the threads split over the cores."""
    if grid:
        threads = min(longest, grid_threads)
        return threads, [-(-longest // threads), 1, threads]
    return -(-longest // cpu_run), [cpu_run, cpu_run, 1]


def _host_stats_impl(scan0: Tensor, exact0: Optional[Tensor], scan1: Optional[Tensor], a0: Optional[Tensor],
                     a1: Optional[Tensor], a2: Optional[Tensor], a3: Optional[Tensor], a4: Optional[Tensor],
                     a5: Optional[Tensor], a6: Optional[Tensor], a7: Optional[Tensor], a8: Optional[Tensor],
                     grid: Optional[bool] = None, grid_threads: int = GRID, cpu_run: int = CPU_RUN) -> Tensor:
    out = torch.zeros(2 + K.N_INPUTS, dtype=torch.int64, device=scan0.device)
    arrays = (a0, a1, a2, a3, a4, a5, a6, a7, a8)
    with launch_scope(scan0) as dev:
        flat: list = []
        for a in arrays:
            present = a is not None and a.numel() > 0
            flat += [a if present else dummy(wp.float32, dev), a.numel() if present else 0]
        args = [scan0 if scan0.numel() else dummy(wp.int32, dev), scan0.numel(),
                exact0 if exact0 is not None else dummy(wp.int64, dev),
                int(exact0 is not None),
                scan1 if scan1 is not None and scan1.numel() else dummy(wp.int32, dev),
                scan1.numel() if scan1 is not None else 0, *flat]
        longest = max(1, *flat[1::2])  # at least thread 0, which writes the totals
        threads, steps = _layout(longest, dev.is_cuda if grid is None else grid, grid_threads, cpu_run)

        def piece(p: int, offset: int, count: int) -> None:
            launch(K.host_stats_kernel, dim=count, inputs=[*args, *steps, offset], outputs=[out], device=dev)

        run_pieces(piece, split_range(threads, dev, min_per_thread=4))
    return out


def _host_stats_fake(scan0, exact0, scan1, a0, a1, a2, a3, a4, a5, a6, a7, a8, grid=None, grid_threads=GRID,
                     cpu_run=CPU_RUN):
    return scan0.new_empty(2 + K.N_INPUTS, dtype=torch.int64)


_host_stats_op = _ops.define_plain("splatkit::host_stats", _host_stats_impl, _host_stats_fake)


def host_stats(scan0: Tensor, exact0: Optional[Tensor], scan1: Optional[Tensor],
               inputs: dict[str, Optional[Tensor]], grid: Optional[bool] = None, grid_threads: int = GRID,
               cpu_run: int = CPU_RUN) -> Tensor:
    """int64 [2 + N_INPUTS], to read with one ``.tolist()``: the last value of the int32 scan
    ``scan0`` (or ``exact0`` [1] int64 where given), the last value of ``scan1`` (0 without one),
    then 1 for each of ``inputs`` (at most N_INPUTS named float32 tensors, or None), in the dict's
    order, that holds NaN or infinite values (see :func:`non_finite`). ``grid`` picks the thread
    layout (None: the device's; True: CUDA's grid-strided walk, on the CPU too), with
    ``grid_threads`` threads at most, or runs of ``cpu_run`` elements per CPU thread."""
    if len(inputs) > K.N_INPUTS:
        raise AssertionError(f"host_stats checks at most {K.N_INPUTS} inputs, got {len(inputs)}")
    for k, t in inputs.items():
        if t is not None and t.numel() > MAX_ELEMENTS:
            raise ValueError(f"{k}: {t.numel()} elements; at most {MAX_ELEMENTS} are supported")
    slots = [t if t is not None and t.numel() else None for t in inputs.values()]
    return _host_stats_op(scan0, exact0, scan1, *slots, *[None] * (K.N_INPUTS - len(slots)), grid, grid_threads,
                          cpu_run)


def non_finite(inputs: dict[str, Optional[Tensor]], flags: list[int]) -> list[str]:
    """The names of the flagged ``inputs``, from the read ``host_stats(..., inputs)[2:]``."""
    return [k for k, bad in zip(inputs, flags) if bad]


def check_finite(inputs: dict[str, Optional[Tensor]], scan0: Optional[Tensor] = None,
                 exact0: Optional[Tensor] = None, scan1: Optional[Tensor] = None) -> tuple[int, int]:
    """One launch and one read (one host sync, one torch.compile graph break) for the totals of
    :func:`host_stats` and the finiteness of ``inputs``: raises ValueError naming the first input
    that holds a NaN or an infinity; else returns the two totals (0 for a scan not given)."""
    if scan0 is None:
        present = [t for t in inputs.values() if t is not None and t.numel()]
        if not present:
            return 0, 0
        scan0 = present[0].new_zeros(0, dtype=torch.int32)
    total, total1, *flags = host_stats(scan0, exact0, scan1, inputs).tolist()
    bad = non_finite(inputs, flags)
    if bad:
        raise ValueError(f"{bad[0]}: contains NaN or infinite values")
    return total, total1
