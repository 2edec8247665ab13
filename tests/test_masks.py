"""Tile ``masks`` in ``rasterize_to_pixels``: masked tiles show the background with alpha 0 and
pass no gradient to the Gaussians; the tiles kept render as without masks."""

from __future__ import annotations

import math

import torch

import splatkit
from conftest import random_scene, to

TILE = 8


def _inputs(device, seed=0):
    sc = to(random_scene(seed, n=120, cameras=2, width=40, height=30), device)
    W, H = sc["width"], sc["height"]
    radii, means2d, depths, conics, _ = splatkit.fully_fused_projection(
        sc["means"], None, sc["quats"], sc["scales"], sc["viewmats"], sc["Ks"], W, H, opacities=sc["opacities"])
    tw, th = math.ceil(W / TILE), math.ceil(H / TILE)
    _, isect_ids, flatten_ids = splatkit.isect_tiles(means2d, radii, depths, TILE, tw, th)
    offsets = splatkit.isect_offset_encode(isect_ids, 2, tw, th)
    colors = sc["colors"][None].expand(2, -1, -1)
    opac = sc["opacities"][None].expand(2, -1)
    bg = torch.rand(2, 3, generator=torch.Generator().manual_seed(seed + 1)).to(device)
    masks = (torch.rand(2, th, tw, generator=torch.Generator().manual_seed(seed + 2)) > 0.4).to(device)
    return dict(means2d=means2d, conics=conics, colors=colors, opacities=opac, image_width=W, image_height=H,
                tile_size=TILE, isect_offsets=offsets, flatten_ids=flatten_ids, backgrounds=bg), masks


def _pixel_mask(masks, W, H):
    return masks.repeat_interleave(TILE, 1).repeat_interleave(TILE, 2)[:, :H, :W, None]


def test_masked_tiles_show_the_background(device):
    kw, masks = _inputs(device)
    full, full_a = splatkit.rasterize_to_pixels(**kw)
    img, alpha = splatkit.rasterize_to_pixels(**kw, masks=masks)
    keep = _pixel_mask(masks, kw["image_width"], kw["image_height"])
    assert 0 < keep.float().mean() < 1 and (full_a[~keep.expand_as(full_a)] > 0.1).any()
    assert torch.equal(img[keep.expand_as(img)], full[keep.expand_as(full)])
    assert torch.equal(alpha[keep], full_a[keep])
    bg = kw["backgrounds"][:, None, None, :].expand_as(img)
    assert torch.equal(img[~keep.expand_as(img)], bg[~keep.expand_as(img)])
    assert not alpha[~keep].any()
    all_on, _ = splatkit.rasterize_to_pixels(**kw, masks=torch.ones_like(masks))
    assert torch.equal(all_on, full)


def test_masked_tiles_pass_no_gradient(device):
    kw, masks = _inputs(device, seed=5)
    keep = _pixel_mask(masks, kw["image_width"], kw["image_height"]).double()
    g = torch.Generator().manual_seed(9)
    w = torch.rand(2, kw["image_height"], kw["image_width"], 3, generator=g, dtype=torch.float64).to(device)
    wa = torch.rand(2, kw["image_height"], kw["image_width"], 1, generator=g, dtype=torch.float64).to(device)
    names = ("means2d", "conics", "colors", "opacities")

    def grads(masked):
        leaves = dict(kw, **{k: kw[k].detach().clone().requires_grad_(True) for k in names})
        img, alpha = splatkit.rasterize_to_pixels(**leaves, masks=masks if masked else None)
        # without masks, the same loss restricted to the kept pixels
        scale = 1.0 if masked else keep
        ((img.double() * w * scale).sum() + (alpha.double() * wa * scale).sum()).backward()
        return [leaves[k].grad for k in names]

    for a, b in zip(grads(True), grads(False)):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6)
