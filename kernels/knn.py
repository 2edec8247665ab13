"""Warp kernels of the exact kNN search on a ``HashGrid`` (the search itself is
``splatkit.knn_search``).

One thread per query. Each thread enumerates the grid cells overlapping a cube of half-width
``r`` (plus a float-rounding pad) around its query and keeps, in its output row, the k best
candidates with distance <= r (insertion sort; ties broken by lower point index, so results do
not depend on traversal order). Once at least k candidates lie within r the row is exact: every
point that was not enumerated is farther than r. Otherwise r grows (by the factor the count
predicts, clamped to [growth, 4]) and the traversal repeats, adding only the new shell. A query
stops growing once r covers its whole cloud (the farthest corner of the cloud's bounding box);
rows that still hold fewer than k neighbours are padded with (inf, -1). In the ``multi`` variant
a grid point stands for a group of identical points. The kernels do not depend on k at compile
time: one compile serves every k.
"""


from __future__ import annotations

import warp as wp

# The grid's cell indices are computed in float32 by Warp; pad the enumeration cube a little
# so that a point whose exact distance is <= r can never fall just outside it.
REL_PAD = 1.0e-5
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
def _offer(
    out_d: wp.array2d(dtype=wp.float32),
    out_i: wp.array2d(dtype=wp.int64),
    row: int,
    count: int,
    k: int,
    d: float,
    j: wp.int64,
    worst: float,
    worst_j: wp.int64,
):
    """Offer candidate (d, j) to the row holding ``count`` of k, whose worst entry is (worst,
    worst_j) once full: (count, worst, worst_j, 1) after inserting it where it ranks (distance,
    then lower index) among the best k, else the row unchanged and 0."""
    if count < k or d < worst or (d == worst and j < worst_j):
        count = _topk_insert(out_d, out_i, row, count, k, d, j)
        if count == k:
            worst = out_d[row, k - 1]
            worst_j = out_i[row, k - 1]
        return count, worst, worst_j, int(1)
    return count, worst, worst_j, int(0)


@wp.func
def _pad_row(out_d: wp.array2d(dtype=wp.float32), out_i: wp.array2d(dtype=wp.int64), row: int, count: int, k: int):
    """Columns count.. of a row that found fewer than k neighbours: (inf, -1)."""
    for s in range(count, k):
        out_d[row, s] = wp.inf
        out_i[row, s] = wp.int64(-1)


@wp.func
def _cloud_reach(q: wp.vec3, lo: wp.vec3, hi: wp.vec3):
    """Largest distance from q to any point of the box [lo, hi]."""
    dx = wp.max(wp.abs(q[0] - lo[0]), wp.abs(q[0] - hi[0]))
    dy = wp.max(wp.abs(q[1] - lo[1]), wp.abs(q[1] - hi[1]))
    dz = wp.max(wp.abs(q[2] - lo[2]), wp.abs(q[2] - hi[2]))
    return wp.sqrt(dx * dx + dy * dy + dz * dz)


def _make_knn_kernel(grouped: bool, multi: bool):
    """The kNN kernel over a flat or grouped (batched) grid; with ``multi`` grid point j stands
    for the ``grp_count[perm[j]]`` identical points ``members[grp_start[perm[j]]:][:count]``
    (caller's indices, ascending), else for the one point ``perm[j]``."""

    # (the multi variants in modules of their own: only inputs with duplicates compile them)
    @wp.kernel(
        name=f"knn_hashgrid_{'grouped' if grouped else 'flat'}{'_multi' if multi else ''}",
        enable_backward=False,
        module="unique" if multi else None,
    )
    def knn_hashgrid(
        grid: wp.uint64,
        points: wp.array(dtype=wp.vec3),
        perm: wp.array(dtype=wp.int32),
        grp_start: wp.array(dtype=wp.int32),
        grp_count: wp.array(dtype=wp.int32),
        members: wp.array(dtype=wp.int32),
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
        reach = _cloud_reach(q, lo, hi) * (1.0 + REL_PAD)
        if lo[0] > hi[0]:  # empty cloud: nothing to find
            reach = -1.0
        while reach >= 0.0:
            r2 = r * r
            pad = r * REL_PAD + abs_pad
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
                    if wp.static(multi):
                        # the group's members share d and ascend: at most k of them can enter
                        # the row, and once one is refused so is every later one
                        g = perm[j]
                        c = grp_count[g]
                        s0 = grp_start[g]
                        within += c
                        for s in range(wp.min(c, k)):
                            count, worst, worst_j, taken = _offer(out_d, out_i, row, count, k, d,
                                                                  wp.int64(members[s0 + s]), worst, worst_j)
                            if taken == 0:
                                break
                    else:
                        within += 1
                        count, worst, worst_j, taken = _offer(out_d, out_i, row, count, k, d, wp.int64(perm[j]),
                                                              worst, worst_j)
            if within >= k or r >= reach:
                break
            # grow towards the radius the count predicts (surface-like density, ~ r^2), at
            # least by `growth`, at most 4x
            f = wp.sqrt(float(k) / float(wp.max(within, 1))) * 1.1
            r2_prev = r2
            r = wp.min(r * wp.clamp(f, growth, 4.0), wp.max(reach, r * growth))
        _pad_row(out_d, out_i, row, count, k)

    return knn_hashgrid


@wp.kernel(enable_backward=False)
def knn_brute_force(
    points: wp.array(dtype=wp.vec3),
    cloud_start: wp.array(dtype=wp.int32),
    cloud_end: wp.array(dtype=wp.int32),
    queries: wp.array(dtype=wp.vec3),
    query_batch: wp.array(dtype=wp.int32),
    grouped: int,
    k: int,
    t_start: int,
    out_d: wp.array2d(dtype=wp.float32),
    out_i: wp.array2d(dtype=wp.int64),
):
    """Exact kNN by scanning every point of the query's cloud (points sorted by cloud: cloud b
    is ``points[cloud_start[b]:cloud_end[b]]``). Thread t answers query ``t_start + t``.

    The distances are the grid kernel's (same arithmetic) and the scan ascends, so ties keep the
    lower index and the rows equal the grid search's bit for bit. Fewer than k points: padded
    with (inf, -1).
    """
    t = wp.tid() + t_start
    q = queries[t]
    b = int(0)
    if grouped != 0:
        b = query_batch[t]
    count = int(0)
    worst = float(wp.inf)
    worst_j = wp.int64(0)
    for j in range(cloud_start[b], cloud_end[b]):
        d = wp.length_sq(points[j] - q)
        count, worst, worst_j, taken = _offer(out_d, out_i, t, count, k, d, wp.int64(j), worst, worst_j)
    _pad_row(out_d, out_i, t, count, k)


@wp.kernel(enable_backward=False)
def grid_order(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    groups: wp.array(dtype=wp.int32),
    grouped: int,
    order: wp.array(dtype=wp.int32),
    points_sorted: wp.array(dtype=wp.vec3),
    groups_sorted: wp.array(dtype=wp.int32),
    dup_pairs: wp.array(dtype=wp.int32),
):
    """Copy the points (and groups) into the grid's cell-sorted order; order[t] = source index.

    dup_pairs[0] (zeroed by the caller) counts the neighbours in that order that are identical
    (same position and group). The order is stable within a cell, so a group of m identical
    points gives at least m - 1 - (other points of its cell) pairs.
    """
    t = wp.tid()
    i = wp.hash_grid_point_id(grid, t)
    order[t] = i
    p = points[i]
    points_sorted[t] = p
    if grouped != 0:
        groups_sorted[t] = groups[i]
    if t > 0:
        i0 = wp.hash_grid_point_id(grid, t - 1)
        p0 = points[i0]
        if p0[0] == p[0] and p0[1] == p[1] and p0[2] == p[2]:
            if grouped == 0 or groups[i0] == groups[i]:
                wp.atomic_add(dup_pairs, 0, 1)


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


_KNN_KERNELS = {(g, m): _make_knn_kernel(g, m) for g in (False, True) for m in (False, True)}


def knn_kernel(grouped: bool, multi: bool = False) -> wp.Kernel:
    """The kNN kernel for a grouped (batched) or a flat grid, over single points or, with
    ``multi``, over groups of identical points."""
    return _KNN_KERNELS[grouped, multi]
