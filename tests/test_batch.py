"""gsplat's leading batch dims: means [..., N, 3] with viewmats [..., C, 4, 4]; each batch sees
only its own Gaussians. Checked against the float64 reference one batch at a time, and against
splatkit's own unbatched calls."""

from __future__ import annotations

import math

import pytest
import torch

import splatkit
from conftest import random_scene, to
import reference as ref
from test_rasterize_backward import _assert_grads_match, _grads, _weights

W, H = 40, 32


def batched_scene(lead=(3,), n=50, cameras=2, channels=3, per_camera_colors=False, seed=0):
    """Independent random scenes stacked along ``lead``; backgrounds [..., C, D]."""
    B = math.prod(lead)
    scs = [random_scene(seed + b, n=n, cameras=cameras, channels=channels, width=W, height=H,
                        per_camera_colors=per_camera_colors) for b in range(B)]
    out = {k: torch.stack([s[k] for s in scs]).reshape(*lead, *scs[0][k].shape)
           for k in ("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks")}
    g = torch.Generator().manual_seed(seed + 99)
    out["backgrounds"] = torch.rand(*lead, cameras, channels, generator=g)
    return dict(out, width=W, height=H)


def _each(sc, b):
    lead = sc["means"].shape[:-2]
    B = math.prod(lead)
    return {k: (v.reshape(B, *v.shape[len(lead):])[b] if isinstance(v, torch.Tensor) else v) for k, v in sc.items()}


CASES = {
    "rgb+ed": dict(render_mode="RGB+ED"),
    "depth": dict(render_mode="D"),
    "antialiased": dict(rasterize_mode="antialiased"),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("packed", [True, False])
@pytest.mark.parametrize("lead", [(3,), (2, 2)])
def test_batched_rasterization_matches_reference(device, case, packed, lead):
    sc = batched_scene(lead, seed=10 * len(lead))
    img, alpha, meta = splatkit.rasterization(**to(sc, device), packed=packed, **CASES[case])
    r_img, r_alpha = ref.render_batched(**sc, **CASES[case])
    assert img.shape == r_img.shape and alpha.shape == r_alpha.shape == (*lead, 2, H, W, 1)
    assert (img.cpu().double() - r_img).abs().max() < 1e-4
    assert (alpha.cpu().double() - r_alpha).abs().max() < 1e-4
    assert meta["n_batches"] == math.prod(lead) and meta["n_cameras"] == 2
    assert meta["isect_offsets"].shape == (*lead, 2, 2, 3)


@pytest.mark.parametrize("colors", ["per_camera", "sh", "covars"])
@pytest.mark.parametrize("packed", [True, False])
def test_batched_colour_and_covariance_inputs_match_reference(device, colors, packed):
    sc = batched_scene((2,), per_camera_colors=colors == "per_camera", seed=40)
    kw = {}
    if colors == "sh":
        sc["colors"] = torch.randn(2, 50, 9, 3, generator=torch.Generator().manual_seed(5)) * 0.3
        kw["sh_degree"] = 2
    if colors == "covars":
        cov, _ = ref.covar_preci(sc["quats"].double(), sc["scales"].double())
        sc = {**sc, "quats": None, "scales": None, "covars": cov.float()}
    img, alpha, _ = splatkit.rasterization(**to(sc, device), packed=packed, **kw)
    r_img, r_alpha = ref.render_batched(**sc, **kw)
    assert (img.cpu().double() - r_img).abs().max() < 1e-4
    assert (alpha.cpu().double() - r_alpha).abs().max() < 1e-4


@pytest.mark.parametrize("packed", [True, False])
def test_a_batch_renders_as_its_scenes_alone(packed):
    """On the CPU the batched call computes each scene exactly as an unbatched call does."""
    sc = batched_scene((3,), seed=50)
    img, alpha, _ = splatkit.rasterization(**sc, packed=packed, render_mode="RGB+D")
    for b in range(3):
        i1, a1, _ = splatkit.rasterization(**_each(sc, b), packed=packed, render_mode="RGB+D")
        assert torch.equal(img[b], i1) and torch.equal(alpha[b], a1)


@pytest.mark.parametrize("packed", [True, False])
def test_batched_gradients_match_reference(device, packed):
    sc = batched_scene((2,), n=40, seed=60)
    names = ("means", "quats", "scales", "opacities", "colors", "viewmats", "backgrounds")
    w_img, w_alpha = _weights((2, 2, H, W, 4), 1), _weights((2, 2, H, W, 1), 2)
    kw = dict(render_mode="RGB+ED")
    ours = _grads(lambda d: splatkit.rasterization(**d, packed=packed, **kw), to(sc, device), names, w_img, w_alpha)
    want = _grads(lambda d: ref.render_batched(**d, **kw),
                  {k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in sc.items()}, names, w_img, w_alpha)
    _assert_grads_match(ours, want)


def test_batched_sh_gradients_match_reference(device):
    sc = batched_scene((2,), n=40, seed=70)
    sc["colors"] = torch.randn(2, 40, 4, 3, generator=torch.Generator().manual_seed(6)) * 0.3
    names = ("means", "quats", "scales", "opacities", "colors", "viewmats")
    w_img, w_alpha = _weights((2, 2, H, W, 3), 3), _weights((2, 2, H, W, 1), 4)
    ours = _grads(lambda d: splatkit.rasterization(**d, sh_degree=1, packed=False), to(sc, device), names, w_img, w_alpha)
    want = _grads(lambda d: ref.render_batched(**d, sh_degree=1),
                  {k: (v.double() if isinstance(v, torch.Tensor) else v) for k, v in sc.items()}, names, w_img, w_alpha)
    _assert_grads_match(ours, want)


def test_batched_meta_follows_gsplat(device):
    sc = to(batched_scene((2, 2), seed=80), device)
    _, _, dense = splatkit.rasterization(**sc, packed=False)
    lead, C, N = (2, 2), 2, 50
    assert dense["radii"].shape == (*lead, C, N, 2) and dense["means2d"].shape == (*lead, C, N, 2)
    assert dense["depths"].shape == dense["opacities"].shape == dense["tiles_per_gauss"].shape == (*lead, C, N)
    assert dense["conics"].shape == (*lead, C, N, 3)
    _, _, packed = splatkit.rasterization(**sc, packed=True)
    # packed pairs: the visible entries of the dense projection, in (batch, camera, Gaussian) order
    vis = (dense["radii"] > 0).all(-1).reshape(4, C, N).nonzero()
    assert torch.equal(packed["batch_ids"], vis[:, 0]) and torch.equal(packed["camera_ids"], vis[:, 1])
    assert torch.equal(packed["gaussian_ids"], vis[:, 2])
    flat = dense["means2d"].reshape(4, C, N, 2)[vis[:, 0], vis[:, 1], vis[:, 2]]
    assert torch.equal(packed["means2d"], flat)
    assert packed["isect_ids"].shape == dense["isect_ids"].shape


@pytest.mark.parametrize("packed", [True, False])
def test_batched_low_level_pipeline_renders_as_rasterization(packed):
    """fully_fused_projection -> isect_tiles -> isect_offset_encode -> rasterize_to_pixels on
    batched inputs, as gsplat's users chain them, gives rasterization's images."""
    sc = batched_scene((2,), seed=90)
    B, C, N = 2, 2, 50
    proj = splatkit.fully_fused_projection(sc["means"], None, sc["quats"], sc["scales"], sc["viewmats"], sc["Ks"], W, H,
                                           packed=packed, opacities=sc["opacities"])
    tw, th = math.ceil(W / 16), math.ceil(H / 16)
    if packed:
        bids, cids, gids, radii, means2d, depths, conics, _ = proj
        image_ids = bids * C + cids
        _, isect_ids, flatten_ids = splatkit.isect_tiles(means2d, radii, depths, 16, tw, th, packed=True,
                                                         n_images=B * C, image_ids=image_ids, gaussian_ids=gids)
        colors = sc["colors"][bids, gids]
        opac = sc["opacities"][bids, gids]
    else:
        radii, means2d, depths, conics, _ = proj
        _, isect_ids, flatten_ids = splatkit.isect_tiles(means2d, radii, depths, 16, tw, th)
        colors = sc["colors"][:, None].expand(B, C, N, 3)
        opac = sc["opacities"][:, None].expand(B, C, N)
    offsets = splatkit.isect_offset_encode(isect_ids, B * C, tw, th).reshape(B, C, th, tw)
    img, alpha = splatkit.rasterize_to_pixels(means2d, conics, colors, opac, W, H, 16, offsets, flatten_ids,
                                              backgrounds=sc["backgrounds"], packed=packed)
    want, want_a, _ = splatkit.rasterization(**sc, packed=packed)
    assert img.shape == want.shape == (B, C, H, W, 3)
    assert (img - want).abs().max() < 1e-6 and (alpha - want_a).abs().max() < 1e-6


@pytest.mark.parametrize("name,shape", [("viewmats", (3, 2, 4, 4)), ("Ks", (2, 3, 3)), ("quats", (3, 50, 4)),
                                        ("opacities", (50,)), ("colors", (3, 50, 3)), ("backgrounds", (2, 3))])
def test_mismatched_batch_dims_are_named(name, shape):
    sc = batched_scene((2,), seed=100)
    sc[name] = torch.rand(shape)
    with pytest.raises(ValueError, match=f"^{name}: expected shape"):
        splatkit.rasterization(**sc)


@pytest.mark.parametrize("packed", [True, False])
def test_empty_batches_and_empty_scenes(packed):
    sc = batched_scene((2,), seed=110)
    none = {k: (v[:0] if isinstance(v, torch.Tensor) else v) for k, v in sc.items()}
    img, alpha, _ = splatkit.rasterization(**none, packed=packed)
    assert img.shape == (0, 2, H, W, 3) and alpha.shape == (0, 2, H, W, 1)
    empty = dict(sc, **{k: sc[k][:, :0] for k in ("means", "quats", "scales", "opacities", "colors")})
    img, alpha, _ = splatkit.rasterization(**empty, packed=packed)
    assert torch.equal(img, sc["backgrounds"][:, :, None, None].expand(2, 2, H, W, 3)) and not alpha.any()
