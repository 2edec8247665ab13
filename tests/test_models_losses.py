"""Losses against closed forms and explicit per-view / per-point sums; PL-VAE pieces; teachers."""

import math

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from splatkit.models.heads import ReconstructionHead, RenderHeads
from splatkit.models.losses import (AnnealSchedule, kl_loss, kl_standard_normal, recon_loss,
                                    render_loss, total_loss, vae_loss)
from splatkit.models.plvae import PLVAE, reparameterize, segment_softmax
from splatkit.models.teacher import (BACKGROUND_ID, ModuleTeacher, SegmentationEmbeddingTeacher,
                                     load_teacher)


def test_kl_equals_torch_distributions_closed_form():
    gen = torch.Generator().manual_seed(0)
    mu_f, logvar_f = torch.randn(50, 8, generator=gen), torch.randn(50, 8, generator=gen)
    mu_p, logvar_p = torch.randn(50, 3, generator=gen), torch.randn(50, 3, generator=gen)
    prior = Normal(0.0, 1.0)
    ref_f = kl_divergence(Normal(mu_f, torch.exp(0.5 * logvar_f)), prior).sum(-1)
    ref_p = kl_divergence(Normal(mu_p, torch.exp(0.5 * logvar_p)), prior).sum(-1)
    torch.testing.assert_close(kl_standard_normal(mu_f, logvar_f), ref_f)
    torch.testing.assert_close(kl_loss(mu_f, logvar_f, mu_p, logvar_p), ref_f.mean() + ref_p.mean())
    assert float(kl_standard_normal(torch.zeros(4, 3), torch.zeros(4, 3)).abs().max()) == 0.0


def test_render_loss_per_view_with_depth_only_on_valid_pixels():
    gen = torch.Generator().manual_seed(1)
    v, h, w, ds = 3, 5, 4, 6
    pr, gr = torch.rand(v, h, w, 3, generator=gen), torch.rand(v, h, w, 3, generator=gen)
    pd = torch.rand(v, h, w, 1, generator=gen, requires_grad=True)
    gd = torch.rand(v, h, w, 1, generator=gen) + 0.5
    gd[0, :2] = 0.0  # background
    gd[1, 0, 0] = float("nan")
    gd[2] = 0.0  # a view without any valid pixel contributes 0
    ps, gs = torch.randn(v, h, w, ds, generator=gen), torch.randn(v, h, w, ds, generator=gen)
    out = render_loss(pr, gr, pd, gd, ps, gs, beta=(1.0, 0.2, 0.1))
    depth_terms = []
    for i in range(v):
        ok = torch.isfinite(gd[i]) & (gd[i] > 0)
        depth_terms.append((pd[i][ok] - gd[i][ok]).abs().mean() if ok.any() else torch.tensor(0.0))
    depth = torch.stack(depth_terms).mean()
    rgb = torch.stack([(pr[i] - gr[i]).abs().mean() for i in range(v)]).mean()
    sem = torch.stack([(ps[i] - gs[i]).abs().mean() for i in range(v)]).mean()
    torch.testing.assert_close(out["depth"], depth)
    torch.testing.assert_close(out["rgb"], rgb)
    torch.testing.assert_close(out["render"], rgb + 0.2 * depth + 0.1 * sem)
    out["render"].backward()
    assert torch.isfinite(pd.grad).all()
    assert float(pd.grad[0, :2].abs().max()) == 0.0 and float(pd.grad[2].abs().max()) == 0.0
    with pytest.raises(ValueError, match="depth"):
        render_loss(pr, gr, pd[..., 0], gd, ps, gs)


def test_point_losses_are_per_point_l1_norms():
    gen = torch.Generator().manual_seed(2)
    a, b, c, d = (torch.randn(40, 3, generator=gen) for _ in range(4))
    torch.testing.assert_close(recon_loss(a, b, c, d), ((a - b).abs().sum() + (c - d).abs().sum()) / 40)
    f, g = torch.randn(40, 16, generator=gen), torch.randn(40, 16, generator=gen)
    torch.testing.assert_close(vae_loss(a, b, f, g, (1.0, 0.1)),
                               ((a - b).abs().sum() + 0.1 * (f - g).abs().sum()) / 40)


def test_anneal_schedule():
    for kind in ("linear", "cosine", "exp"):
        s = AnnealSchedule(1.0, 0.1, steps=100, kind=kind)
        values = [s(t) for t in range(0, 130, 5)]
        assert math.isclose(values[0], 1.0) and math.isclose(s(100), 0.1) and math.isclose(s(10_000), 0.1)
        assert all(x >= y - 1e-12 for x, y in zip(values, values[1:]))
    assert math.isclose(AnnealSchedule(kind="linear", steps=10)(5), 0.55)
    assert math.isclose(AnnealSchedule(kind="cosine", steps=10)(5), 0.55)
    assert math.isclose(AnnealSchedule(kind="exp", steps=10)(5), math.sqrt(0.1))
    assert AnnealSchedule(0.7, kind="constant")(123) == 0.7
    with pytest.raises(ValueError, match="kind"):
        AnnealSchedule(kind="step")


def _fake_outputs(gen, plvae=True):
    out = {k: torch.randn(30, 3, generator=gen) for k in ("recon_xyz", "coord_norm", "recon_rgb", "color")}
    if plvae:
        out.update({k: torch.randn(7, 3, generator=gen) for k in ("sparse_coord", "sparse_coord_hat",
                                                                 "mu_p", "logvar_p")})
        out.update({k: torch.randn(7, 5, generator=gen) for k in ("vae_feat", "sparse_feat_hat",
                                                                 "mu_f", "logvar_f")})
    return out


def test_total_loss_is_the_papers_sum():
    gen = torch.Generator().manual_seed(3)
    out = _fake_outputs(gen)
    renders = {"rgb": torch.rand(2, 4, 4, 3, generator=gen), "depth": torch.rand(2, 4, 4, generator=gen),
               "semantic": torch.randn(2, 4, 4, 5, generator=gen)}
    targets = {"rgb": torch.rand(2, 4, 4, 3, generator=gen), "depth": torch.rand(2, 4, 4, generator=gen),
               "semantic": torch.randn(2, 4, 4, 5, generator=gen)}
    w = 0.3
    got = total_loss(out, renders, targets, w)
    l_render = render_loss(renders["rgb"], targets["rgb"], renders["depth"], targets["depth"],
                           renders["semantic"], targets["semantic"])["render"]
    l_recon = recon_loss(out["recon_xyz"], out["coord_norm"], out["recon_rgb"], out["color"])
    l_vae = vae_loss(out["sparse_coord"], out["sparse_coord_hat"], out["vae_feat"], out["sparse_feat_hat"])
    l_kl = kl_loss(out["mu_f"], out["logvar_f"], out["mu_p"], out["logvar_p"])
    torch.testing.assert_close(got["total"], (1 - w) * l_render + w * l_recon + l_vae + l_kl)
    half_kl = total_loss(out, renders, targets, w, kl_weight=0.5)["total"]
    torch.testing.assert_close(half_kl, (1 - w) * l_render + w * l_recon + l_vae + 0.5 * l_kl)
    no_vae = total_loss(_fake_outputs(torch.Generator().manual_seed(3), plvae=False), None, {}, 1.0)
    assert float(no_vae["vae"]) == 0.0 and float(no_vae["kl"]) == 0.0
    torch.testing.assert_close(no_vae["total"], no_vae["recon"])
    with pytest.raises(ValueError, match="w"):
        total_loss(out, None, {}, 1.5)


def test_segment_softmax_and_reparameterize():
    scores = torch.randn(9, 2)
    batch = torch.tensor([0, 0, 1, 1, 1, 0, 2, 2, 1])
    a = segment_softmax(scores, batch, 3)
    for b in range(3):
        torch.testing.assert_close(a[batch == b], torch.softmax(scores[batch == b], dim=0))
    mu, logvar = torch.randn(2000, 2), torch.full((2000, 2), math.log(4.0))
    assert torch.equal(reparameterize(mu, logvar, sample=False), mu)
    torch.manual_seed(0)
    z = reparameterize(mu, logvar)
    assert abs(float((z - mu).std()) - 2.0) < 0.1


def test_plvae_shapes_eval_uses_mu_and_points_independent_across_batches():
    torch.manual_seed(0)
    vae = PLVAE(feat_channels=12, latent_dim=5, hidden=16, pool_heads=4)
    feat, coord = torch.randn(20, 12), torch.rand(20, 3) * 2 - 1
    batch = torch.tensor([0] * 12 + [1] * 8)
    out = vae.train()(feat, coord, batch)
    assert out["z_f"].shape == (20, 5) and out["z_p"].shape == (20, 3)
    assert out["feat_hat"].shape == (20, 12) and out["coord_hat"].shape == (20, 3)
    assert not torch.equal(out["z_f"], out["mu_f"])
    ev = vae.eval()(feat, coord, batch)
    assert torch.equal(ev["z_f"], ev["mu_f"]) and torch.equal(ev["z_p"], ev["mu_p"])
    # the global descriptor pools per batch element: changing element 1 leaves element 0 unchanged
    feat2 = feat.clone()
    feat2[15] += 3.0
    ev2 = vae(feat2, coord, batch)
    torch.testing.assert_close(ev2["mu_f"][:12], ev["mu_f"][:12])
    assert not torch.allclose(ev2["mu_f"][12:], ev["mu_f"][12:])


def test_heads():
    heads = RenderHeads(feat_dim=8, semantic_dim=6, hidden=16)
    with torch.no_grad():
        out = heads(torch.randn(2, 5, 4, 8))
    assert out["rgb"].shape == (2, 5, 4, 3) and out["semantic"].shape == (2, 5, 4, 6)
    assert float(out["rgb"].min()) >= 0.0 and float(out["rgb"].max()) <= 1.0
    colour = RenderHeads(feat_dim=8, semantic_dim=6, hidden=16, splat_color=True)
    render = torch.randn(2, 5, 4, 11)
    out = colour(render)
    assert torch.equal(out["rgb"], render[..., 8:]) and colour.h_c is None
    with pytest.raises(ValueError, match="render"):
        colour(torch.randn(2, 5, 4, 8))
    with torch.no_grad():
        xyz, rgb = ReconstructionHead(8, 16)(torch.randn(10, 8))
    assert xyz.shape == rgb.shape == (10, 3)
    assert float(rgb.min()) >= 0.0 and float(rgb.max()) <= 1.0


def test_segmentation_embedding_teacher():
    seg = torch.tensor([[[3, 3, BACKGROUND_ID], [7, 3, 7]]])  # [V=1, H=2, W=3]
    t = SegmentationEmbeddingTeacher(dim=16, seed=5)
    f = t(torch.rand(1, 2, 3, 3), seg)
    assert f.shape == (1, 2, 3, 16) and f.dtype == torch.float32
    assert torch.equal(f[0, 0, 0], f[0, 0, 1]) and torch.equal(f[0, 0, 0], f[0, 1, 1])
    assert float(f[0, 0, 2].abs().max()) == 0.0
    torch.testing.assert_close(f[0, 1, 0].norm(), torch.tensor(1.0))
    assert abs(float(f[0, 0, 0] @ f[0, 1, 0])) < 0.99
    # a pure function of (seed, id): a fresh instance reproduces it, another seed does not
    assert torch.equal(SegmentationEmbeddingTeacher(16, seed=5)(None, seg), f)
    assert not torch.equal(SegmentationEmbeddingTeacher(16, seed=6)(None, seg), f)
    with pytest.raises(ValueError, match="segmentation"):
        t(torch.rand(1, 2, 3, 3))


def test_module_teacher_and_checkpoint_loaders(tmp_path):
    from safetensors.torch import save_file

    torch.manual_seed(0)
    net = torch.nn.Conv2d(3, 4, kernel_size=2, stride=2)
    teacher = ModuleTeacher(net, dim=4, input_size=(8, 8))
    images = torch.rand(2, 6, 10, 3)
    f = teacher(images)
    assert f.shape == (2, 6, 10, 4)
    # a state dict into a freshly built architecture
    save_file(net.state_dict(), str(tmp_path / "teacher.safetensors"))
    fresh = torch.nn.Conv2d(3, 4, kernel_size=2, stride=2)
    loaded = load_teacher(str(tmp_path / "teacher.safetensors"), dim=4, net=fresh, input_size=(8, 8))
    torch.testing.assert_close(loaded(images), f)
    # a torch.export program
    program = torch.export.export(net, (torch.rand(2, 3, 8, 8),))
    torch.export.save(program, str(tmp_path / "teacher.pt2"))
    torch.testing.assert_close(load_teacher(str(tmp_path / "teacher.pt2"), dim=4, input_size=(8, 8))(images), f)
    assert isinstance(load_teacher("segmentation", dim=8), SegmentationEmbeddingTeacher)
    with pytest.raises(ValueError, match="spec"):
        load_teacher(str(tmp_path / "missing.pt"))
    with pytest.raises(ValueError, match="images"):
        teacher(torch.rand(2, 6, 10))
