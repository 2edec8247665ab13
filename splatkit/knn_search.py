"""Exact k-nearest-neighbour search on a Warp ``HashGrid`` (kernels in ``splatkit.kernels.knn``).

The traversal (growing radius, exact rows, (inf, -1) padding) is described in
``splatkit.kernels.knn``; this module is the host side.

The launcher picks the cell width and first radius from the exact k-th distances of a small
pilot sample, and reorders the points by grid cell for memory locality. Batched clouds use a
grouped grid (group = cloud id), so traversal never visits other clouds. The kernels do not
depend on k at compile time: one compile serves every k.

Exact duplicates would make a cell hold arbitrarily many points (and the pilot's median k-th
distance 0): when the reorder pass finds many identical neighbours in cell order, the search runs
on the distinct positions instead, each standing for its group of identical points (ascending
indices), so a candidate costs one distance and at most k insertions. Clouds spanning less than
``2**-20`` are searched scaled by a power of two (exact), so that squared distances do not
underflow; clouds whose squared distances would overflow float32 are refused.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch
import warp as wp

from splatkit._warp import cpu_threads, launch, launch_scope, launch_split, load_module, run_pieces, warray
from splatkit.kernels.knn import (MODE_GRID_ORDER, MODE_IDENTITY, MODE_SELECTED, cloud_stats_kernel,
                                  grid_order, knn_brute_force, knn_kernel)

# Tuning (measured with benchmarks/knn.py on the CPU): cell width and first radius relative to
# the median k-th neighbour distance of a pilot sample, and the least growth of a retry.
CELL_FACTOR = 1.6
R0_FACTOR = 1.15
GROWTH = 1.5
PILOT_QUERIES = 256
HINT_STRIDE = 32  # self-queries: one hint query per this many points of the sorted copy
MIN_CHUNK = 8192  # queries per CPU thread chunk below which threading does not pay
# Duplicates are merged when pairs**2 > DEDUP_FACTOR * n (pairs: identical neighbours in cell
# order): fewer cost at most about as much as the search itself, and merging costs two sorts.
DEDUP_FACTOR = 16
# Squared distances up to this are finite in float32 (with margin for the rounding of the sum).
MAX_SQDIST = 0.99 * float(torch.finfo(torch.float32).max)
# Clouds spanning less than this are searched scaled up by a power of two (exact) so that
# squared distances stay in float32's normal range.
MIN_SPAN = 2.0**-20
# ``algorithm="auto"`` scans every point (brute force) when the candidate pairs (points x queries
# of each cloud, summed) are at most this many: below it the grid's setup (pilot, reorder, hint
# pass, host reads) costs more than the scan. Per device type: the CPU's measured with
# benchmarks/knn.py (docs/benchmarks.md); CUDA's an estimate (10k points), not yet measured.
BRUTE_FORCE_PAIRS = {"cpu": 1.5e6, "cuda": 1.0e8}

KnnAlgorithm = Literal["auto", "grid", "brute"]


def _grid_dims(extent: list[float], cell: float, max_cells: int) -> tuple[int, int, int]:
    dims = [max(1, math.ceil(e / cell) + 1) for e in extent]
    total = dims[0] * dims[1] * dims[2]
    if total > max_cells:  # the hash wraps, so fewer cells stay exact, only less selective
        s = (max_cells / total) ** (1.0 / 3.0)
        dims = [max(1, int(d * s)) for d in dims]
    return dims[0], dims[1], dims[2]


def cloud_stats(
    points: torch.Tensor, batch: torch.Tensor | None, nb: int, use_warp: bool | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-cloud boxes lo/hi [nb, 3] (+inf/-inf when empty), counts [nb] and flags [2] =
    (largest |finite coordinate|, number of non-finite points), on the points' device.

    On the CPU one Warp pass (torch's many small threaded reductions cost more than the whole
    search on small clouds); on CUDA torch reductions (no contended atomics).
    """
    dev = points.device
    n = points.shape[0]
    if use_warp is None:
        use_warp = dev.type == "cpu"
    if use_warp:
        lo = torch.full((nb, 3), math.inf, device=dev)
        hi = torch.full((nb, 3), -math.inf, device=dev)
        counts = torch.zeros(nb, dtype=torch.int32, device=dev)
        flags = torch.zeros(2, device=dev)
        b = batch if batch is not None else torch.zeros(1, dtype=torch.int32, device=dev)
        launch(
            cloud_stats_kernel,
            dim=n,
            inputs=[points, b, int(batch is not None)],
            outputs=[lo, hi, counts, flags],
            device=wp.device_from_torch(dev),
        )
        return lo, hi, counts, flags
    finite = torch.isfinite(points).all(1)
    b = batch.long() if batch is not None else torch.zeros(n, dtype=torch.long, device=dev)
    idx3 = b.unsqueeze(1).expand(n, 3)
    fin = finite.unsqueeze(1)
    lo = torch.full((nb, 3), math.inf, device=dev).scatter_reduce(
        0, idx3, torch.where(fin, points, math.inf), "amin"
    )
    hi = torch.full((nb, 3), -math.inf, device=dev).scatter_reduce(
        0, idx3, torch.where(fin, points, -math.inf), "amax"
    )
    # (index_add, not bincount: bincount reads its input's maximum back to the host)
    counts = torch.zeros(nb, dtype=torch.int32, device=dev).index_add_(0, b, torch.ones_like(b, dtype=torch.int32))
    max_abs = torch.where(fin, points.abs(), 0.0).amax() if n else torch.zeros((), device=dev)
    flags = torch.stack([max_abs, (~finite).sum().float()])
    return lo, hi, counts, flags


class _Groups(NamedTuple):
    """Groups of identical points (same position and cloud), one grid point each."""

    start: torch.Tensor  # [U] int32 first slot of each group in ``members``
    count: torch.Tensor  # [U] int32 group sizes
    members: torch.Tensor  # [N] int32 caller's point indices, grouped, ascending within a group


def _merge_duplicates(
    points: torch.Tensor, batch: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor | None, _Groups, torch.Tensor]:
    """Identical points of ``points`` [N, 3] float32 (and of the same cloud, ``batch`` [N]).

    Returns (reps [U, 3] one point per group, rep_batch [U] or None, groups, inverse [N] int64
    group of every point). Groups are ordered by position bits, not by cloud.
    """
    n, dev = points.shape[0], points.device
    key = (points + 0.0).view(torch.int32)  # + 0.0: -0.0 and 0.0 are one position
    # lexicographic by (x, y, z) bits, stably: ties stay in index order, so each group's members
    # ascend (and, the points being sorted by cloud, a group's clouds are contiguous)
    order = torch.argsort(key[:, 2], stable=True)
    xy = (key[:, 0].long() << 32) | (key[:, 1].long() & 0xFFFFFFFF)
    order = order[torch.argsort(xy[order], stable=True)]
    ks = key[order]
    new = torch.ones(n, dtype=torch.bool, device=dev)
    new[1:] = (ks[1:] != ks[:-1]).any(1)
    if batch is not None:
        bs = batch[order]
        new[1:] |= bs[1:] != bs[:-1]
    start = torch.nonzero(new).flatten()
    count = torch.diff(start, append=start.new_full((1,), n))
    inverse = torch.empty(n, dtype=torch.long, device=dev)
    inverse[order] = torch.cumsum(new, 0) - 1
    first = order[start]
    groups = _Groups(start.to(torch.int32), count.to(torch.int32), order.to(torch.int32))
    return points[first].contiguous(), None if batch is None else batch[first], groups, inverse


def _sq_diag(lo: list[float], hi: list[float]) -> float:
    """Squared diagonal of the box [lo, hi] (float64 on the host)."""
    return sum((h - l) ** 2 for l, h in zip(lo, hi))


def knn_search(
    points: torch.Tensor,
    queries: torch.Tensor,
    k: int,
    point_batch: torch.Tensor | None,
    query_batch: torch.Tensor | None,
    num_batches: int,
    self_query: bool,
    algorithm: KnnAlgorithm = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact kNN of float32 ``queries`` [Q, 3] among ``points`` [N, 3] (validated by the caller).

    ``point_batch`` / ``query_batch`` are int64 cloud ids (or None for one cloud). With
    ``self_query`` the queries are the points themselves. Returns (sqdist [Q, k] float32
    ascending, idx [Q, k] int64), padded with (inf, -1); ties are ordered by lower index.

    Raises ValueError naming ``points`` / ``queries`` for non-finite coordinates, and for clouds
    where a squared distance (the squared diagonal of a cloud's box, with its queries) would
    exceed float32's range.

    ``algorithm``: "grid" (hash grid), "brute" (scan every point of the query's cloud; points
    sorted by cloud) or "auto" (brute force up to ``BRUTE_FORCE_PAIRS`` candidate pairs for the
    device type, else the grid). Both give the same rows.
    """
    return _knn_search(points, queries, k, point_batch, query_batch, num_batches, self_query, None, algorithm)


def _knn_search(
    points: torch.Tensor,
    queries: torch.Tensor,
    k: int,
    point_batch: torch.Tensor | None,
    query_batch: torch.Tensor | None,
    num_batches: int,
    self_query: bool,
    groups: _Groups | None,
    algorithm: KnnAlgorithm = "grid",
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`knn_search`; with ``groups`` each point stands for its group of identical points
    and the returned indices are the caller's (``groups.members``)."""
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

    dummy_i32 = torch.zeros(1, dtype=torch.int32, device=dev)
    dummy_f32 = torch.zeros(1, dtype=torch.float32, device=dev)
    pb32 = point_batch.to(torch.int32) if grouped else None
    qb32 = query_batch.to(torch.int32) if grouped else dummy_i32
    with launch_scope(points):
        parts = list(cloud_stats(points, pb32, nb))
        if not self_query:
            parts += cloud_stats(queries, qb32 if grouped else None, nb)
    # the one host read of the setup: [B, 3] boxes, [B] counts, flags (B is small)
    # (read as a Python list: on a CUDA host, torch's CPU ops on these tiny tensors cost more
    # than the whole search)
    stats = torch.cat([t.flatten().float() for t in parts]).tolist()

    def unpack(s: list[float]) -> tuple[list[list[float]], list[list[float]], list[float], float, float]:
        lo_ = [s[3 * b : 3 * b + 3] for b in range(nb)]
        hi_ = [s[3 * (nb + b) : 3 * (nb + b) + 3] for b in range(nb)]
        return lo_, hi_, s[6 * nb : 7 * nb], s[7 * nb], s[7 * nb + 1]

    lo_h, hi_h, counts_h, max_abs, bad_p = unpack(stats)
    if bad_p:
        raise ValueError("points must be finite")
    if not self_query:
        qlo_h, qhi_h, qcounts_h, _, bad_q = unpack(stats[7 * nb + 2 :])
        if bad_q:
            raise ValueError("queries must be finite")
    full = [b for b in range(nb) if counts_h[b] > 0]
    # largest squared distance the search can meet: a cloud's box diagonal (with its queries)
    sq_p = max(_sq_diag(lo_h[b], hi_h[b]) for b in full)
    sq_q = sq_p
    if not self_query:
        for b in full:
            if qcounts_h[b] > 0:
                ulo = [min(a, c) for a, c in zip(lo_h[b], qlo_h[b])]
                uhi = [max(a, c) for a, c in zip(hi_h[b], qhi_h[b])]
                sq_q = max(sq_q, _sq_diag(ulo, uhi))
    for name, sq in (("points", sq_p), ("queries", sq_q)):
        if sq > MAX_SQDIST:
            raise ValueError(
                f"{name}: squared distances within a cloud reach {sq:.3g} (box diagonal {math.sqrt(sq):.3g}), "
                f"beyond float32's range ({MAX_SQDIST:.3g}); scale the coordinates down"
            )
    span = math.sqrt(sq_q)
    if 0.0 < span < MIN_SPAN:
        return _scaled_search(points, queries, k, point_batch, query_batch, nb, self_query, groups, span, algorithm)
    if groups is None and algorithm != "grid":
        qcount = counts_h if self_query else qcounts_h
        pairs = sum(counts_h[b] * qcount[b] for b in range(nb))
        if algorithm == "brute" or pairs <= BRUTE_FORCE_PAIRS.get(dev.type, 0.0):
            return _brute_force(points, queries, k, qb32, grouped, counts_h, out_d, out_i)
    rv = 0.0
    for b in full:
        # volume-based spacing guess per cloud; flat/linear clouds get their thin axes padded
        ext = [max(h - l, 0.0) for l, h in zip(lo_h[b], hi_h[b])]
        vol = math.prod(max(e, max(ext) * 1e-3) for e in ext)
        rv = max(rv, (k * vol / (counts_h[b] * (4.0 / 3.0 * math.pi))) ** (1.0 / 3.0))
    g_lo = [min(lo_h[b][c] for b in full) for c in range(3)]
    g_hi = [max(hi_h[b][c] for b in full) for c in range(3)]
    lo, hi = parts[0], parts[1]
    if len(full) < nb:  # empty clouds get lo > hi, which the kernel treats as "nothing to find"
        for b in range(nb):
            if counts_h[b] == 0:
                lo_h[b], hi_h[b] = [1.0] * 3, [-1.0] * 3
        lo = torch.tensor(lo_h, dtype=torch.float32, device=dev)
        hi = torch.tensor(hi_h, dtype=torch.float32, device=dev)
    extent = [b - a for a, b in zip(g_lo, g_hi)]
    scale = max(max(extent), 1e-6 * max_abs, 1e-30)
    r_floor = scale * 1e-6
    abs_pad = 1e-6 * max_abs
    max_cells = max(2 * n, 4096)

    plain = knn_kernel(grouped)
    kernel = knn_kernel(grouped, groups is not None)
    grp = [dummy_i32] * 3 if groups is None else [groups.start, groups.count, groups.members]

    grids = []  # keep every grid alive until the end: freeing one waits for queued device work

    def build(pts: torch.Tensor, clouds: torch.Tensor | None, cell: float) -> wp.HashGrid:
        grid = wp.HashGrid(*_grid_dims(extent, cell, max_cells), device=wpdev)
        grid.build(warray(pts, wp.vec3), cell, groups=None if clouds is None else warray(clouds, wp.int32))
        grids.append(grid)
        return grid

    def search(kern, grid, pts, perm, qs, qb, dim, r0, mode, t_start, qsel, od, oi, hint=None, stride=0):
        launch(
            kern,
            dim=dim,
            inputs=[grid.id, pts, perm, *grp, qs, qb, qsel, lo, hi, dummy_f32 if hint is None else hint,
                    stride, R0_FACTOR, k, r0, GROWTH, abs_pad, mode, t_start],
            outputs=[od, oi],
            device=wpdev,
        )

    def merge_worth(pairs: float) -> bool:
        return groups is None and pairs * pairs > DEDUP_FACTOR * n

    with launch_scope(points) as wpdev:
        cell = max(rv, r_floor)
        grid = build(points, pb32, cell)
        perm = torch.arange(n, dtype=torch.int32, device=dev)
        r_est = cell
        if nq > PILOT_QUERIES:
            # reorder the points by grid cell (memory locality of the candidate loads; the final
            # grid is built on the reordered copy), counting identical neighbours on the way
            order = torch.empty(n, dtype=torch.int32, device=dev)
            p_sorted = torch.empty_like(points)
            g_sorted = torch.empty(n if grouped else 1, dtype=torch.int32, device=dev)
            pairs = torch.zeros(1, dtype=torch.int32, device=dev)
            launch(
                grid_order,
                dim=n,
                inputs=[grid.id, points, pb32 if grouped else dummy_i32, int(grouped)],
                outputs=[order, p_sorted, g_sorted, pairs],
                device=wpdev,
            )
            # host reads are free on the CPU: there, skip the pilot when duplicates take over
            if dev.type == "cpu" and merge_worth(int(pairs)):
                return _merged_search(points, queries, k, point_batch, query_batch, nb, self_query)
            # pilot: exact k-th distances of a fixed, evenly spread sample of queries
            sel = torch.linspace(0, nq - 1, PILOT_QUERIES, device=dev).long().to(torch.int32)
            pd = torch.empty(PILOT_QUERIES, k, dtype=torch.float32, device=dev)
            pi = torch.empty(PILOT_QUERIES, k, dtype=torch.int64, device=dev)
            qsrc, qbsrc = (points, pb32) if self_query else (queries, qb32)
            # (over the grid points themselves: with groups, the k-th distinct distance sizes cells)
            search(plain, grid, points, perm, qsrc, qbsrc if grouped else dummy_i32, PILOT_QUERIES,
                   max(cell * 0.25, r_floor), MODE_SELECTED, 0, sel, pd, pi)
            kth = pd[:, -1]
            med, npairs = torch.stack(  # one host read
                [torch.where(torch.isfinite(kth), kth, math.nan).nanmedian(), pairs[0].float()]
            ).tolist()
            if merge_worth(npairs):
                return _merged_search(points, queries, k, point_batch, query_batch, nb, self_query)
            if math.isfinite(med):
                r_est = max(math.sqrt(med), r_floor)
            perm = order
            points = p_sorted
            if grouped:
                pb32 = g_sorted
            cell = max(r_est * CELL_FACTOR, r_floor)
            grid = build(points, pb32, cell)
        r0 = max(r_est * R0_FACTOR, r_floor)
        if self_query:
            qs, qb, mode = points, (pb32 if grouped else dummy_i32), MODE_GRID_ORDER
        else:
            qs, qb, mode = queries, qb32, MODE_IDENTITY
        hint, stride = None, 0
        if self_query and nq > PILOT_QUERIES:
            # hint pass: exact k-th distance of every HINT_STRIDE-th point of the cell-sorted
            # copy; each query then starts near its own local density, not the global median
            hsel = torch.arange(0, n, HINT_STRIDE, device=dev, dtype=torch.int32)
            hd = torch.empty(hsel.numel(), k, dtype=torch.float32, device=dev)
            hi_ = torch.empty(hsel.numel(), k, dtype=torch.int64, device=dev)
            search(kernel, grid, points, perm, qs, qb, hsel.numel(), r0, MODE_SELECTED, 0, hsel, hd, hi_)
            hint, stride = hd[:, -1].sqrt().contiguous(), HINT_STRIDE
        threads = min(cpu_threads(), 8) if dev.type == "cpu" else 1
        args = (kernel, grid, points, perm, qs, qb)
        if threads > 1 and nq >= 2 * MIN_CHUNK:
            # Warp CPU launches are single-threaded and release the GIL: run chunks in parallel,
            # 4 per thread so that uneven chunks still balance
            load_module(kernel.module, wpdev)
            nchunks = min(4 * threads, max(1, nq // MIN_CHUNK))
            bounds = [nq * c // nchunks for c in range(nchunks + 1)]
            run_pieces(lambda p, b0, n: search(*args, n, r0, mode, b0, dummy_i32, out_d, out_i, hint, stride),
                       [(b0, b1 - b0) for b0, b1 in zip(bounds[:-1], bounds[1:])])
        else:
            search(*args, nq, r0, mode, 0, dummy_i32, out_d, out_i, hint, stride)
    return out_d, out_i


def _merged_search(
    points: torch.Tensor,
    queries: torch.Tensor,
    k: int,
    point_batch: torch.Tensor | None,
    query_batch: torch.Tensor | None,
    nb: int,
    self_query: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`knn_search` over the distinct positions, each standing for its identical points;
    identical self-queries share one answer."""
    reps, rep_batch, groups, inverse = _merge_duplicates(points, point_batch)
    if not self_query:
        return _knn_search(reps, queries, k, rep_batch, query_batch, nb, False, groups)
    d, i = _knn_search(reps, reps, k, rep_batch, rep_batch, nb, True, groups)
    return d[inverse], i[inverse]


def _scaled_search(
    points: torch.Tensor,
    queries: torch.Tensor,
    k: int,
    point_batch: torch.Tensor | None,
    query_batch: torch.Tensor | None,
    nb: int,
    self_query: bool,
    groups: _Groups | None,
    span: float,
    algorithm: KnnAlgorithm,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`knn_search` with the coordinates scaled by the power of two that brings ``span``
    (the largest box diagonal, > 0) into [1, 2): exact, and keeps squared distances out of
    float32's subnormal range. Distances are scaled back with one rounding."""
    s = 1 - math.frexp(span)[1]
    lim = 0.5 * float(torch.finfo(torch.float32).max)
    # Only a cloud at one position (span 0, far out) or the queries of an empty cloud can leave
    # float32's range: clamped, the cloud stays at one position and those rows stay padding.
    ps = (points.double() * 2.0**s).clamp(-lim, lim).float()
    qs = ps if self_query else (queries.double() * 2.0**s).clamp(-lim, lim).float()
    d, i = _knn_search(ps, qs, k, point_batch, query_batch, nb, self_query, groups, algorithm)
    return (d.double() * 2.0 ** (-2 * s)).float(), i


def _brute_force(
    points: torch.Tensor,
    queries: torch.Tensor,
    k: int,
    qb32: torch.Tensor,
    grouped: bool,
    counts: list[float],
    out_d: torch.Tensor,
    out_i: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fill ``out_d`` / ``out_i`` [Q, k] by scanning every point of each query's cloud (points
    sorted by cloud, ``counts`` per cloud); on the CPU the queries split over the threads."""
    ends = torch.tensor(counts, dtype=torch.float64).cumsum(0)
    bounds = torch.cat([ends.new_zeros(1), ends]).to(torch.int32).to(points.device)
    # a thread's piece is worth its start-up from about 1e5 scanned pairs on
    min_rows = max(16, int(1e5 / max(1.0, max(counts))))
    with launch_scope(points) as wpdev:
        launch_split(knn_brute_force, queries.shape[0],
                     [points, bounds[:-1], bounds[1:], queries, qb32, int(grouped), k], [out_d, out_i],
                     wpdev, min_rows)
    return out_d, out_i
