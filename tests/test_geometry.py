"""Geometry helpers: curve codes, voxel downsampling, normals / frames, neighbour distances."""

import itertools

import pytest
import torch

from splatkit.geometry import curve_codes, voxel_downsample


# ------------------------------------------------------------------ references (plain Python ints)


def ref_morton(c, depth):
    """Bit-by-bit interleave: bit i of c[0] -> 3i+2, of c[1] -> 3i+1, of c[2] -> 3i."""
    code = 0
    for i in range(depth):
        for axis in range(3):
            code |= ((c[axis] >> i) & 1) << (3 * i + 2 - axis)
    return code


def ref_hilbert(c, depth):
    """Skilling's AxesToTranspose followed by his separate Gray-encode step, one point at a time."""
    x = list(c)
    m = 1 << (depth - 1)
    q = m
    while q > 1:  # inverse undo
        p = q - 1
        for i in range(3):
            if x[i] & q:
                x[0] ^= p
            else:
                t = (x[0] ^ x[i]) & p
                x[0] ^= t
                x[i] ^= t
        q >>= 1
    for i in range(1, 3):  # Gray encode
        x[i] ^= x[i - 1]
    t = 0
    q = m
    while q > 1:
        if x[2] & q:
            t ^= q - 1
        q >>= 1
    x = [v ^ t for v in x]
    # transpose -> integer, most significant bit of x[0] first
    h = 0
    for b in range(depth - 1, -1, -1):
        for i in range(3):
            h = (h << 1) | ((x[i] >> b) & 1)
    return h


def _ref_codes(g, order, depth):
    rows = g.tolist()
    if order.endswith("-trans"):
        rows = [[r[1], r[0], r[2]] for r in rows]
    f = ref_morton if order.startswith("z") else ref_hilbert
    return torch.tensor([f(r, depth) for r in rows], dtype=torch.long)


@pytest.mark.parametrize("order", ["z", "z-trans", "hilbert", "hilbert-trans"])
@pytest.mark.parametrize("depth", [1, 5, 16, 21])
def test_curve_codes_match_reference(order, depth):
    gen = torch.Generator().manual_seed(depth)
    g = torch.randint(0, 1 << depth, (300, 3), generator=gen)
    g[0] = 0
    g[1] = (1 << depth) - 1
    codes = curve_codes(g, order, depth=depth)
    assert codes.dtype == torch.int64
    assert torch.equal(codes, _ref_codes(g, order, depth))


@pytest.mark.parametrize("order", ["z", "hilbert", "hilbert-trans"])
def test_curve_codes_bijective_and_hilbert_adjacent(order):
    depth = 3
    g = torch.tensor(list(itertools.product(range(8), repeat=3)))
    codes = curve_codes(g, order, depth=depth)
    # a bijection of the 8^3 cube onto [0, 512)
    assert torch.equal(codes.sort().values, torch.arange(512))
    if order.startswith("hilbert"):
        walk = g[codes.argsort()]
        steps = (walk[1:] - walk[:-1]).abs().sum(1)
        assert torch.all(steps == 1)  # consecutive Hilbert cells are face neighbours


def test_curve_codes_batch_prefix_sort_and_inverse():
    gen = torch.Generator().manual_seed(0)
    n, depth = 500, 10
    g = torch.randint(0, 1 << depth, (n, 3), generator=gen)
    batch = torch.randint(0, 4, (n,), generator=gen).sort().values
    for order in ["z", "hilbert"]:
        plain = curve_codes(g, order, depth=depth)
        codes = curve_codes(g, order, depth=depth, batch=batch)
        assert torch.equal(codes >> (3 * depth), batch)
        assert torch.equal(codes & ((1 << (3 * depth)) - 1), plain)
        perm = torch.argsort(codes)
        inverse = torch.empty_like(perm)
        inverse[perm] = torch.arange(n)
        assert torch.equal(torch.sort(perm).values, torch.arange(n))
        assert torch.equal(perm[inverse], torch.arange(n))
        assert torch.equal(codes[perm][inverse], codes)
        assert torch.all(codes[perm][1:] >= codes[perm][:-1])
        assert torch.all(batch[perm][1:] >= batch[perm][:-1])


def test_curve_codes_bad_input():
    g = torch.zeros(4, 3, dtype=torch.long)
    with pytest.raises(ValueError, match="order"):
        curve_codes(g, "peano")
    with pytest.raises(ValueError, match="grid_coord"):
        curve_codes(g.float(), "z")
    with pytest.raises(ValueError, match="grid_coord"):
        curve_codes(g - 1, "z")
    with pytest.raises(ValueError, match="grid_coord"):
        curve_codes(g + 16, "z", depth=4)
    with pytest.raises(ValueError, match="depth"):
        curve_codes(g, "z", depth=22)
    with pytest.raises(ValueError, match="batch"):
        curve_codes(g, "z", batch=torch.zeros(3, dtype=torch.long))


# ------------------------------------------------------------------ voxel downsampling


def _ref_voxel(points, voxel_size, features, batch):
    """torch.unique over (batch, voxel) rows, loops per voxel for the reductions."""
    vox = torch.floor(points.double() / voxel_size).long()
    rows = torch.cat([batch[:, None], vox], 1)
    uniq, inverse = torch.unique(rows, dim=0, return_inverse=True)  # lexicographic order
    m = uniq.shape[0]
    pts = torch.stack([points[inverse == v].double().mean(0) for v in range(m)])
    mean = torch.stack([features[inverse == v].double().mean(0) for v in range(m)])
    mx = torch.stack([features[inverse == v].max(0).values for v in range(m)])
    first = torch.stack([features[torch.nonzero(inverse == v)[0, 0]] for v in range(m)])
    return pts, mean, mx, first, inverse, uniq[:, 0]


@pytest.mark.parametrize("batched", [False, True])
def test_voxel_downsample_matches_unique_reference(batched):
    gen = torch.Generator().manual_seed(3)
    n = 600
    points = torch.rand(n, 3, generator=gen) * 2.0 - 0.7  # negative coordinates too
    features = torch.randn(n, 5, generator=gen)
    offsets = torch.tensor([150, 150, 420, n]) if batched else None  # includes an empty cloud
    batch = (
        torch.repeat_interleave(torch.arange(4), torch.diff(offsets, prepend=torch.zeros(1, dtype=torch.long)))
        if batched
        else torch.zeros(n, dtype=torch.long)
    )
    vs = 0.37
    ref_pts, ref_mean, ref_max, ref_first, ref_inv, ref_b = _ref_voxel(points, vs, features, batch)
    for reduce, ref_f in [("mean", ref_mean), ("max", ref_max), ("first", ref_first)]:
        out = voxel_downsample(points, vs, features, reduce=reduce, offsets=offsets, return_offsets=True)
        vp, vf, inv, voff = out
        assert inv.dtype == torch.int64 and inv.shape == (n,)
        assert torch.equal(inv, ref_inv)
        torch.testing.assert_close(vp.double(), ref_pts, atol=1e-6, rtol=0)
        torch.testing.assert_close(vf.double(), ref_f.double(), atol=1e-6, rtol=0)
        counts = torch.bincount(ref_b, minlength=4 if batched else 1)
        assert torch.equal(voff, torch.cumsum(counts, 0))


def test_voxel_downsample_points_only_and_grad():
    points = torch.tensor([[0.05, 0.05, 0.05], [0.15, 0.05, 0.05], [0.06, 0.04, 0.02]], requires_grad=True)
    vp, vf, inv = voxel_downsample(points, 0.1)
    assert vf is None
    assert inv.tolist() == [0, 1, 0]
    torch.testing.assert_close(vp[0], (points[0] + points[2]).detach() / 2)
    vp.sum().backward()
    torch.testing.assert_close(points.grad, torch.tensor([[0.5] * 3, [1.0] * 3, [0.5] * 3]))


def test_voxel_downsample_bad_input():
    p = torch.rand(10, 3)
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_downsample(p, 0.0)
    with pytest.raises(ValueError, match="reduce"):
        voxel_downsample(p, 0.1, p, reduce="median")
    with pytest.raises(ValueError, match="points"):
        voxel_downsample(p[:, :2], 0.1)
    with pytest.raises(ValueError, match="features"):
        voxel_downsample(p, 0.1, torch.rand(9, 2))
    with pytest.raises(ValueError, match="offsets"):
        voxel_downsample(p, 0.1, offsets=torch.tensor([4, 9]))


@pytest.mark.parametrize("scale", [1e15, 1e16, -1e16, 1e20, 1e300])
def test_voxel_downsample_rejects_indices_beyond_int64(scale):
    # past the int64 range, .long() would map every point to one voxel
    g = torch.Generator().manual_seed(4)
    p = (torch.rand(10, 3, generator=g, dtype=torch.float64) + 1.0) * scale
    with pytest.raises(ValueError, match="voxel_size"):
        voxel_downsample(p, 1e-3)
    # large indices that fit stay distinct
    q = torch.tensor([[1e12, 0.0, 0.0], [1e12 + 1.0, 0.0, 0.0], [1e12, 0.0, 0.0]], dtype=torch.float64)
    vp, _, inv = voxel_downsample(q, 1e-3)
    assert inv.tolist() == [0, 1, 0]
    assert torch.equal(vp, q[:2])


# ------------------------------------------------------------------ local geometry

from splatkit.geometry import (  # noqa: E402
    knn,
    local_geometry,
    mean_neighbor_distance,
    pca_normals,
    principal_frames,
)


def quat_to_matrix(q):
    """wxyz unit quaternions [N, 4] -> rotation matrices [N, 3, 3] (independent reference)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(-1, 3, 3)


def test_plane_normals_and_frames():
    g = torch.Generator().manual_seed(10)
    a = torch.tensor([1.0, 0.0, 1.0]) / 2**0.5
    b = torch.tensor([0.0, 1.0, 0.0])
    normal = torch.linalg.cross(a, b)
    uv = torch.rand(3000, 2, generator=g)
    pts = uv[:, :1] * a * 2.0 + uv[:, 1:] * b + torch.tensor([0.3, -1.0, 2.0])
    viewpoint = torch.tensor([0.3, -1.0, 2.0]) + 5.0 * normal
    geo = local_geometry(pts, k=16, viewpoint=viewpoint)
    # oriented towards the viewpoint, which lies on the +normal side
    assert torch.all((geo.normals @ normal) > 0.999)
    assert torch.all(geo.eigenvalues[:, 2] < 1e-9)
    assert torch.all(geo.eigenvalues[:, 0] >= geo.eigenvalues[:, 1])
    rot = quat_to_matrix(geo.frames)
    eye = torch.eye(3).expand_as(rot)
    torch.testing.assert_close(rot.transpose(1, 2) @ rot, eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(rot), torch.ones(3000), atol=1e-5, rtol=0)
    torch.testing.assert_close(rot[:, :, 2], geo.normals, atol=1e-5, rtol=0)  # third axis = normal
    assert torch.all(geo.frames[:, 0] >= 0)
    torch.testing.assert_close(geo.frames.norm(dim=1), torch.ones(3000), atol=1e-6, rtol=0)
    # the major axis lies in the plane
    assert torch.all((rot[:, :, 0] @ normal).abs() < 1e-3)
    # unoriented normals are the same up to sign
    n2 = pca_normals(pts, k=16)
    assert torch.all((n2 @ normal).abs() > 0.999)


def test_sphere_normals_radial():
    g = torch.Generator().manual_seed(11)
    d = torch.randn(4000, 3, generator=g)
    d = d / d.norm(dim=1, keepdim=True)
    center = torch.tensor([1.0, 2.0, -0.5])
    pts = center + 0.8 * d
    n = pca_normals(pts, k=12, viewpoint=center)  # facing the centre: inward
    cos = (n * d).sum(1)
    assert torch.all(cos < -0.995)


def test_covariance_eigen_spacing_match_torch_reference():
    g = torch.Generator().manual_seed(12)
    pts = torch.randn(800, 3, generator=g) * torch.tensor([1.0, 0.5, 0.1])
    offsets = torch.tensor([500, 800])
    k = 10
    geo = local_geometry(pts, k=k, offsets=offsets, spacing_k=3)
    sqd, idx = knn(pts, k, offsets=offsets)
    assert torch.equal(geo.knn_idx, idx)
    nb = pts.double()[idx]  # [N, k, 3]
    mean = nb.mean(1)
    cen = nb - mean[:, None]
    cov = cen.transpose(1, 2) @ cen / k
    torch.testing.assert_close(geo.centroid.double(), mean, atol=1e-5, rtol=0)
    torch.testing.assert_close(geo.covariance.double(), cov, atol=1e-5, rtol=1e-4)
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    torch.testing.assert_close(geo.eigenvalues.double(), evals.flip(1), atol=1e-5, rtol=1e-3)
    # normals = minor eigenvector up to sign, where the minor eigenvalue is well separated
    sep = (evals[:, 1] - evals[:, 0]) > 0.1 * evals[:, 1]
    cos = (geo.normals.double() * evecs[:, :, 0]).sum(1).abs()
    assert torch.all(cos[sep] > 0.999)
    spacing = (sqd[:, 1:4].double().mean(1)).sqrt()
    torch.testing.assert_close(geo.spacing.double(), spacing, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(principal_frames(pts, k=k, offsets=offsets), geo.frames)


def test_mean_neighbor_distance_brute_force():
    g = torch.Generator().manual_seed(13)
    pts = torch.rand(500, 3, generator=g)
    pts = torch.cat([pts, pts[:1]])  # one exact duplicate: its nearest other point is at 0
    off = torch.tensor([300, 499, 500, 501])  # last two clouds hold one point each
    md = mean_neighbor_distance(pts, k=3, offsets=off)
    d2 = torch.cdist(pts.double(), pts.double()) ** 2
    b = torch.repeat_interleave(torch.arange(4), torch.tensor([300, 199, 1, 1]))
    d2 = d2.masked_fill(b[:, None] != b[None, :], float("inf"))
    d2.fill_diagonal_(float("inf"))
    ref = d2.topk(3, dim=1, largest=False).values[:499].mean(1).sqrt()
    torch.testing.assert_close(md[:499].double(), ref, atol=1e-6, rtol=1e-5)
    assert md[499] == 0 and md[500] == 0  # alone in their clouds
    # a 3-point cloud averages over the 2 others
    tri = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0.0, 2.0, 0]])
    torch.testing.assert_close(mean_neighbor_distance(tri)[0], torch.tensor(((1 + 4) / 2) ** 0.5))


def test_local_geometry_bad_input():
    p = torch.rand(20, 3)
    with pytest.raises(ValueError, match="k"):
        local_geometry(p, k=1)
    with pytest.raises(ValueError, match="spacing_k"):
        local_geometry(p, k=4, spacing_k=4)
    with pytest.raises(ValueError, match="viewpoint"):
        local_geometry(p, viewpoint=(1.0, 2.0))
    with pytest.raises(ValueError, match="k"):
        mean_neighbor_distance(p, k=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_geometry_matches_references():
    """The CUDA kernels against the same torch references as the CPU tests (no Warp CPU device needed)."""
    g = torch.Generator().manual_seed(14)
    grid = torch.randint(0, 1 << 10, (500, 3), generator=g)
    for order in ["z", "z-trans", "hilbert", "hilbert-trans"]:
        codes = curve_codes(grid.cuda(), order, 10)
        assert codes.is_cuda and torch.equal(codes.cpu(), _ref_codes(grid, order, 10))
    batch = torch.randint(0, 3, (500,), generator=g).sort().values
    codes = curve_codes(grid.cuda(), "hilbert", 10, batch.cuda()).cpu()
    assert torch.equal(codes >> 30, batch) and torch.equal(codes & ((1 << 30) - 1), _ref_codes(grid, "hilbert", 10))
    pts = torch.rand(600, 3, generator=g) * 2.0 - 0.7
    feats = torch.randn(600, 4, generator=g)
    offsets = torch.tensor([150, 150, 420, 600])
    batch = torch.repeat_interleave(torch.arange(4), torch.tensor([150, 0, 270, 180]))
    ref_pts, ref_mean, ref_max, ref_first, ref_inv, _ = _ref_voxel(pts, 0.37, feats, batch)
    for reduce, ref_f in [("mean", ref_mean), ("max", ref_max), ("first", ref_first)]:
        vp, vf, inv = voxel_downsample(pts.cuda(), 0.37, feats.cuda(), reduce, offsets=offsets.cuda())
        assert vp.is_cuda and torch.equal(inv.cpu(), ref_inv)
        torch.testing.assert_close(vp.cpu().double(), ref_pts, atol=1e-6, rtol=0)
        torch.testing.assert_close(vf.cpu().double(), ref_f.double(), atol=1e-6, rtol=0)
    pts = torch.randn(3000, 3, generator=g) * torch.tensor([1.0, 0.5, 0.1])
    geo = local_geometry(pts.cuda(), 12)
    sqd, idx = knn(pts.cuda(), 12)
    nb = pts.double()[idx.cpu()]
    cen = nb - nb.mean(1, keepdim=True)
    cov = cen.transpose(1, 2) @ cen / 12
    torch.testing.assert_close(geo.covariance.cpu().double(), cov, atol=1e-5, rtol=1e-4)
    evals, evecs = torch.linalg.eigh(cov)
    sep = (evals[:, 1] - evals[:, 0]) > 0.1 * evals[:, 1]
    cos = (geo.normals.cpu().double() * evecs[:, :, 0]).sum(1).abs()
    assert torch.all(cos[sep] > 0.999)
