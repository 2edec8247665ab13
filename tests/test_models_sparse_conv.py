"""Submanifold sparse conv against torch's dense conv3d on a voxel grid, forward and backward."""

import itertools

import pytest
import torch
import torch.nn.functional as F

from splatkit.models.point import Point
from splatkit.models.sparse_conv import (SubMConv3d, kernel_offsets, neighbor_table, rulebook,
                                         submanifold_conv)


def _random_sites(shape, batches, density, seed):
    gen = torch.Generator().manual_seed(seed)
    occ = torch.rand((batches, *shape), generator=gen) < density
    idx = occ.nonzero()  # [N, 4]: batch, x, y, z
    perm = torch.randperm(idx.shape[0], generator=gen)  # rows in no particular order
    idx = idx[perm]
    return idx[:, 1:].contiguous(), idx[:, 0].contiguous()


def _dense_reference(x, weight, bias, grid, batch, shape, batches, k):
    """Scatter the sites into a zero grid, run conv3d, read the outputs back at the sites."""
    cin, cout = weight.shape[1], weight.shape[2]
    dense = x.new_zeros(batches, cin, *shape)
    dense[batch, :, grid[:, 0], grid[:, 1], grid[:, 2]] = x
    w = weight.reshape(k, k, k, cin, cout).permute(4, 3, 0, 1, 2)
    out = F.conv3d(dense, w, bias=bias, padding=k // 2)
    return out[batch, :, grid[:, 0], grid[:, 1], grid[:, 2]]


@pytest.mark.parametrize("k,batches,density", [(3, 1, 0.3), (3, 2, 0.5), (5, 2, 0.2), (1, 1, 0.5)])
def test_forward_and_backward_match_dense_conv3d(k, batches, density):
    shape = (6, 5, 7)
    grid, batch = _random_sites(shape, batches, density, seed=k * 10 + batches)
    n, cin, cout = grid.shape[0], 3, 4
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(n, cin, generator=gen, dtype=torch.float64)
    weight = torch.randn(k ** 3, cin, cout, generator=gen, dtype=torch.float64)
    bias = torch.randn(cout, generator=gen, dtype=torch.float64)
    upstream = torch.randn(n, cout, generator=gen, dtype=torch.float64)

    xs, ws, bs = (t.clone().requires_grad_() for t in (x, weight, bias))
    out = submanifold_conv(xs, ws, neighbor_table(grid, batch, k), bs)
    (out * upstream).sum().backward()

    xd, wd, bd = (t.clone().requires_grad_() for t in (x, weight, bias))
    ref = _dense_reference(xd, wd, bd, grid, batch, shape, batches, k)
    (ref * upstream).sum().backward()

    torch.testing.assert_close(out, ref)
    torch.testing.assert_close(xs.grad, xd.grad)
    torch.testing.assert_close(ws.grad, wd.grad)
    torch.testing.assert_close(bs.grad, bd.grad)


def test_gradcheck_float64():
    grid, batch = _random_sites((4, 4, 4), 2, 0.4, seed=3)
    table = neighbor_table(grid, batch, 3)
    x = torch.randn(grid.shape[0], 2, dtype=torch.float64, requires_grad=True)
    w = torch.randn(27, 2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: submanifold_conv(a, b, table), (x, w))


def test_neighbor_table_matches_brute_force():
    grid, batch = _random_sites((5, 4, 6), 2, 0.35, seed=7)
    table = neighbor_table(grid, batch, 3)
    n = grid.shape[0]
    site = {(int(b), *map(int, g)): i for i, (g, b) in enumerate(zip(grid, batch))}
    offsets = list(itertools.product((-1, 0, 1), repeat=3))
    assert kernel_offsets(3).tolist() == [list(o) for o in offsets]
    for i in range(n):
        b, g = int(batch[i]), grid[i].tolist()
        for k, o in enumerate(offsets):
            j = site.get((b, g[0] + o[0], g[1] + o[1], g[2] + o[2]), n)
            assert int(table[i, k]) == j
    out_rows, in_rows, counts = rulebook(table)
    assert sum(counts) == int((table < n).sum()) == out_rows.numel() == in_rows.numel()


def test_module_uses_point_cache_and_validates():
    grid, batch = _random_sites((4, 4, 4), 1, 0.5, seed=2)
    point = Point(coord=grid.float(), feat=torch.randn(grid.shape[0], 4), batch=batch, grid_coord=grid)
    conv = SubMConv3d(4, 6, 3)
    out = conv(point.feat, point)
    assert out.shape == (grid.shape[0], 6) and ("rulebook", 3) in point.cache
    with pytest.raises(ValueError, match="kernel_size"):
        SubMConv3d(4, 6, 2)
    with pytest.raises(ValueError, match="x/weight"):
        submanifold_conv(torch.randn(3, 5), conv.weight, neighbor_table(grid[:3], batch[:3], 3))
