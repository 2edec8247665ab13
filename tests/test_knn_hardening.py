"""kNN hardening: exact duplicates (cost and exactness), huge and tiny coordinates.

References are float64 torch brute force with ties ordered by lower index (a stable sort), never
the code under test. Cases that are quadratic unless duplicates are merged run in a subprocess
with a timeout.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap

import pytest
import torch

from splatkit.geometry import knn

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def reference(points, queries, k, pb=None, qb=None):
    """float64 (sqdist [Q, k], idx [Q, k]): ascending, ties by lower index, padded (inf, -1)."""
    p = points.double()
    d = torch.cat([((q[:, None, :] - p[None]) ** 2).sum(-1) for q in queries.double().split(256)])
    if pb is not None:
        d = d.masked_fill(qb[:, None] != pb[None, :], math.inf)
    if points.shape[0] < k:
        d = torch.cat([d, torch.full((d.shape[0], k - points.shape[0]), math.inf, dtype=d.dtype)], 1)
    ds, order = torch.sort(d, dim=1, stable=True)
    ds, order = ds[:, :k], order[:, :k]
    return ds, order.masked_fill(torch.isinf(ds), -1)


def assert_exact(points, queries, k, sqd, idx, pb=None, qb=None):
    """Bitwise-equal to the reference: for small-integer coordinates float32 distances are exact,
    so every tie (duplicates and equal distances alike) must be ordered by lower index."""
    ds, order = reference(points, queries, k, pb, qb)
    assert torch.equal(idx, order)
    assert torch.equal(sqd.double(), ds)


@pytest.fixture
def merges(monkeypatch):
    """Counts the searches that ran over merged duplicate groups."""
    import splatkit.knn_search as mod

    calls = []
    real = mod._merge_duplicates
    monkeypatch.setattr(mod, "_merge_duplicates", lambda *a: (calls.append(a[0].shape[0]), real(*a))[1])
    return calls


def lattice_with_duplicates(n, g, side=8):
    """[n, 3] points on an integer lattice (many repeated positions and equal distances), a
    third of them at one position."""
    pts = torch.randint(0, side, (n, 3), generator=g).float()
    pts[torch.randperm(n, generator=g)[: n // 3]] = torch.tensor([3.0, 4.0, 2.0])
    return pts


@pytest.mark.parametrize("k", [1, 5, 16, 64])
def test_duplicates_exact_self_and_external(k, merges):
    g = torch.Generator().manual_seed(k)
    pts = lattice_with_duplicates(1500, g)
    d, i = knn(pts, k)
    assert merges, "the duplicate groups were not merged"
    assert_exact(pts, pts, k, d, i)
    queries = torch.cat([torch.randint(-1, 10, (300, 3), generator=g).float(), pts[:100] + 0.5])
    d, i = knn(pts, k, queries)
    assert_exact(pts, queries, k, d, i)


def test_duplicates_batched_never_merge_across_clouds(merges):
    g = torch.Generator().manual_seed(1)
    a = lattice_with_duplicates(900, g, side=5)
    # the same positions in another cloud, a cloud of 5 identical points (fewer than k), an
    # empty cloud, and -0.0 beside 0.0 (one position)
    b = a[torch.randperm(900, generator=g)]
    c = torch.full((5, 3), 3.0)
    z = torch.zeros(400, 3)
    z[::2, 0] = -0.0
    pts = torch.cat([a, b, c, z])
    sizes = torch.tensor([900, 900, 5, 0, 400])
    offsets = torch.cumsum(sizes, 0)
    pb = torch.repeat_interleave(torch.arange(5), sizes)
    k = 12
    d, i = knn(pts, k, offsets=offsets)
    assert merges
    assert_exact(pts, pts, k, d, i, pb, pb)
    qsizes = torch.tensor([200, 100, 30, 10, 60])
    queries = torch.randint(0, 5, (int(qsizes.sum()), 3), generator=g).float()
    qb = torch.repeat_interleave(torch.arange(5), qsizes)
    d, i = knn(pts, k, queries, offsets=offsets, query_offsets=torch.cumsum(qsizes, 0))
    assert_exact(pts, queries, k, d, i, pb, qb)


def test_random_plus_duplicates_matches_brute_force(merges):
    # the case, small: half random, half at one point
    g = torch.Generator().manual_seed(2)
    pts = torch.cat([torch.rand(1500, 3, generator=g), torch.full((1500, 3), 0.5)])
    pts = pts[torch.randperm(3000, generator=g)]
    k = 16
    d, i = knn(pts, k)
    assert merges
    ds, order = reference(pts, pts, k)
    torch.testing.assert_close(d.double(), ds, rtol=1e-5, atol=1e-7)
    # rows whose reference distances are all well separated (or exact zeros) have one answer
    sep = ((ds[:, 1:] - ds[:, :-1]) > 1e-5).all(1) | (ds[:, -1] == 0)
    assert sep.sum() > 1500
    assert torch.equal(i[sep], order[sep])
    group = torch.nonzero((pts == 0.5).all(1)).flatten()
    assert torch.equal(i[group], group[:k].expand(len(group), k))  # lowest indices, ascending
    assert torch.all(d[group] == 0)


def test_duplicates_cost_independent_of_their_number():
    # quadratic in the duplicates without merging (about 20 s each on 2 cores); merged they take
    # tens of milliseconds, far below the bound
    code = """
        import time, torch
        from splatkit.geometry import knn
        torch.set_num_threads(1)
        g = torch.Generator().manual_seed(0)
        knn(torch.rand(2000, 3, generator=g), 16)  # load the kernels
        cases = {
            "random+duplicates": torch.cat([torch.rand(20000, 3, generator=g), torch.full((20000, 3), 0.5)]),
            "identical": torch.full((100000, 3), 0.25),
        }
        for name, pts in cases.items():
            t = time.perf_counter()
            d, i = knn(pts, 16)
            dt = time.perf_counter() - t
            assert dt < 3.0, f"{name}: {dt:.1f} s"
            rows = torch.linspace(0, pts.shape[0] - 1, 64).long()
            ref = torch.cdist(pts[rows].double(), pts.double(), compute_mode="donot_use_mm_for_euclid_dist") ** 2
            ds, order = torch.sort(ref, dim=1, stable=True)
            torch.testing.assert_close(d[rows].double(), ds[:, :16], rtol=1e-5, atol=1e-7)
            sep = ((ds[:, 1:17] - ds[:, :16]) > 1e-5).all(1) | (ds[:, 15] == 0)
            assert sep.sum() > len(rows) // 2 and torch.equal(i[rows][sep], order[sep, :16]), name
            print(name, f"{dt:.3f}s")
    """
    env = dict(os.environ, SPLATKIT_CPU_THREADS="2")
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                       timeout=90, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("scale", [1e20, 1e25, 3e38])
def test_huge_coordinates_rejected(scale):
    g = torch.Generator().manual_seed(3)
    pts = torch.rand(200, 3, generator=g) * scale
    with pytest.raises(ValueError, match="points.*float32"):
        knn(pts, 8)
    # a far query: its squared distances to the cloud overflow, the cloud's own do not
    with pytest.raises(ValueError, match="queries.*float32"):
        knn(torch.rand(200, 3, generator=g), 8, torch.tensor([[scale, 0.0, 0.0]]))
    # clouds of a batch are measured one by one: two far apart, each within range, are fine
    near = torch.rand(300, 3, generator=g)
    pts = torch.cat([near, near * 1e18 + 1e20])
    pb = torch.repeat_interleave(torch.arange(2), 300)
    d, i = knn(pts, 4, offsets=torch.tensor([300, 600]))
    ds, order = reference(pts, pts, 4, pb, pb)
    torch.testing.assert_close(d.double(), ds, rtol=1e-5, atol=1e-6)
    assert torch.equal(i, order)


@pytest.mark.parametrize("scale", [1e18, 1e19])
def test_large_coordinates_below_the_limit_stay_exact(scale):
    g = torch.Generator().manual_seed(4)
    pts = torch.rand(400, 3, generator=g) * scale
    d, i = knn(pts, 8)
    ds, order = reference(pts, pts, 8)
    torch.testing.assert_close(d.double(), ds, rtol=1e-5, atol=0.0)
    assert torch.equal(i, order)
    assert torch.isfinite(d).all()


@pytest.mark.parametrize("scale", [1e-40, 1e-25, 1e-20, 1e-12])
def test_tiny_coordinates_exact(scale):
    # unscaled, the squared distances fall below float32's normal range (to 0 at 1e-25) and the
    # rows would come back in index order
    g = torch.Generator().manual_seed(5)
    pts = (torch.rand(300, 3, generator=g, dtype=torch.float64) * scale).float()
    queries = (torch.rand(400, 3, generator=g, dtype=torch.float64) * scale).float()
    for q in (None, queries):
        qq = pts if q is None else q
        d, i = knn(pts, 8, q)
        ds, order = reference(pts, qq, 8)
        assert torch.equal(i, order)
        # distances: the float32 rounding of the true value (subnormals have fixed spacing)
        torch.testing.assert_close(d, ds.float(), rtol=1e-5, atol=2.0**-149 * 4)
    # a batch beside clouds that must not be scaled out of range: one at a single far position,
    # one empty with far queries
    far = torch.full((5, 3), 1e30)
    d, i = knn(torch.cat([pts, far]), 4, torch.cat([queries[:50], far[:3], -far[:3]]),
               offsets=torch.tensor([300, 305, 305]), query_offsets=torch.tensor([50, 53, 56]))
    ds, order = reference(pts, queries[:50], 4)
    assert torch.equal(i[:50], order)
    assert torch.equal(i[50:53], torch.arange(300, 304).expand(3, 4)) and torch.all(d[50:53] == 0)
    assert torch.all(i[53:] == -1) and torch.isinf(d[53:]).all()
