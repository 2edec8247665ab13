"""The whole model: shapes and dtypes, gradients reaching every parameter, determinism, encode(),
ablation switches and the registry."""

import pytest
import torch

from splatkit.models import available_configs, build_model, model_config, total_loss


def _scene(n=(1200, 800), seed=0):
    """Two clouds (a sphere and a box surface) in world units, colours in [0, 1]."""
    gen = torch.Generator().manual_seed(seed)
    v = torch.randn(n[0], 3, generator=gen)
    sphere = 0.2 * v / v.norm(dim=1, keepdim=True) + torch.tensor([0.5, 0.0, 1.0])
    u = torch.rand(n[1], 3, generator=gen) * 2 - 1
    axis = torch.randint(0, 3, (n[1],), generator=gen)
    u[torch.arange(n[1]), axis] = torch.sign(u[torch.arange(n[1]), axis])
    box = 0.3 * u + torch.tensor([-1.0, 0.5, 2.0])
    coord = torch.cat([sphere, box])
    return {"coord": coord, "color": torch.rand(coord.shape[0], 3, generator=gen),
            "batch": torch.cat([torch.zeros(n[0], dtype=torch.long), torch.ones(n[1], dtype=torch.long)])}


def _model(**kw):
    torch.manual_seed(0)
    return build_model("tiny", grid_size=0.05, semantic_dim=8, **kw)


def _fake_render(model, out, g_theta, views=2, h=6, w=5):
    """A differentiable stand-in for the rasterizer: fixed random pixel-from-point weights, scaled
    by G_theta's opacities and scales so that gradients reach it as they would through splatting."""
    gen = torch.Generator().manual_seed(9)
    g = g_theta(out["coord"], out["feat"], offsets=torch.tensor([1200, 2000]))
    weights = torch.rand(views * h * w, out["feat"].shape[0], generator=gen)
    weights = weights * (g.opacities * g.scales.mean(1) / g.scales.mean().detach())[None]
    weights = weights / weights.sum(1, keepdim=True)
    render = (weights @ out["splat_feat"]).reshape(views, h, w, -1)
    depth = (weights @ g.means[:, 2:]).reshape(views, h, w, 1)
    heads = model.render_heads(render)
    renders = {"rgb": heads["rgb"], "semantic": heads["semantic"], "depth": depth}
    targets = {"rgb": torch.rand(views, h, w, 3, generator=gen),
               "semantic": torch.randn(views, h, w, heads["semantic"].shape[-1], generator=gen),
               "depth": torch.rand(views, h, w, 1, generator=gen) + 1.0}
    return renders, targets


def test_shapes_and_dtypes_through_the_model():
    model = _model()
    pts = _scene()
    out = model(pts)
    n, b = pts["coord"].shape[0], 2
    m = out["sparse_feat"].shape[0]
    d, c, lat = model.feat_dim, model.encoder.out_channels, model.cfg.latent_dim
    expected = {"feat": (n, d), "splat_feat": (n, d), "recon_xyz": (n, 3), "recon_rgb": (n, 3),
                "coord_norm": (n, 3), "center": (b, 3), "scale": (b,), "sparse_coord": (m, 3),
                "sparse_feat": (m, c), "mu_f": (m, lat), "logvar_f": (m, lat), "z_f": (m, lat),
                "mu_p": (m, 3), "logvar_p": (m, 3), "z_p": (m, 3), "sparse_coord_hat": (m, 3),
                "sparse_feat_hat": (m, c)}
    for key, shape in expected.items():
        assert tuple(out[key].shape) == shape, key
        assert out[key].dtype == torch.float32, key
        assert torch.isfinite(out[key]).all(), key
    assert out["sparse_batch"].dtype == out["voxel_inverse"].dtype == torch.int64
    assert 1 < m < n and set(out["sparse_batch"].tolist()) == {0, 1}
    assert float(out["coord_norm"].abs().max()) <= 1.0 + 1e-6
    assert float(out["sparse_coord"].abs().max()) <= 1.0 + 1e-6
    # points of one voxel share their dense feature
    inv = out["voxel_inverse"]
    voxels = int(inv.max()) + 1
    assert m < voxels < n  # some voxels hold several points
    first = torch.full((voxels,), n).scatter_reduce(0, inv, torch.arange(n), "amin")
    assert torch.equal(out["feat"], out["feat"][first[inv]])
    # offsets are accepted instead of a batch vector
    model.eval()
    with torch.no_grad():
        a = model(pts)["feat"]
        bb = model({"coord": pts["coord"], "color": pts["color"], "offset": torch.tensor([1200, 2000])})["feat"]
    assert torch.equal(a, bb)


def test_gradients_reach_every_parameter():
    for kw in ({}, {"splat_color": True}, {"plvae": False}):
        model = _model(**kw).train()
        g_theta = model.build_reasoning()
        torch.manual_seed(1)
        out = model(_scene())
        renders, targets = _fake_render(model, out, g_theta)
        loss = total_loss(out, renders, targets, w=0.5)["total"]
        loss.backward()
        missing = [name for name, p in model.named_parameters()
                   if p.grad is None or not torch.isfinite(p.grad).all() or float(p.grad.abs().sum()) == 0.0]
        assert not missing, (kw, missing)
        # G_theta's output layer starts at zero (an untrained G_theta returns its geometric prior),
        # so at step 0 only that layer gets gradient; it must.
        assert float(g_theta.mlp[-1].weight.grad.abs().sum()) > 0.0


def test_output_is_deterministic_for_a_fixed_seed():
    pts = _scene()
    results = []
    for _ in range(3):
        model = _model().train()  # training mode: shuffled orders and sampled latents
        torch.manual_seed(123)
        out = model(pts)
        renders, targets = _fake_render(model, out, model.build_reasoning())
        total_loss(out, renders, targets, w=0.5)["total"].backward()
        results.append([out["feat"].detach(), out["z_f"].detach()]
                       + [p.grad.clone() for p in model.parameters()])
    for run in results[1:]:
        assert all(torch.equal(x, y) for x, y in zip(results[0], run))
    # a different seed samples different latents
    model = _model().train()
    torch.manual_seed(124)
    assert not torch.equal(model(pts)["z_f"], results[0][1])


def test_encode_returns_mu_in_eval_mode():
    model = _model().eval()
    pts = _scene()
    with torch.no_grad():
        z = model.encode(pts)
        out = model(pts)
    assert torch.equal(z["z_f"], out["mu_f"]) and torch.equal(z["z_p"], out["mu_p"])
    assert z["z_f"].shape == (out["sparse_feat"].shape[0], model.cfg.latent_dim)
    assert torch.equal(z["batch"], out["sparse_batch"])
    # training mode: encode() gives forward()'s sampled latents, which are not the means
    model.train()
    with torch.no_grad():
        torch.manual_seed(0)
        zt = model.encode(pts)
        torch.manual_seed(0)
        ft = model(pts)
    assert torch.equal(zt["z_f"], ft["z_f"]) and not torch.allclose(ft["z_f"], ft["mu_f"])


def test_ablations_and_registry():
    assert {"tiny", "small", "base"} <= set(available_configs())
    no_vae = _model(plvae=False)
    assert no_vae.plvae is None
    out = no_vae.eval()(_scene())
    assert "mu_f" not in out
    z = no_vae.encode(_scene())
    assert torch.equal(z["z_f"], out["sparse_feat"])
    colour = _model(splat_color=True)
    out = colour(_scene())
    assert out["splat_feat"].shape[1] == colour.feat_dim + 3 == colour.splat_dim
    assert torch.equal(out["splat_feat"][:, -3:], out["color_splat"])
    fixed = _model(reasoned_geometry=False).eval()
    g_theta = fixed.build_reasoning()
    with torch.no_grad():
        out = fixed(_scene())
        g = g_theta(out["coord"], out["feat"])
    n = out["coord"].shape[0]
    assert torch.equal(g.means, out["coord"]) and torch.equal(g.opacities, torch.ones(n))
    assert torch.equal(g.scales, torch.full((n, 3), 0.001))
    assert torch.equal(g.quats, torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(n, 4))
    assert not list(g_theta.parameters())  # nothing to learn in the ablation
    assert _model().build_reasoning().reasoned_geometry
    base = model_config("base")
    assert base.backbone.enc_channels == (32, 64, 128, 256, 512) and base.backbone.enc_depths == (2, 2, 2, 6, 2)
    with pytest.raises(ValueError, match="overrides"):
        model_config("tiny", not_a_field=1)
    with pytest.raises(ValueError, match="name"):
        build_model("huge")


def test_bad_inputs_raise_value_errors():
    model = _model()
    pts = _scene()
    with pytest.raises(ValueError, match="coord"):
        model({"coord": pts["coord"][:, :2], "color": pts["color"]})
    with pytest.raises(ValueError, match="color"):
        model({"coord": pts["coord"]})
    with pytest.raises(ValueError, match="batch"):
        model({"coord": pts["coord"], "color": pts["color"], "batch": pts["batch"][:10]})
