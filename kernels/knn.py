"""Exact k-nearest-neighbour search on a Warp ``HashGrid``.

One thread per query. Each thread enumerates the grid cells overlapping a cube of half-width
``r`` (plus a float-rounding pad) around its query and keeps, in its output row, the k best
candidates with distance <= r (insertion sort; ties broken by lower point index, so results do
not depend on traversal order). Once at least k candidates lie within r the row is exact: every
point that was not enumerated is farther than r. Otherwise r grows (by the factor the count
predicts, clamped to [growth, 4]) and the traversal repeats, adding only the new shell. A query
stops growing once r covers its whole cloud (the farthest corner of the cloud's bounding box);
rows that still hold fewer than k neighbours are padded with (inf, -1).

The launcher picks the cell width and first radius from the exact k-th distances of a small
pilot sample, and reorders the points by grid cell for memory locality. Batched clouds use a
grouped grid (group = cloud id), so traversal never visits other clouds. The kernels do not
depend on k at compile time: one compile serves every k.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import torch
import warp as wp

# The grid's cell indices are computed in float32 by Warp; pad the enumeration cube a little
# so that a point whose exact distance is <= r can never fall just outside it.
_REL_PAD = 1.0e-5
# Thread -> query mapping of the launch.
MODE_IDENTITY = 0  # thread t answers query t_start + t, row t_start + t
MODE_GRID_ORDER = 1  # queries are the grid points: thread t answers the t-th point in cell order,
# its row is perm[point] (``perm`` maps grid point index -> caller's index)
MODE_SELECTED = 2  # thread t answers query qsel[t], row t (pilot runs on a sample)


@wp.func
def _topk_insert(
    out_d: wp.array2d(dtype=wp.float32),
    out_i: wp.array2d(dtype=wp.int64),
    row: int,
    count: int,
    k: int,
    d: float,
    j: wp.int64,
):
    """Insert (d, j) into the ascending row ``out_*[row, :count]``; returns the new count."""
    pos = count
    if count == k:
        dl = out_d[row, k - 1]
        if d > dl or (d == dl and j > out_i[row, k - 1]):
            return count
        pos = k - 1
    else:
        count = count + 1
    while pos > 0:
        dp = out_d[row, pos - 1]
        if dp < d or (dp == d and out_i[row, pos - 1] < j):
            break
        out_d[row, pos] = dp
        out_i[row, pos] = out_i[row, pos - 1]
        pos = pos - 1
    out_d[row, pos] = d
    out_i[row, pos] = j
    return count


@wp.func
def _cloud_reach(q: wp.vec3, lo: wp.vec3, hi: wp.vec3):
    """Largest distance from q to any point of the box [lo, hi]."""
    dx = wp.max(wp.abs(q[0] - lo[0]), wp.abs(q[0] - hi[0]))
    dy = wp.max(wp.abs(q[1] - lo[1]), wp.abs(q[1] - hi[1]))
    dz = wp.max(wp.abs(q[2] - lo[2]), wp.abs(q[2] - hi[2]))
    return wp.sqrt(dx * dx + dy * dy + dz * dz)


def _make_knn_kernel(grouped: bool):
    @wp.kernel(name=f"knn_hashgrid_{'grouped' if grouped else 'flat'}", enable_backward=False)
    def knn_hashgrid(
        grid: wp.uint64,
        points: wp.array(dtype=wp.vec3),
        perm: wp.array(dtype=wp.int32),
        queries: wp.array(dtype=wp.vec3),
        query_batch: wp.array(dtype=wp.int32),
        qsel: wp.array(dtype=wp.int32),
        box_lo: wp.array(dtype=wp.vec3),
        box_hi: wp.array(dtype=wp.vec3),
        k: int,
        r0: float,
        growth: float,
        abs_pad: float,
        mode: int,
        t_start: int,
        out_d: wp.array2d(dtype=wp.float32),
        out_i: wp.array2d(dtype=wp.int64),
    ):
        t = wp.tid() + t_start
        qi = t
        row = t
        if mode == MODE_GRID_ORDER:
            qi = wp.hash_grid_point_id(grid, t)
            row = perm[qi]
        elif mode == MODE_SELECTED:
            qi = qsel[t]
        q = queries[qi]
        b = int(0)
        if wp.static(grouped):
            b = query_batch[qi]
        lo = box_lo[b]
        hi = box_hi[b]
        r = r0
        r2_prev = float(-1.0)
        count = int(0)
        within = int(0)
        worst = float(wp.inf)
        worst_j = wp.int64(0)
        reach = _cloud_reach(q, lo, hi) * (1.0 + _REL_PAD)
        if lo[0] > hi[0]:  # empty cloud: nothing to find
            reach = -1.0
        while reach >= 0.0:
            r2 = r * r
            pad = r * _REL_PAD + abs_pad
            if wp.static(grouped):
                query = wp.hash_grid_query(grid, q, r + pad, b)
            else:
                query = wp.hash_grid_query(grid, q, r + pad)
            j = int(0)
            while wp.hash_grid_query_next(query, j):
                d = wp.length_sq(points[j] - q)
                # Only candidates within r can be in an exact answer (else r grows and we
                # retry). A retry keeps its list and adds only the new shell (r_prev, r].
                if d <= r2 and d > r2_prev:
                    within += 1
                    jj = wp.int64(perm[j])
                    if count < k or d < worst or (d == worst and jj < worst_j):
                        count = _topk_insert(out_d, out_i, row, count, k, d, jj)
                        if count == k:
                            worst = out_d[row, k - 1]
                            worst_j = out_i[row, k - 1]
            if within >= k or r >= reach:
                break
            # grow towards the radius the count predicts (surface-like density, ~ r^2), at
            # least by `growth`, at most 4x
            f = wp.sqrt(float(k) / float(wp.max(within, 1))) * 1.1
            r2_prev = r2
            r = wp.min(r * wp.clamp(f, growth, 4.0), wp.max(reach, r * growth))
        for s in range(count, k):
            out_d[row, s] = wp.inf
            out_i[row, s] = wp.int64(-1)

    return knn_hashgrid


@wp.kernel(enable_backward=False)
def grid_order(grid: wp.uint64, order: wp.array(dtype=wp.int32)):
    """order[t] = the point at position t of the grid's cell-sorted order."""
    t = wp.tid()
    order[t] = wp.hash_grid_point_id(grid, t)


knn_hashgrid_flat = _make_knn_kernel(False)
knn_hashgrid_grouped = _make_knn_kernel(True)


def knn_kernel(grouped: bool) -> wp.Kernel:
    """The kNN kernel for a grouped (batched) or a flat grid."""
    return knn_hashgrid_grouped if grouped else knn_hashgrid_flat


# ------------------------------------------------------------------------------------------
# launcher (torch in, torch out)

# Tuning (measured with benchmarks/knn.py on the CPU): cell width and first radius relative to
# the median k-th neighbour distance of a pilot sample, and the least growth of a retry.
CELL_FACTOR = 1.6
R0_FACTOR = 1.15
GROWTH = 1.5
PILOT_QUERIES = 256
SORT_POINTS = True  # reorder points by grid cell before the final build
MIN_CHUNK = 8192  # queries per CPU thread chunk below which threading does not pay

_executor: ThreadPoolExecutor | None = None


def cpu_threads() -> int:
    """CPU threads used for one search: ``SPLATKIT_CPU_THREADS`` or the cores available (max 8)."""
    env = os.environ.get("SPLATKIT_CPU_THREADS")
    if env:
        return max(1, int(env))
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, 8))


def _pool(n: int) -> ThreadPoolExecutor:
    global _executor
    if _executor is None or _executor._max_workers < n:
        _executor = ThreadPoolExecutor(max_workers=n, thread_name_prefix="splatkit-knn")
    return _executor


def _wp(t: torch.Tensor, dtype) -> wp.array:
    return wp.from_torch(t.detach().contiguous(), dtype=dtype, requires_grad=False)


def _grid_dims(extent: list[float], cell: float, max_cells: int) -> tuple[int, int, int]:
    dims = [max(1, math.ceil(e / cell) + 1) for e in extent]
    total = dims[0] * dims[1] * dims[2]
    if total > max_cells:  # the hash wraps, so fewer cells stay exact, only less selective
        s = (max_cells / total) ** (1.0 / 3.0)
        dims = [max(1, int(d * s)) for d in dims]
    return dims[0], dims[1], dims[2]


def knn_search(
    points: torch.Tensor,
    queries: torch.Tensor,
    k: int,
    point_batch: torch.Tensor | None,
    query_batch: torch.Tensor | None,
    num_batches: int,
    self_query: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact kNN of float32 ``queries`` [Q, 3] among ``points`` [N, 3] (validated by the caller).

    ``point_batch`` / ``query_batch`` are sorted int64 cloud ids (or None for one cloud). With
    ``self_query`` the queries are the points themselves. Returns (sqdist [Q, k] float32
    ascending, idx [Q, k] int64), padded with (inf, -1).
    """
    wp.init()
    dev = points.device
    n, nq = points.shape[0], queries.shape[0]
    out_d = torch.empty(nq, k, dtype=torch.float32, device=dev)
    out_i = torch.empty(nq, k, dtype=torch.int64, device=dev)
    if nq == 0:
        return out_d, out_i
    if n == 0:
        return out_d.fill_(math.inf), out_i.fill_(-1)
    grouped = point_batch is not None
    nb = num_batches if grouped else 1

    # per-cloud boxes (empty clouds get lo > hi, which the kernel treats as reach 0)
    if grouped:
        idx3 = point_batch.unsqueeze(1).expand(n, 3)
        lo = torch.full((nb, 3), math.inf, device=dev).scatter_reduce(0, idx3, points, "amin")
        hi = torch.full((nb, 3), -math.inf, device=dev).scatter_reduce(0, idx3, points, "amax")
        counts = torch.bincount(point_batch, minlength=nb)
    else:
        lo, hi = points.min(0, keepdim=True).values, points.max(0, keepdim=True).values
        counts = torch.full((1,), n, device=dev, dtype=torch.long)
    empty = counts == 0
    lo = torch.where(empty[:, None], torch.ones_like(lo), lo)
    hi = torch.where(empty[:, None], -torch.ones_like(hi), hi)
    ext = (hi - lo).clamp_min(0.0)
    # volume-based spacing guess per cloud; flat/linear clouds get their thin axes padded
    ext_max = ext.max(1).values
    vol = ext.clamp_min((ext_max * 1e-3)[:, None]).prod(1)
    r_vol = (k * vol / (counts.clamp_min(1) * (4.0 / 3.0 * math.pi))).pow(1.0 / 3.0)
    r_vol = torch.where(empty, torch.zeros_like(r_vol), r_vol)
    stats = torch.cat(
        [
            torch.stack([lo[~empty].min(0).values, hi[~empty].max(0).values]).flatten(),
            r_vol.max().reshape(1),
            points.abs().max().reshape(1),
            torch.isfinite(queries).all().reshape(1).float(),
        ]
    ).cpu().tolist()  # the one host read of the setup
    g_lo, g_hi, rv, max_abs, finite_q = stats[0:3], stats[3:6], stats[6], stats[7], stats[8]
    if not finite_q:
        raise ValueError("queries must be finite")
    extent = [b - a for a, b in zip(g_lo, g_hi)]
    scale = max(max(extent), 1e-6 * max_abs, 1e-30)
    r_floor = scale * 1e-6
    abs_pad = 1e-6 * max_abs
    max_cells = max(2 * n, 4096)

    dummy_i32 = torch.zeros(1, dtype=torch.int32, device=dev)
    wpdev = wp.device_from_torch(dev)
    lo_wp, hi_wp = _wp(lo.float(), wp.vec3), _wp(hi.float(), wp.vec3)
    kernel = knn_kernel(grouped)
    pb32 = point_batch.to(torch.int32) if grouped else None
    qb32 = query_batch.to(torch.int32) if grouped else dummy_i32

    def build(pts: torch.Tensor, groups: torch.Tensor | None, cell: float) -> wp.HashGrid:
        grid = wp.HashGrid(*_grid_dims(extent, cell, max_cells), device=wpdev)
        grid.build(_wp(pts, wp.vec3), cell, groups=None if groups is None else _wp(groups, wp.int32))
        return grid

    def launch(grid, pts, perm, qs, qb, dim, r0, mode, t_start, qsel, od, oi):
        wp.launch(
            kernel,
            dim=dim,
            inputs=[grid.id, _wp(pts, wp.vec3), _wp(perm, wp.int32), _wp(qs, wp.vec3), _wp(qb, wp.int32),
                    _wp(qsel, wp.int32), lo_wp, hi_wp, k, r0, GROWTH, abs_pad, mode, t_start],
            outputs=[_wp(od, wp.float32), _wp(oi, wp.int64)],
            device=wpdev,
        )

    stream = wp.ScopedStream(wp.stream_from_torch(dev)) if dev.type == "cuda" else _null()
    with stream:
        cell = max(rv, r_floor)
        grid = build(points, pb32, cell)
        perm = torch.arange(n, dtype=torch.int32, device=dev)
        r_est = cell
        if nq > PILOT_QUERIES:
            # pilot: exact k-th distances of a fixed, evenly spread sample of queries
            sel = torch.linspace(0, nq - 1, PILOT_QUERIES, device=dev).long().to(torch.int32)
            pd = torch.empty(PILOT_QUERIES, k, dtype=torch.float32, device=dev)
            pi = torch.empty(PILOT_QUERIES, k, dtype=torch.int64, device=dev)
            qsrc, qbsrc = (points, pb32) if self_query else (queries, qb32)
            launch(grid, points, perm, qsrc, qbsrc if grouped else dummy_i32, PILOT_QUERIES,
                   max(cell * 0.25, r_floor), MODE_SELECTED, 0, sel, pd, pi)
            kth = pd[:, -1]
            kth = kth[torch.isfinite(kth)]
            if kth.numel():
                r_est = max(float(kth.median().sqrt()), r_floor)
            # reorder the points by grid cell (memory locality of the candidate loads), then
            # build the final grid on the reordered copy
            if SORT_POINTS:
                order = torch.empty(n, dtype=torch.int32, device=dev)
                wp.launch(grid_order, dim=n, inputs=[grid.id], outputs=[_wp(order, wp.int32)], device=wpdev)
                perm = order
                points = points[order.long()]
                if grouped:
                    pb32 = pb32[order.long()]
            cell_new = max(r_est * CELL_FACTOR, r_floor)
            if SORT_POINTS or not 0.8 < cell_new / cell < 1.25:
                grid, cell = build(points, pb32, cell_new), cell_new
        r0 = max(r_est * R0_FACTOR, r_floor)
        if self_query:
            qs, qb, mode = points, (pb32 if grouped else dummy_i32), MODE_GRID_ORDER
        else:
            qs, qb, mode = queries, qb32, MODE_IDENTITY
        threads = cpu_threads() if dev.type == "cpu" else 1
        args = (grid, points, perm, qs, qb)
        if threads > 1 and nq >= 2 * MIN_CHUNK:
            # Warp CPU launches are single-threaded and release the GIL: run chunks in parallel
            wp.load_module(kernel.module, device=wpdev)
            nchunks = min(4 * threads, max(1, nq // MIN_CHUNK))
            bounds = [nq * c // nchunks for c in range(nchunks + 1)]
            futs = [
                _pool(threads).submit(launch, *args, b1 - b0, r0, mode, b0, dummy_i32, out_d, out_i)
                for b0, b1 in zip(bounds[:-1], bounds[1:])
            ]
            for f in futs:
                f.result()
        else:
            launch(*args, nq, r0, mode, 0, dummy_i32, out_d, out_i)
    return out_d, out_i


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False
