"""PTv3 pieces: grid sampling, serialization, patch attention padding, pooling and unpooling."""

import math

import pytest
import torch

from splatkit.geometry import curve_codes
from splatkit.models.point import grid_sample, normalize_coords
from splatkit.models.ptv3 import SerializedAttention, SerializedPooling, SerializedUnpooling, patch_tables
from splatkit.models.serialization import ORDERS, serialize


def _cloud(n_per_batch=(300, 170), seed=0):
    gen = torch.Generator().manual_seed(seed)
    coords, batches = [], []
    for b, n in enumerate(n_per_batch):
        v = torch.randn(n, 3, generator=gen)
        coords.append(v / v.norm(dim=1, keepdim=True) * (1.0 + b) + 3.0 * b)  # spheres, different scales
        batches.append(torch.full((n,), b))
    return torch.cat(coords), torch.cat(batches)


def _voxels(grid_size=0.1, feat_dim=4, seed=0, sizes=(300, 170)):
    coord, batch = _cloud(sizes, seed)
    coord_n, _, _ = normalize_coords(coord, batch)
    feat = torch.randn(coord.shape[0], feat_dim, generator=torch.Generator().manual_seed(seed + 1))
    return grid_sample(coord_n, feat, batch, grid_size)


def test_normalize_coords_unit_box_and_round_trip():
    coord, batch = _cloud()
    coord_n, center, scale = normalize_coords(coord, batch)
    for b in range(2):
        c = coord_n[batch == b]
        assert torch.isclose(c.abs().max(), torch.tensor(1.0))
        torch.testing.assert_close(0.5 * (c.amax(0) + c.amin(0)), torch.zeros(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(coord_n * scale[batch, None] + center[batch], coord)


def test_grid_sample_matches_brute_force():
    coord, batch = _cloud((120, 80))
    feat = torch.randn(coord.shape[0], 2)
    gs = 0.3
    point, inverse = grid_sample(coord, feat, batch, gs)
    groups = {}
    for i in range(coord.shape[0]):
        b = int(batch[i])
        lo = coord[batch == b].min(0).values
        key = (b, *torch.floor((coord[i] - lo) / gs).long().tolist())
        groups.setdefault(key, []).append(i)
    assert point.num_points == len(groups)
    for key, members in groups.items():
        v = int(inverse[members[0]])
        assert all(int(inverse[m]) == v for m in members)
        assert (int(point.batch[v]), *point.grid_coord[v].tolist()) == key
        torch.testing.assert_close(point.coord[v], coord[members].mean(0))
        torch.testing.assert_close(point.feat[v], feat[members].mean(0))
    with pytest.raises(ValueError, match="grid_size"):
        grid_sample(coord, feat, batch, 0.0)


@pytest.mark.parametrize("shuffle", [False, True])
def test_serialization_orders_are_permutations_with_inverses(shuffle):
    point, _ = _voxels(grid_size=0.05)
    torch.manual_seed(0)
    s = serialize(point, ORDERS, shuffle=shuffle)
    n = point.num_points
    assert s.serialized_code.shape == s.serialized_order.shape == (len(ORDERS), n)
    arange = torch.arange(n)
    for code, order, inverse in zip(s.serialized_code, s.serialized_order, s.serialized_inverse):
        assert torch.equal(torch.sort(order).values, arange)
        assert torch.equal(order[inverse], arange) and torch.equal(inverse[order], arange)
        assert bool((code[order][1:] > code[order][:-1]).all())  # unique voxels: strictly increasing
        assert bool((s.batch[order][1:] >= s.batch[order][:-1]).all())  # batch elements contiguous
    # shuffling permutes whole orders; the set of orders is unchanged
    ref = serialize(point, ORDERS, shuffle=False)
    assert sorted(map(tuple, s.serialized_order.tolist())) == sorted(map(tuple, ref.serialized_order.tolist()))
    with pytest.raises(ValueError, match="orders"):
        serialize(point, ("peano",))


def test_orders_are_spatially_local():
    # consecutive points along any curve are far closer than consecutive points of a random order
    point, _ = _voxels(grid_size=0.05, sizes=(600, 10))
    s = serialize(point, ORDERS)
    g = s.grid_coord.float()
    rand = torch.randperm(point.num_points, generator=torch.Generator().manual_seed(0))
    rand_step = (g[rand][1:] - g[rand][:-1]).norm(dim=1).mean()
    for order in s.serialized_order:
        step = (g[order][1:] - g[order][:-1]).norm(dim=1).mean()
        assert step < 0.25 * rand_step


def _reference_patches(counts, k):
    """Pointcept's patches, written out: per patch, the sequence positions its K slots read and
    whether each slot is the position's own (real) slot rather than a repeated filler."""
    patches, start = [], 0
    for n in counts:
        if n <= k:
            patches.append(([start + l for l in range(n)], [True] * n))
        else:
            for j in range(math.ceil(n / k)):
                local = range(j * k, (j + 1) * k)
                patches.append(([start + (l if l < n else l - k) for l in local], [l < n for l in local]))
        start += n
    return patches


@pytest.mark.parametrize("counts,k", [((10, 7), 4), ((3, 9), 4), ((8,), 4), ((5, 2, 13), 6)])
def test_patch_tables_follow_pointcept_padding(counts, k):
    batch = torch.cat([torch.full((n,), b) for b, n in enumerate(counts)])
    pad, unpad, key_valid = patch_tables(batch, k)
    ref = _reference_patches(counts, k)
    got = pad.reshape(-1, k)
    valid = torch.ones_like(got, dtype=torch.bool) if key_valid is None else key_valid
    assert len(ref) == got.shape[0]
    for row, ok, (want, _) in zip(got, valid, ref):
        assert row[ok].tolist() == want
    # every sequence position sits in the slot that reads it
    assert torch.equal(pad[unpad], torch.arange(sum(counts)))


def test_serialized_attention_matches_per_patch_reference():
    torch.manual_seed(0)
    point, _ = _voxels(grid_size=0.2, feat_dim=8, sizes=(90, 5))  # second element shorter than K
    s = serialize(point, ("hilbert", "z"))
    attn = SerializedAttention(8, num_heads=2, patch_size=16, order_index=1).eval()
    out = attn(s.feat, s)
    # reference: explicit softmax attention over each Pointcept patch of the "z" order
    counts = torch.bincount(s.batch).tolist()
    order = s.serialized_order[1]
    q, k, v = attn.qkv(s.feat).reshape(-1, 3, 2, 4).unbind(1)
    ref = torch.zeros(point.num_points, 2, 4)
    for slots, real in _reference_patches(counts, 16):
        idx = order[torch.tensor(slots)]
        w = torch.softmax(torch.einsum("qhd,khd->hqk", q[idx], k[idx]) / 2.0, dim=-1)  # scale 1/sqrt(4)
        o = torch.einsum("hqk,khd->qhd", w, v[idx])
        for row, (pos, is_real) in enumerate(zip(slots, real)):
            if is_real:
                ref[order[pos]] = o[row]
    torch.testing.assert_close(out, attn.proj(ref.reshape(-1, 8)), rtol=1e-4, atol=1e-5)


def test_pooling_then_unpooling_restores_count_and_order():
    torch.manual_seed(0)
    point, _ = _voxels(grid_size=0.05, feat_dim=4)
    s = serialize(point, ORDERS)
    pool = SerializedPooling(4, 6, stride=2, reduce="amax").eval()
    coarse = pool(s)
    inv = coarse.pooling_inverse
    assert coarse.num_points < s.num_points and inv.shape == (s.num_points,)
    # brute force: clusters are the parent voxels (grid >> 1) within a batch element
    keys = {}
    for i, (b, g) in enumerate(zip(s.batch.tolist(), (s.grid_coord >> 1).tolist())):
        keys.setdefault((b, *g), []).append(i)
    assert coarse.num_points == len(keys)
    proj = pool.proj(s.feat)
    pooled = torch.zeros(coarse.num_points, 6)
    for (b, *g), members in keys.items():
        c = int(inv[members[0]])
        assert all(int(inv[m]) == c for m in members)
        assert int(coarse.batch[c]) == b and coarse.grid_coord[c].tolist() == g
        torch.testing.assert_close(coarse.coord[c], s.coord[members].mean(0))
        pooled[c] = proj[members].max(0).values
    torch.testing.assert_close(coarse.feat, pool.act(pool.norm(pooled)))
    for order, inverse in zip(coarse.serialized_order, coarse.serialized_inverse):
        assert torch.equal(order[inverse], torch.arange(coarse.num_points))
    assert coarse.serialized_depth == s.serialized_depth - 1
    # pooled codes (code >> 3) are the curve codes of the parent voxels, for every order
    for code, name in zip(coarse.serialized_code, ORDERS):
        assert torch.equal(code, curve_codes(coarse.grid_coord, name, coarse.serialized_depth, coarse.batch))

    up = SerializedUnpooling(6, 4, 5).eval()
    fine = up(coarse)
    assert fine.num_points == s.num_points and fine.feat.shape == (s.num_points, 5)
    assert torch.equal(fine.coord, s.coord) and torch.equal(fine.grid_coord, s.grid_coord)
    assert torch.equal(fine.serialized_order, s.serialized_order)
    torch.testing.assert_close(fine.feat, up.proj_skip(s.feat) + up.proj(coarse.feat)[inv])
