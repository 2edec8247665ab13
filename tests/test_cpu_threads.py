"""CPU launches split over threads: projection, binning and offsets give bitwise the same results
whatever the thread count (each piece writes only its own entries)."""

from __future__ import annotations

import math

import pytest
import torch

import splatkit
from splatkit import fully_fused_projection, isect_offset_encode, isect_tiles
from splatkit import _warp
from splatkit._warp import device_of, split_range
from splatkit.cameras import look_at

N = 13_000  # three pieces of the per-entry launches at three threads (4096 entries at least each)


def _scene(n: int, cameras: int, size: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([1.0, 1.0, 0.3])
    vms = torch.stack([look_at(torch.tensor([1.1 * math.cos(2.0 * c + 0.3), 1.1 * math.sin(2.0 * c + 0.3), 0.8]),
                               torch.zeros(3)) for c in range(cameras)])
    f = size / (2 * math.tan(math.radians(55) / 2))
    Ks = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]]).expand(cameras, 3, 3).contiguous()
    return dict(means=means, quats=torch.randn(n, 4, generator=g),
                scales=torch.exp(torch.randn(n, 3, generator=g) * 0.4) * (0.5 / math.sqrt(n)),
                opacities=torch.rand(n, generator=g) * 0.9 + 0.05, colors=torch.rand(n, 3, generator=g),
                viewmats=vms, Ks=Ks, width=size, height=size)


def _flat(x) -> list:
    """Every tensor in a (nested) result, in order."""
    if isinstance(x, torch.Tensor):
        return [x]
    if isinstance(x, dict):
        return [t for k in sorted(x) for t in _flat(x[k])]
    if isinstance(x, (tuple, list)):
        return [t for v in x for t in _flat(v)]
    return []


def _same(a: list, b: list) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert torch.equal(x, y)  # bitwise for these finite outputs (NaN would fail, as it should)


def _with_threads(monkeypatch, n: int, fn):
    monkeypatch.setenv("SPLATKIT_CPU_THREADS", str(n))
    try:
        return fn()
    finally:
        monkeypatch.delenv("SPLATKIT_CPU_THREADS")


def test_the_launches_are_split(monkeypatch):
    # the projection and binning launches of one rasterization really run as three pieces that
    # cover the entries once, so the comparisons below compare split launches with single ones
    dev = device_of(torch.zeros(1))
    monkeypatch.setenv("SPLATKIT_CPU_THREADS", "3")
    assert len(split_range(N, dev)) == 3
    dims: dict[str, list[int]] = {}
    real = _warp.launch

    def counting(kernel, dim, *args, **kwargs):
        dims.setdefault(kernel.key, []).append(dim)
        return real(kernel, dim, *args, **kwargs)

    monkeypatch.setattr(_warp, "launch", counting)  # the launch that launch_split calls
    splatkit.rasterization(**_scene(N, 1, 96), render_mode="RGB+ED", packed=False)
    for key in ("fully_fused_projection_kernel", "isect_fill_kernel"):
        assert len(dims[key]) == 3 and sum(dims[key]) == N, (key, dims)


@pytest.mark.parametrize("packed", [True, False])
def test_rasterization_forward_does_not_depend_on_threads(monkeypatch, packed):
    s = _scene(N, 1, 96)

    def run():
        img, alpha, meta = splatkit.rasterization(**s, render_mode="RGB+ED", packed=packed)
        return [img, alpha, *_flat(meta)]

    one, three = _with_threads(monkeypatch, 1, run), _with_threads(monkeypatch, 3, run)
    _same(one, three)
    assert one[2].numel() > 0 and int((one[0][..., -1] > 0).sum()) > 100  # something was drawn


@pytest.mark.parametrize("packed", [True, False])
def test_projection_gradients_do_not_depend_on_threads(monkeypatch, packed):
    s = _scene(N, 2, 64, seed=1)

    def run():
        leaves = [s[k].clone().requires_grad_(True) for k in ("means", "quats", "scales", "viewmats")]
        out = fully_fused_projection(leaves[0], None, leaves[1], leaves[2], leaves[3], s["Ks"], 64, 64,
                                     packed=packed, calc_compensations=True, opacities=s["opacities"])
        floats = [t for t in out if t is not None and t.is_floating_point()]
        loss = sum((t * torch.linspace(0.2, 1.3, t.numel()).view_as(t)).sum() for t in floats)
        loss.backward()
        return _flat(out) + [t.grad for t in leaves]

    one, three = _with_threads(monkeypatch, 1, run), _with_threads(monkeypatch, 3, run)
    _same(one, three)
    assert bool((one[-4] != 0).any()) and bool((one[-1] != 0).any())


def test_binning_does_not_depend_on_threads_and_is_sorted(monkeypatch):
    s = _scene(N, 2, 128, seed=2)
    radii, means2d, depths, _, _ = fully_fused_projection(s["means"], None, s["quats"], s["scales"], s["viewmats"],
                                                          s["Ks"], 128, 128)
    tile_size, tw, th = 4, 32, 32  # 2048 tiles over the two images: two pieces of the offsets launch

    def run():
        counts, ids, flat = isect_tiles(means2d, radii, depths, tile_size, tw, th)
        return [counts, ids, flat, isect_offset_encode(ids, 2, tw, th)]

    one, three = _with_threads(monkeypatch, 1, run), _with_threads(monkeypatch, 3, run)
    _same(one, three)
    counts, ids, flat, offsets = one
    assert ids.numel() == int(counts.sum()) > 3 * 4096
    # a stable sort by key of the intersections in entry order, and offsets by binary search
    order = torch.sort(ids, stable=True).indices
    assert torch.equal(order, torch.arange(ids.numel()))
    assert bool((flat[1:][ids[1:] == ids[:-1]] > flat[:-1][ids[1:] == ids[:-1]]).all())
    flat_tile = (ids >> 32).reshape(-1)  # image * 2**tile_bits + tile
    tbits = int(math.floor(math.log2(tw * th))) + 1
    ref = torch.searchsorted(flat_tile, torch.tensor([(i << tbits) + t for i in range(2) for t in range(tw * th)]))
    assert torch.equal(offsets.reshape(-1).long(), ref)
