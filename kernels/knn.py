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

import torch
import warp as wp

from splatkit._warp import cpu_threads, launch, launch_scope, run_pieces, warray

# Tuning (measured with benchmarks/knn.py on the CPU): cell width and first radius relative to
# the median k-th neighbour distance of a pilot sample, and the least growth of a retry.
CELL_FACTOR = 1.6
R0_FACTOR = 1.15
GROWTH = 1.5
PILOT_QUERIES = 256
HINT_STRIDE = 32  # self-queries: one hint query per this many points of the sorted copy
MIN_CHUNK = 8192  # queries per CPU thread chunk below which threading does not pay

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
        hint: wp.array(dtype=wp.float32),
        hint_stride: int,
        hint_scale: float,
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
        if hint_stride > 0:
            # start from the k-th distance of a nearby query (same stretch of cell order)
            h = hint[qi / hint_stride]
            if h < wp.inf:
                r = wp.max(h * hint_scale, 0.1 * r0)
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
def grid_order(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    grouped: int,
    order: wp.array(dtype=wp.int32),
    points_sorted: wp.array(dtype=wp.vec3),
    groups_sorted: wp.array(dtype=wp.int32),
):
    """Copy the points (and groups) into the grid's cell-sorted order; order[t] = source index."""
    t = wp.tid()
    i = wp.hash_grid_point_id(grid, t)
    order[t] = i
    points_sorted[t] = points[i]
    if grouped != 0:
        groups_sorted[t] = groups[i]


@wp.kernel(enable_backward=False)
def cloud_stats_kernel(
    points: wp.array(dtype=wp.vec3),
    batch: wp.array(dtype=wp.int32),
    grouped: int,
    lo: wp.array2d(dtype=wp.float32),
    hi: wp.array2d(dtype=wp.float32),
    count: wp.array(dtype=wp.int32),
    flags: wp.array(dtype=wp.float32),
):
    """Per-cloud bounding boxes and sizes, the largest |coordinate| and a finiteness flag.

    lo/hi start at +inf/-inf, count and flags at 0; flags = [max |coordinate|, non-finite count].
    (One Warp pass: many small torch reductions cost more than the search on small clouds.)
    """
    i = wp.tid()
    p = points[i]
    b = int(0)
    if grouped != 0:
        b = batch[i]
    if wp.isfinite(p):
        for c in range(3):
            wp.atomic_min(lo, b, c, p[c])
            wp.atomic_max(hi, b, c, p[c])
        wp.atomic_max(flags, 0, wp.max(wp.max(wp.abs(p[0]), wp.abs(p[1])), wp.abs(p[2])))
    else:
        wp.atomic_add(flags, 1, 1.0)
    wp.atomic_add(count, b, 1)


knn_hashgrid_flat = _make_knn_kernel(False)
knn_hashgrid_grouped = _make_knn_kernel(True)


def knn_kernel(grouped: bool) -> wp.Kernel:
    """The kNN kernel for a grouped (batched) or a flat grid."""
    return knn_hashgrid_grouped if grouped else knn_hashgrid_flat


# ------------------------------------------------------------------------------------------
# launcher (torch in, torch out)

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
        lo, hi, counts, flags = cloud_stats(points, pb32, nb)
        qflags = flags if self_query else cloud_stats(queries, None, 1)[3]
    # the one host read of the setup: [B, 3] boxes, [B] counts, flags (B is small)
    # (read as a Python list: on a CUDA host, torch's CPU ops on these tiny tensors cost more
    # than the whole search)
    stats = torch.cat([lo.flatten(), hi.flatten(), counts.float(), flags, qflags]).tolist()
    lo_h = [stats[3 * b : 3 * b + 3] for b in range(nb)]
    hi_h = [stats[3 * (nb + b) : 3 * (nb + b) + 3] for b in range(nb)]
    counts_h = stats[6 * nb : 7 * nb]
    max_abs, bad_p, bad_q = stats[7 * nb], stats[7 * nb + 1], stats[7 * nb + 3]
    if bad_p:
        raise ValueError("points must be finite")
    if bad_q:
        raise ValueError("queries must be finite")
    full = [b for b in range(nb) if counts_h[b] > 0]
    rv = 0.0
    for b in full:
        # volume-based spacing guess per cloud; flat/linear clouds get their thin axes padded
        ext = [max(h - l, 0.0) for l, h in zip(lo_h[b], hi_h[b])]
        vol = math.prod(max(e, max(ext) * 1e-3) for e in ext)
        rv = max(rv, (k * vol / (counts_h[b] * (4.0 / 3.0 * math.pi))) ** (1.0 / 3.0))
    g_lo = [min(lo_h[b][c] for b in full) for c in range(3)]
    g_hi = [max(hi_h[b][c] for b in full) for c in range(3)]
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

    kernel = knn_kernel(grouped)

    grids = []  # keep every grid alive until the end: freeing one waits for queued device work

    def build(pts: torch.Tensor, groups: torch.Tensor | None, cell: float) -> wp.HashGrid:
        grid = wp.HashGrid(*_grid_dims(extent, cell, max_cells), device=wpdev)
        grid.build(warray(pts, wp.vec3), cell, groups=None if groups is None else warray(groups, wp.int32))
        grids.append(grid)
        return grid

    def search(grid, pts, perm, qs, qb, dim, r0, mode, t_start, qsel, od, oi, hint=None, stride=0):
        launch(
            kernel,
            dim=dim,
            inputs=[grid.id, pts, perm, qs, qb, qsel, lo, hi, dummy_f32 if hint is None else hint,
                    stride, R0_FACTOR, k, r0, GROWTH, abs_pad, mode, t_start],
            outputs=[od, oi],
            device=wpdev,
        )

    with launch_scope(points) as wpdev:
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
            search(grid, points, perm, qsrc, qbsrc if grouped else dummy_i32, PILOT_QUERIES,
                   max(cell * 0.25, r_floor), MODE_SELECTED, 0, sel, pd, pi)
            kth = pd[:, -1]
            med = float(torch.where(torch.isfinite(kth), kth, math.nan).nanmedian())  # one host read
            if math.isfinite(med):
                r_est = max(math.sqrt(med), r_floor)
            # reorder the points by grid cell (memory locality of the candidate loads), then
            # build the final grid on the reordered copy
            perm = torch.empty(n, dtype=torch.int32, device=dev)
            p_sorted = torch.empty_like(points)
            g_sorted = torch.empty(n if grouped else 1, dtype=torch.int32, device=dev)
            launch(
                grid_order,
                dim=n,
                inputs=[grid.id, points, pb32 if grouped else dummy_i32, int(grouped)],
                outputs=[perm, p_sorted, g_sorted],
                device=wpdev,
            )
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
            search(grid, points, perm, qs, qb, hsel.numel(), r0, MODE_SELECTED, 0, hsel, hd, hi_)
            hint, stride = hd[:, -1].sqrt().contiguous(), HINT_STRIDE
        threads = min(cpu_threads(), 8) if dev.type == "cpu" else 1
        args = (grid, points, perm, qs, qb)
        if threads > 1 and nq >= 2 * MIN_CHUNK:
            # Warp CPU launches are single-threaded and release the GIL: run chunks in parallel,
            # 4 per thread so that uneven chunks still balance
            wp.load_module(kernel.module, device=wpdev)
            nchunks = min(4 * threads, max(1, nq // MIN_CHUNK))
            bounds = [nq * c // nchunks for c in range(nchunks + 1)]
            run_pieces(lambda p, b0, n: search(*args, n, r0, mode, b0, dummy_i32, out_d, out_i, hint, stride),
                       [(b0, b1 - b0) for b0, b1 in zip(bounds[:-1], bounds[1:])])
        else:
            search(*args, nq, r0, mode, 0, dummy_i32, out_d, out_i, hint, stride)
    return out_d, out_i
