"""``rasterize_to_indices_in_range`` against a brute-force walk, and ``accumulate`` over its pairs
against ``rasterize_to_pixels`` (images and gradients)."""

from __future__ import annotations

import math

import pytest
import torch

import splatkit
from conftest import random_scene, to

TILE = 8


def _setup(device, seed=0, n=150, lead=(2,)):
    sc = to(random_scene(seed, n=n, cameras=math.prod(lead), width=40, height=24), device)
    W, H = sc["width"], sc["height"]
    C = math.prod(lead)
    radii, means2d, depths, conics, _ = splatkit.fully_fused_projection(
        sc["means"], None, sc["quats"], sc["scales"], sc["viewmats"], sc["Ks"], W, H, opacities=sc["opacities"])
    tw, th = math.ceil(W / TILE), math.ceil(H / TILE)
    _, isect_ids, flatten_ids = splatkit.isect_tiles(means2d, radii, depths, TILE, tw, th)
    offsets = splatkit.isect_offset_encode(isect_ids, C, tw, th)
    opac = sc["opacities"][None].expand(C, n)
    colors = sc["colors"][None].expand(C, n, 3)
    shape = lambda x: x.reshape(*lead, *x.shape[1:])  # noqa: E731
    return dict(means2d=shape(means2d), conics=shape(conics), opacities=shape(opac), colors=shape(colors),
                isect_offsets=shape(offsets), flatten_ids=flatten_ids, W=W, H=H, N=n)


def _brute_force(s, transmittances, range_start, range_end):
    """Per pixel, in float64: the tile's sorted entries in the batch range, blended as the
    compositing loops do (skip alpha < 1/255 or sigma < 0, stop before T <= 1e-4)."""
    W, H, N = s["W"], s["H"], s["N"]
    m2, co, op = (s[k].reshape(-1, *s[k].shape[len(s[k].shape) - (1 if k == "opacities" else 2) + 1:]).double().cpu()
                  for k in ("means2d", "conics", "opacities"))
    offs = s["isect_offsets"].reshape(-1).cpu().tolist() + [s["flatten_ids"].numel()]
    flat = s["flatten_ids"].cpu().tolist()
    T0 = transmittances.reshape(-1).double().cpu()
    th, tw = s["isect_offsets"].shape[-2:]
    out = []
    I = T0.numel() // (W * H)
    for img in range(I):
        for i in range(H):
            for j in range(W):
                t = img * th * tw + (i // TILE) * tw + j // TILE
                lo, hi = offs[t], offs[t + 1]
                lo, hi = min(lo + range_start * TILE * TILE, hi), min(lo + range_end * TILE * TILE, hi)
                T = float(T0[img * W * H + i * W + j])
                for k in range(lo, hi):
                    g = flat[k]
                    dx, dy = float(m2[g, 0]) - (j + 0.5), float(m2[g, 1]) - (i + 0.5)
                    sigma = 0.5 * (float(co[g, 0]) * dx * dx + float(co[g, 2]) * dy * dy) + float(co[g, 1]) * dx * dy
                    alpha = min(0.999, float(op[g]) * math.exp(-sigma))
                    if sigma < 0 or alpha < 1 / 255:
                        continue
                    if T * (1 - alpha) <= 1e-4:
                        break
                    out.append((g % N, i * W + j, img))
                    T *= 1 - alpha
    return out


@pytest.mark.parametrize("rng,t0", [((0, 10**10), 1.0), ((1, 3), 0.5), ((0, 1), 1.0)])
def test_indices_match_brute_force(device, rng, t0):
    s = _setup(device)
    T = torch.full((2, s["H"], s["W"]), t0, device=device)
    g, p, i = splatkit.rasterize_to_indices_in_range(rng[0], rng[1], T, s["means2d"], s["conics"], s["opacities"],
                                                      s["W"], s["H"], TILE, s["isect_offsets"], s["flatten_ids"])
    want = _brute_force(s, T, *rng)
    assert len(want) > 100
    assert list(zip(g.tolist(), p.tolist(), i.tolist())) == want


@pytest.mark.parametrize("lead", [(2,), (2, 1)])
def test_accumulate_over_the_indices_renders_as_rasterize_to_pixels(device, lead):
    s = _setup(device, seed=3, lead=lead)
    T = torch.ones(*lead, s["H"], s["W"], device=device)
    ids = splatkit.rasterize_to_indices_in_range(0, 10**10, T, s["means2d"], s["conics"], s["opacities"], s["W"],
                                                 s["H"], TILE, s["isect_offsets"], s["flatten_ids"])
    img, alpha = splatkit.accumulate(s["means2d"], s["conics"], s["opacities"], s["colors"], *ids, s["W"], s["H"])
    want, want_a = splatkit.rasterize_to_pixels(s["means2d"], s["conics"], s["colors"], s["opacities"], s["W"], s["H"],
                                                TILE, s["isect_offsets"], s["flatten_ids"])
    assert img.shape == want.shape == (*lead, s["H"], s["W"], 3) and alpha.shape == want_a.shape
    assert (img - want).abs().max() < 1e-5 and (alpha - want_a).abs().max() < 1e-5 and want_a.mean() > 0.2


def test_accumulate_gradients_match_rasterize_to_pixels(device):
    """torch's autograd through accumulate (float64) against the hand-written backward."""
    s = _setup(device, seed=4)
    T = torch.ones(2, s["H"], s["W"], device=device)
    ids = splatkit.rasterize_to_indices_in_range(0, 10**10, T, s["means2d"], s["conics"], s["opacities"], s["W"],
                                                 s["H"], TILE, s["isect_offsets"], s["flatten_ids"])
    names = ("means2d", "conics", "opacities", "colors")
    g = torch.Generator().manual_seed(5)
    w = torch.rand(2, s["H"], s["W"], 3, generator=g, dtype=torch.float64).to(device)
    wa = torch.rand(2, s["H"], s["W"], 1, generator=g, dtype=torch.float64).to(device)

    def grads(f, dtype):
        leaves = {k: s[k].detach().to(dtype).clone().requires_grad_(True) for k in names}
        img, alpha = f(leaves)
        ((img.double() * w).sum() + (alpha.double() * wa).sum()).backward()
        return [leaves[k].grad.double() for k in names]

    ours = grads(lambda d: splatkit.rasterize_to_pixels(d["means2d"], d["conics"], d["colors"], d["opacities"], s["W"],
                                                        s["H"], TILE, s["isect_offsets"], s["flatten_ids"]),
                 torch.float32)
    want = grads(lambda d: splatkit.accumulate(d["means2d"], d["conics"], d["opacities"], d["colors"], *ids, s["W"],
                                               s["H"]), torch.float64)
    for a, b in zip(ours, want):
        assert (a - b).norm() <= 1e-4 * b.norm()


def test_bad_ranges_are_named():
    s = _setup("cpu")
    T = torch.ones(2, s["H"], s["W"])
    args = (T, s["means2d"], s["conics"], s["opacities"], s["W"], s["H"], TILE, s["isect_offsets"], s["flatten_ids"])
    with pytest.raises(ValueError, match="^range_start"):
        splatkit.rasterize_to_indices_in_range(-1, 4, *args)
    with pytest.raises(ValueError, match=r"^transmittances: expected shape \[2, 24, 40\]"):
        splatkit.rasterize_to_indices_in_range(0, 4, T[:1], *args[1:])
    g, p, i = splatkit.rasterize_to_indices_in_range(3, 2, *args)
    assert g.numel() == p.numel() == i.numel() == 0
