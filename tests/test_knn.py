"""Exact kNN on the Warp hash grid against torch brute force (cdist + sort), on the CPU device."""

import math
from functools import partial

import pytest
import torch

from splatkit.geometry import knn


def brute_force(points, queries, k, pb=None, qb=None):
    """float64 squared distances, sorted per query; other clouds masked to inf."""
    d = torch.cdist(queries.double(), points.double(), compute_mode="donot_use_mm_for_euclid_dist") ** 2
    if pb is not None:
        d = d.masked_fill(qb[:, None] != pb[None, :], math.inf)
    ds, order = torch.sort(d, dim=1, stable=True)
    return d, ds, order


def assert_knn_exact(points, queries, k, sqd, idx, pb=None, qb=None, tol=1e-5):
    q = queries.shape[0]
    assert sqd.shape == (q, k) and idx.shape == (q, k)
    assert sqd.dtype == torch.float32 and idx.dtype == torch.int64
    full, ref_sorted, ref_order = brute_force(points, queries, k, pb, qb)
    n = points.shape[0]
    scale = tol * max(1.0, float(points.abs().max()) ** 2)
    # ascending rows
    assert torch.all(sqd[:, 1:] >= sqd[:, :-1])
    # padding exactly where the cloud has fewer than k points
    avail = torch.isfinite(full).sum(1) if n else torch.zeros(q, dtype=torch.long)
    pad = torch.arange(k)[None, :] >= avail[:, None]
    assert torch.equal(idx == -1, pad)
    assert torch.all(torch.isinf(sqd[pad])) and torch.all(torch.isfinite(sqd[~pad]))
    if n == 0:
        return
    # distances equal the brute-force order statistics
    ref_k = ref_sorted[:, :k] if n >= k else torch.cat([ref_sorted, torch.full((q, k - n), math.inf, dtype=torch.float64)], 1)
    torch.testing.assert_close(sqd[~pad].double(), ref_k[~pad], atol=scale, rtol=1e-5)
    # every returned index is a distinct, same-cloud point at the reported distance
    safe = idx.clamp_min(0)
    true_d = torch.gather(full, 1, safe)
    torch.testing.assert_close(true_d[~pad], sqd[~pad].double(), atol=scale, rtol=1e-5)
    rows = torch.sort(safe.masked_fill(pad, -1), 1).values
    dup = (rows[:, 1:] == rows[:, :-1]) & (rows[:, 1:] >= 0)
    assert not dup.any(), "duplicate neighbour in a row"
    # where the k-th and (k+1)-th distances are well separated the index set is unique
    if n > k:
        gap = (ref_sorted[:, k] - ref_sorted[:, k - 1]) > 10 * scale
        got = torch.sort(idx[gap], 1).values
        want = torch.sort(ref_order[gap, :k], 1).values
        assert torch.equal(got, want)


@pytest.fixture(params=["grid", "brute"])
def search(request):
    """knn with each algorithm: the tests below hold for both."""
    return partial(knn, algorithm=request.param)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def clustered(n, g):
    centers = torch.rand(6, 3, generator=g) * 4.0
    which = torch.randint(0, 6, (n,), generator=g)
    pts = centers[which] + 0.01 * torch.randn(n, 3, generator=g)
    pts[:5] = torch.rand(5, 3, generator=g) * 40.0 - 20.0  # far outliers
    return pts


@pytest.mark.parametrize("k", [1, 8, 16, 64])
def test_random_self_and_external_queries(k, search):
    g = _gen(k)
    pts = torch.rand(3000, 3, generator=g)
    d, i = search(pts, k)
    assert_knn_exact(pts, pts, k, d, i)
    assert torch.all(d[:, 0] == 0)
    assert torch.all(i[:, 0] == torch.arange(3000))  # no duplicates: self comes first
    queries = torch.rand(700, 3, generator=g) * 1.4 - 0.2  # some outside the cloud's box
    d, i = search(pts, k, queries)
    assert_knn_exact(pts, queries, k, d, i)


def test_clustered_with_outliers(search):
    g = _gen(1)
    pts = clustered(4000, g)
    d, i = search(pts, 16)
    assert_knn_exact(pts, pts, 16, d, i)
    queries = torch.rand(300, 3, generator=g) * 10.0 - 3.0
    d, i = search(pts, 12, queries)
    assert_knn_exact(pts, queries, 12, d, i)


def test_duplicate_points_ties_by_index(search):
    g = _gen(2)
    base = torch.rand(200, 3, generator=g)
    pts = base.repeat(6, 1)  # every position six times
    d, i = search(pts, 8)
    assert_knn_exact(pts, pts, 8, d, i)
    # the six copies (distance 0) come first, in increasing index order
    assert torch.all(d[:, :6] == 0)
    copies = torch.arange(200)[:, None] + 200 * torch.arange(6)[None, :]
    assert torch.equal(i[:200, :6], copies)


@pytest.mark.parametrize("shape", ["plane", "line", "tilted_plane", "identical", "single"])
def test_degenerate_clouds(shape, search):
    g = _gen(3)
    n = 1500
    if shape == "plane":
        pts = torch.rand(n, 3, generator=g)
        pts[:, 2] = 0.25
    elif shape == "line":
        t = torch.rand(n, 1, generator=g)
        pts = torch.tensor([[0.1, 0.2, 0.3]]) + t * torch.tensor([[1.0, -2.0, 0.5]])
    elif shape == "tilted_plane":
        uv = torch.rand(n, 2, generator=g)
        pts = uv[:, :1] * torch.tensor([[1.0, 1.0, 0.0]]) + uv[:, 1:] * torch.tensor([[0.0, 1.0, 1.0]])
    elif shape == "identical":
        pts = torch.full((50, 3), 0.7)
    else:
        pts = torch.tensor([[0.3, -0.2, 5.0]])
    k = 10
    d, i = search(pts, k)
    assert_knn_exact(pts, pts, k, d, i)
    queries = torch.rand(100, 3, generator=g) * 2.0 - 0.5
    d, i = search(pts, k, queries)
    assert_knn_exact(pts, queries, k, d, i)
    if shape == "single":
        assert torch.all(i[:, 0] == 0) and torch.all(i[:, 1:] == -1)
        assert torch.all(torch.isinf(d[:, 1:]))


def test_far_from_origin(search):
    g = _gen(4)
    pts = torch.rand(2000, 3, generator=g) * 0.5 + torch.tensor([1000.0, -2000.0, 500.0])
    d, i = search(pts, 8)
    assert_knn_exact(pts, pts, 8, d, i, tol=1e-4)


def test_batched_never_cross_clouds_and_pad(search):
    g = _gen(5)
    sizes = [700, 3, 0, 1200, 1]  # includes a cloud smaller than k, an empty one, a single point
    offsets = torch.cumsum(torch.tensor(sizes), 0)
    # overlapping clouds: all in the same unit box, so crossing would be easy
    pts = torch.rand(int(offsets[-1]), 3, generator=g)
    pb = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    k = 8
    d, i = search(pts, k, offsets=offsets)
    assert_knn_exact(pts, pts, k, d, i, pb, pb)
    valid = i >= 0
    assert torch.all(pb[i.clamp_min(0)][valid] == pb[:, None].expand(-1, k)[valid])
    # the 3-point cloud: 3 neighbours, 5 padded columns
    rows = torch.nonzero(pb == 1).flatten()
    assert torch.all(i[rows, 3:] == -1) and torch.all(torch.isinf(d[rows, 3:]))

    qsizes = [50, 20, 10, 0, 5]
    qoff = torch.cumsum(torch.tensor(qsizes), 0)
    queries = torch.rand(int(qoff[-1]), 3, generator=g)
    qb = torch.repeat_interleave(torch.arange(len(qsizes)), torch.tensor(qsizes))
    d, i = search(pts, k, queries, offsets=offsets, query_offsets=qoff)
    assert_knn_exact(pts, queries, k, d, i, pb, qb)
    empty_rows = torch.nonzero(qb == 2).flatten()  # queries of the empty cloud
    assert torch.all(i[empty_rows] == -1)


def test_batched_equals_per_cloud_runs(search):
    g = _gen(6)
    a, b = torch.rand(900, 3, generator=g), torch.rand(600, 3, generator=g) * 0.5
    pts = torch.cat([a, b])
    d, i = search(pts, 16, offsets=torch.tensor([900, 1500]))
    da, ia = search(a, 16)
    db, ib = search(b, 16)
    assert torch.equal(d, torch.cat([da, db]))
    assert torch.equal(i, torch.cat([ia, ib + 900]))


def test_large_cloud_uses_pilot_and_threads(monkeypatch):
    # big enough for the pilot estimate, the grid rebuild and the threaded CPU chunks
    import splatkit._warp as glue

    monkeypatch.setenv("SPLATKIT_CPU_THREADS", "3")  # threaded chunks whatever the machine has
    pieces = []
    run = glue.run_pieces
    monkeypatch.setattr("splatkit.knn_search.run_pieces", lambda f, p: (pieces.extend(p), run(f, p)))
    g = _gen(7)
    a = torch.randn(12000, 3, generator=g)
    a = a / a.norm(dim=1, keepdim=True)  # a sphere surface: density unlike the box volume
    pts = torch.cat([a, torch.rand(8000, 3, generator=g) * torch.tensor([[2.0, 2.0, 0.0]])])
    d, i = knn(pts, 16)
    assert len(pieces) > 1 and sum(n for _, n in pieces) == 20000  # the chunks cover every query once
    sub = torch.arange(0, 20000, 7)
    assert_knn_exact(pts, pts[sub], 16, d[sub], i[sub])


def test_brute_force_and_grid_rows_are_identical():
    # same arithmetic and tie rule: the algorithms agree bit for bit, batched, external queries,
    # duplicates and clouds smaller than k included, and "auto" returns one of them (each
    # algorithm is checked against the float64 brute force by the tests above)
    g = _gen(11)
    pts = torch.cat([clustered(1500, g), torch.rand(500, 3, generator=g)])
    pts[100:140] = pts[7]  # a pile of identical points
    sd, si = knn(pts, 7, algorithm="brute")
    assert_knn_exact(pts, pts, 7, sd, si)  # and against the float64 reference here too
    offsets = torch.tensor([1500, 1504, 2000])
    queries = torch.rand(90, 3, generator=g) * 5.0
    qoff = torch.tensor([30, 60, 90])
    for kw in [dict(), dict(offsets=offsets), dict(queries=queries, offsets=offsets, query_offsets=qoff)]:
        for k in (1, 7, 32):
            rows = [knn(pts, k, algorithm=a, **kw) for a in ("grid", "brute", "auto")]
            for d, i in rows[1:]:
                assert torch.equal(d, rows[0][0]) and torch.equal(i, rows[0][1])


def test_float64_input_and_empty():
    pts = torch.rand(100, 3, dtype=torch.float64, generator=_gen(8))
    d, i = knn(pts, 4)
    assert_knn_exact(pts, pts, 4, d, i)
    d, i = knn(pts, 4, torch.zeros(0, 3))
    assert d.shape == (0, 4) and i.shape == (0, 4)
    d, i = knn(torch.zeros(0, 3), 3, torch.rand(5, 3))
    assert torch.all(i == -1) and torch.all(torch.isinf(d))


def test_bad_input():
    p = torch.rand(10, 3)
    with pytest.raises(ValueError, match="k"):
        knn(p, 0)
    with pytest.raises(ValueError, match="k"):
        knn(p, 65)
    with pytest.raises(ValueError, match="points"):
        knn(p[:, :2], 3)
    with pytest.raises(ValueError, match="queries"):
        knn(p, 3, torch.rand(4, 2))
    with pytest.raises(ValueError, match="query_offsets"):
        knn(p, 3, torch.rand(4, 3), offsets=torch.tensor([5, 10]))
    with pytest.raises(ValueError, match="offsets"):
        knn(p, 3, offsets=torch.tensor([5, 9]))
    with pytest.raises(ValueError, match="finite"):
        knn(torch.tensor([[0.0, 0.0, float("nan")]]), 1)
    with pytest.raises(ValueError, match="algorithm"):
        knn(p, 3, algorithm="kdtree")
    with pytest.raises(ValueError, match="finite"):  # validated whichever algorithm runs
        knn(torch.tensor([[0.0, 0.0, float("inf")]]), 1, algorithm="brute")


def test_cloud_stats_warp_and_torch_paths_agree():
    # CPU uses the Warp pass, CUDA the torch reductions: both must give the same setup numbers
    from splatkit.knn_search import cloud_stats

    g = _gen(9)
    pts = torch.rand(500, 3, generator=g) * 4.0 - 2.0
    pts[17, 1] = float("nan")
    pts[40] = float("inf")
    batch = torch.repeat_interleave(torch.arange(4), torch.tensor([100, 0, 300, 100])).to(torch.int32)
    for b, nb in [(batch, 4), (None, 1)]:
        a = cloud_stats(pts, b, nb, use_warp=True)
        t = cloud_stats(pts, b, nb, use_warp=False)
        for x, y in zip(a, t):
            assert torch.equal(x, y)
    lo, hi, counts, flags = cloud_stats(pts, batch, 4, use_warp=True)
    assert counts.tolist() == [100, 0, 300, 100]
    assert torch.isinf(lo[1]).all() and torch.isinf(hi[1]).all()
    fin = torch.isfinite(pts).all(1)
    assert flags[1] == 2 and flags[0] == pts[fin].abs().max()
    torch.testing.assert_close(lo[0], pts[:100][fin[:100]].min(0).values)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_brute_force_batched_and_large():
    g = _gen(10)
    pts = clustered(6000, g)
    offsets = torch.tensor([2500, 2503, 6000])
    pb = torch.repeat_interleave(torch.arange(3), torch.tensor([2500, 3, 3497]))
    queries = torch.rand(500, 3, generator=g) * 4.0
    qoff = torch.tensor([200, 300, 500])
    qb = torch.repeat_interleave(torch.arange(3), torch.tensor([200, 100, 200]))
    for algorithm in ("grid", "brute"):
        d, i = knn(pts.cuda(), 16, offsets=offsets.cuda(), algorithm=algorithm)
        assert d.is_cuda and i.is_cuda
        assert_knn_exact(pts, pts, 16, d.cpu(), i.cpu(), pb, pb)
        d, i = knn(pts.cuda(), 8, queries.cuda(), offsets=offsets.cuda(), query_offsets=qoff.cuda(),
                   algorithm=algorithm)
        assert_knn_exact(pts, queries, 8, d.cpu(), i.cpu(), pb, qb)
    big = torch.rand(300_000, 3, generator=g)
    d, i = knn(big.cuda(), 32)
    sub = torch.arange(0, 300_000, 997)
    assert_knn_exact(big, big[sub], 32, d[sub].cpu(), i[sub].cpu())
