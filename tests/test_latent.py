"""The PL-VAE latent carries the scene: each design option does what it claims, and a tiny run's
diagnostics (active units, KL, latent reliance) show a latent in use."""

from __future__ import annotations

import pytest
import torch

from splatkit.models import build_model, kl_loss, total_loss
from splatkit.models.losses import kl_per_dim
from splatkit.pretrain import PretrainConfig, Pretrainer, latent_diagnostics, train


def _cloud(seed: int = 0, n: int = 1500):
    g = torch.Generator().manual_seed(seed)
    coord = torch.rand(n, 3, generator=g) * torch.tensor([0.6, 0.5, 0.2])
    color = torch.rand(n, 3, generator=g)
    return {"coord": coord, "color": color}


@pytest.mark.parametrize("skip_levels", [0, 1, None])
def test_decoder_reads_encoder_features_only_at_the_levels_asked(skip_levels):
    # Colours reach the decoder through the latent and through feature skips. With the latent drawn
    # from the prior (the same draws twice), the dense features change with the input colours
    # only where skips carry encoder features.
    torch.manual_seed(0)
    model = build_model("tiny", skip_levels=skip_levels).eval()
    a = _cloud()
    b = {"coord": a["coord"], "color": 1.0 - a["color"]}
    with torch.no_grad():
        torch.manual_seed(7)
        fa = model(a, latent="prior")["feat"]
        torch.manual_seed(7)
        fb = model(b, latent="prior")["feat"]
        fm = model(a)["feat"]
    if skip_levels == 0:
        assert torch.equal(fa, fb)
    else:
        assert (fa - fb).abs().max() > 1e-3
    assert (fa - fm).abs().max() > 1e-3  # the latent matters either way


def test_skip_levels_is_checked():
    with pytest.raises(ValueError, match="skip_levels"):
        build_model("tiny", skip_levels=-1)


@pytest.mark.parametrize("standardize", [True, False])
def test_the_pl_vae_sees_p_sparse_standardised_per_channel(standardize):
    # What the PL-VAE encodes and L_vae reconstructs: P_sparse's features, with vae_standardize
    # shifted and scaled per channel to mean 0 and variance 1 over the cloud's points (float64
    # statistics here); without it, the encoder's features as they are.
    torch.manual_seed(0)
    model = build_model("tiny", vae_standardize=standardize).train()
    out = model(_cloud(2))
    raw, seen = out["sparse_feat"].detach().double(), out["vae_feat"].detach().double()
    if standardize:
        expect = (raw - raw.mean(0)) / torch.sqrt(raw.var(0, unbiased=False) + 1e-5)
        assert torch.allclose(seen, expect, atol=1e-4)
        assert seen.mean(0).abs().max() < 1e-4
    else:
        assert torch.equal(seen, raw)
    losses = total_loss(out, None, {}, w=0.0)
    recon = (0.1 * (out["vae_feat"] - out["sparse_feat_hat"]).abs().sum(1)
             + (out["sparse_coord"] - out["sparse_coord_hat"]).abs().sum(1)).mean()
    assert torch.allclose(losses["vae"], recon)


@pytest.mark.parametrize("standardize", [False, True])
def test_routed_pl_vae_losses_train_the_pl_vae_only(standardize):
    # vae_grad_to_encoder=False: the same forward values, the same gradient of every parameter
    # outside the encoder, and encoder gradients equal to those of L_recon (here the losses that
    # reach P_dense) alone in the end-to-end model: L_vae and L_KL no longer reach the encoder.
    cloud = {k: v.double() for k, v in _cloud(3).items()}  # float64: the sums agree to rounding
    grads, outs = {}, {}
    for routed in (False, True):
        torch.manual_seed(0)
        model = build_model("tiny", vae_standardize=standardize, vae_grad_to_encoder=not routed).double().train()
        torch.manual_seed(1)
        out = model(cloud)
        losses = total_loss(out, None, {}, w=1.0)
        params = dict(model.named_parameters())
        g_all = torch.autograd.grad(losses["total"], list(params.values()), allow_unused=True, retain_graph=True)
        g_rec = torch.autograd.grad(losses["recon"], list(params.values()), allow_unused=True)
        zero = [torch.zeros_like(p) for p in params.values()]
        grads[routed] = {n: (a if a is not None else z, r if r is not None else z)
                         for n, a, r, z in zip(params, g_all, g_rec, zero)}
        outs[routed] = out
    for key in ("feat", "z_f", "z_p", "mu_f", "sparse_feat_hat", "sparse_coord_hat"):
        assert torch.equal(outs[False][key], outs[True][key]), key
    assert torch.equal(outs[True]["decoder_feat"], outs[True]["sparse_feat_hat"])
    enc_diff = 0.0
    for name, (g_end, g_rec_end) in grads[False].items():
        g_routed = grads[True][name][0]
        if name.startswith("encoder."):
            assert torch.allclose(g_routed, g_rec_end, rtol=1e-9, atol=1e-12), name
            enc_diff += float((g_end - g_rec_end).abs().sum())
        else:
            assert torch.allclose(g_routed, g_end, rtol=1e-9, atol=1e-12), name
    assert enc_diff > 1e-3  # end to end, L_vae and L_KL do move the encoder


@pytest.mark.parametrize("residual", [True, False])
def test_coordinates_decoded_from_z_p_alone(residual):
    # vae_coord_from_position: p^ = MLP(z^p) (+ z^p), whatever z^f holds; f^ still reads both.
    from splatkit.models.plvae import PLVAE

    torch.manual_seed(0)
    vae = PLVAE(16, latent_dim=8, coord_residual=residual, coord_from_position=True).eval()
    z_f, z_p = torch.randn(20, 8), torch.randn(20, 3)
    coord, feat = vae.decode(z_f, z_p)
    coord2, feat2 = vae.decode(torch.randn(20, 8), z_p)
    assert torch.equal(coord, coord2) and (feat - feat2).abs().max() > 1e-3
    assert torch.allclose(coord, vae.dec_coord(z_p) + (z_p if residual else 0.0))
    joint = PLVAE(16, latent_dim=8, coord_residual=residual).eval()
    assert (joint.decode(z_f, z_p)[0] - joint.decode(torch.randn(20, 8), z_p)[0]).abs().max() > 1e-4


def test_routed_pl_vae_in_eval_mode_uses_mu_and_draws_nothing():
    cloud = _cloud(4)
    torch.manual_seed(0)
    model = build_model("tiny", vae_grad_to_encoder=False).eval()
    torch.manual_seed(5)
    before = torch.get_rng_state()
    out = model(cloud)  # gradients recorded: the routed path runs
    assert torch.equal(torch.get_rng_state(), before)
    assert torch.equal(out["z_f"], out["mu_f"]) and torch.equal(out["decoder_feat"], out["sparse_feat_hat"])
    assert out["decoder_feat"].requires_grad


def test_routed_pl_vae_noise_is_checked():
    model = build_model("tiny").plvae
    feat, coord = torch.randn(5, model.feat_channels), torch.randn(5, 3)
    with pytest.raises(ValueError, match="noise"):
        model(feat, coord, torch.zeros(5, dtype=torch.long), noise=(torch.randn(4, model.latent_dim), torch.randn(5, 3)))


def test_detached_vae_target_sends_no_gradient_into_the_encoder():
    # With z drawn from the prior, P^_sparse does not depend on the encoder: L_vae reaches the
    # encoder only through its target, P_sparse, which the default detaches.
    cloud = _cloud(1)
    for detach in (True, False):
        torch.manual_seed(0)
        model = build_model("tiny").train()
        out = model(cloud, latent="prior")
        losses = total_loss(out, None, {}, w=0.0, kl_weight=0.0, detach_vae_target=detach)
        losses["vae"].backward()
        enc = sum(float(p.grad.abs().sum()) for p in model.encoder.parameters() if p.grad is not None)
        vae = sum(float(p.grad.abs().sum()) for p in model.plvae.parameters() if p.grad is not None)
        assert vae > 0
        assert (enc == 0.0) == detach, (detach, enc)


def test_free_bits_leave_small_dimensions_without_gradient():
    torch.manual_seed(0)
    mu = torch.zeros(50, 4)
    mu[:, 0] = torch.randn(50) * 2.0  # dimension 0 carries ~2 nats, the others about none
    mu[:, 1] = torch.randn(50) * 0.05
    mu.requires_grad_()
    logvar = torch.zeros(50, 4, requires_grad=True)
    mp, lp = torch.zeros(50, 3), torch.zeros(50, 3)
    per_dim = kl_per_dim(mu.detach(), logvar.detach())
    lam = 0.1
    loss = kl_loss(mu, logvar, mp, lp, free_bits=lam)
    expected = float(per_dim.clamp_min(lam).sum()) + 3 * lam  # the coordinate dims carry 0 < lam
    assert abs(float(loss.detach()) - expected) < 1e-5
    loss.backward()
    assert mu.grad[:, 0].abs().sum() > 0 and mu.grad[:, 1:].abs().sum() == 0
    # without free bits every dimension is pulled to the prior
    mu.grad = None
    kl_loss(mu, logvar, mp, lp).backward()
    assert mu.grad[:, 1].abs().sum() > 0
    with pytest.raises(ValueError, match="free_bits"):
        kl_loss(mu, logvar, mp, lp, free_bits=-1.0)


def test_kl_warmup_ramps_the_weight():
    cfg = PretrainConfig(kl_weight=0.5, kl_warmup_steps=10)
    assert cfg.kl_at(0) == 0.0 and cfg.kl_at(5) == pytest.approx(0.25) and cfg.kl_at(50) == 0.5
    assert PretrainConfig(kl_weight=0.5).kl_at(0) == 0.5
    with pytest.raises(ValueError, match="kl_weight"):
        PretrainConfig(kl_weight=-1.0).check()


def test_vae_feat_weight_is_omega_2_of_l_vae(pretrain_dataset):
    # The pipeline's L_vae with vae_feat_weight = a: coordinates at weight 1, features at a, and the
    # latent points' colours at vae_color_weight (1 by default).
    sample = pretrain_dataset[0]
    vae = {}
    for a in (0.1, 0.0):
        torch.manual_seed(0)
        module = Pretrainer(PretrainConfig(semantic_dim=8, max_points=500, vae_feat_weight=a)).eval()
        with torch.no_grad():
            losses, r = module(sample, 0.5)
        z = r["latent"]
        coord = (z["sparse_coord"] - z["sparse_coord_hat"]).abs().sum(1).mean()
        feat = (z["vae_feat"] - z["sparse_feat_hat"]).abs().sum(1).mean()
        colour = (z["sparse_color"] - z["sparse_color_hat"]).abs().sum(1).mean()
        assert module.cfg.vae_color_weight == 1.0
        assert torch.allclose(losses["vae"], coord + a * feat + colour, rtol=1e-5), a
        vae[a] = float(losses["vae"])
    assert vae[0.1] > vae[0.0]
    with pytest.raises(ValueError, match="vae_feat_weight"):
        PretrainConfig(vae_feat_weight=-0.1).check()
    with pytest.raises(ValueError, match="vae_feat_weight"):
        PretrainConfig(vae_feat_weight=float("nan")).check()


def _tiny_run(tmp_path, dataset, **kw):
    cfg = PretrainConfig(out_dir=str(tmp_path / "run"), steps=120, lr=3e-3, warmup_steps=4, max_points=800,
                         semantic_dim=8, log_every=10, image_every=0, ckpt_every=100, progress=False, seed=3, **kw)
    torch.manual_seed(cfg.seed)
    train(cfg, dataset, resume=False)
    from splatkit.pretrain import load_pretrained

    module = load_pretrained(tmp_path / "run" / "checkpoint.safetensors")
    return latent_diagnostics(module, dataset, seed=0)


def test_tiny_run_uses_its_latent(pretrain_dataset, tmp_path):
    # 120 steps on the small dataset, the default against the design as it was (BatchNorm, encoder
    # features at every decoder level, the L_vae target not detached, the whole KL, no colour
    # target), whose posterior is the prior here: 0 active units, 0.003 nats, P_dense moved by 0.2%.
    d = _tiny_run(tmp_path / "default", pretrain_dataset)
    old = _tiny_run(tmp_path / "old", pretrain_dataset, point_norm="batch", vae_standardize=False,
                    vae_color_weight=0.0, skip_levels=99, detach_vae_target=False, kl_free_bits=0.0)
    assert old["latent_active_units_f"] == 0 and old["latent_kl_f"] < 0.1, old
    assert d["latent_dim"] == 32 and d["latent_points"] > 20 and len(d["latent_kl_f_per_dim"]) == 32
    assert d["latent_active_units_f"] >= 8, d
    assert d["latent_kl_f"] > 1.0, d  # nats per latent point
    # what the decoder restores comes through z: z from the prior moves P_dense (1.9% at this
    # seed) well beyond what it moves the collapsed design's
    assert d["latent_dense_change"] > max(0.01, 5 * old["latent_dense_change"]), (d, old)
    # the render loss itself barely leans on z this early (docs/pretraining.md): it is reported
    assert d["render_loss_prior"] > 0 and abs(d["latent_reliance"]) < 10


def test_diagnostics_without_a_plvae_are_empty(pretrain_dataset):
    cfg = PretrainConfig(plvae=False, semantic_dim=8, max_points=500)
    assert latent_diagnostics(Pretrainer(cfg), pretrain_dataset) == {}


def test_diagnostics_leave_the_rng_and_mode_alone(pretrain_dataset):
    cfg = PretrainConfig(semantic_dim=8, max_points=500)
    module = Pretrainer(cfg).train()
    torch.manual_seed(11)
    before = torch.get_rng_state()
    latent_diagnostics(module, pretrain_dataset, indices=[0])
    assert torch.equal(torch.get_rng_state(), before) and module.training


def test_color_jitter_recolours_each_object_in_cloud_and_views_alike():
    from splatkit.pretrain import jitter_colors

    g = torch.Generator().manual_seed(0)
    colors = torch.rand(90, 3, generator=g) * 0.8 + 0.1
    inst = torch.arange(90) % 3 - 1  # background, instance 0, instance 1
    images = colors[:60].reshape(2, 5, 6, 3).clone()  # the views show the same points
    seg = inst[:60].reshape(2, 5, 6).clone()
    sample = {"colors": colors, "images": images, "segmentation": seg, "point_instances": inst,
              "instance_classes": torch.tensor([2, 3]), "points": torch.zeros(90, 3)}
    assert jitter_colors(sample, 0.0, 0.0, g) is sample
    a = jitter_colors(sample, 0.5, 0.5, torch.Generator().manual_seed(1))
    b = jitter_colors(sample, 0.5, 0.5, torch.Generator().manual_seed(1))
    assert torch.equal(a["colors"], b["colors"]) and torch.equal(a["images"], b["images"])  # seeded
    torch.testing.assert_close(a["images"].reshape(-1, 3), a["colors"][:60])  # the same transform per instance
    assert torch.equal(a["teacher_images"], images) and torch.equal(sample["colors"], colors)  # originals kept
    assert a["colors"].min() >= 0 and a["colors"].max() <= 1
    # each instance has its own transform: a colour shared by two instances maps to two colours
    same = {"colors": torch.full((3, 3), 0.5), "images": torch.full((1, 1, 3, 3), 0.5),
            "segmentation": torch.tensor([[[-1, 0, 1]]]), "point_instances": torch.tensor([-1, 0, 1]),
            "instance_classes": torch.tensor([2, 3]), "points": torch.zeros(3, 3)}
    c = jitter_colors(same, 0.0, 1.0, torch.Generator().manual_seed(2))["colors"]
    assert (c[0] - c[1]).abs().max() > 0.01 and (c[1] - c[2]).abs().max() > 0.01
    c = jitter_colors(same, 1.0, 0.0, torch.Generator().manual_seed(2))["colors"]  # one light for all
    assert torch.equal(c[0], c[1]) and torch.equal(c[1], c[2]) and (c[0] - 0.5).abs().max() > 0.01
    with pytest.raises(ValueError, match="color_jitter"):
        PretrainConfig(color_jitter=1.5).check()


def test_yaw_jitter_turns_cloud_and_cameras_together(pretrain_dataset):
    # Every point projects to the same pixel at the same depth in every view after the turn, the
    # cloud itself moves, and the workspace mask of the targets is unchanged.
    from splatkit.pretrain import in_workspace, jitter_pose

    s = pretrain_dataset[0]
    assert jitter_pose(s, 0.0, torch.Generator().manual_seed(0)) is s
    t = jitter_pose(s, 1.0, torch.Generator().manual_seed(3))
    again = jitter_pose(s, 1.0, torch.Generator().manual_seed(3))
    assert torch.equal(t["points"], again["points"])  # seeded
    p0, p1 = s["points"].double(), t["points"].double()
    # a rigid turn about a vertical axis: heights and pairwise distances kept, positions moved
    torch.testing.assert_close(p1[:, 2], p0[:, 2], atol=1e-6, rtol=0)
    torch.testing.assert_close(torch.cdist(p1[:200], p1[:200]), torch.cdist(p0[:200], p0[:200]), atol=1e-5, rtol=0)
    assert (p1 - p0).abs().max() > 0.05
    for v in range(s["viewmats"].shape[0]):
        a = p0 @ s["viewmats"][v, :3, :3].double().T + s["viewmats"][v, :3, 3].double()
        b = p1 @ t["viewmats"][v, :3, :3].double().T + t["viewmats"][v, :3, 3].double()
        torch.testing.assert_close(b, a, atol=1e-5, rtol=0)  # same camera-space points: same pixels and depths
    views = s["target_views"]
    m0 = in_workspace(s["depths"][views], s["Ks"][views], s["viewmats"][views], s["workspace"])
    module = Pretrainer(PretrainConfig(teacher="class", semantic_dim=8))
    size = tuple(s["depths"].shape[-2:])
    m1 = module.targets(t, views, size, t["Ks"][views], t["viewmats"][views])["depth_valid"]
    assert torch.equal(m0, m1) and m0.any() and not m0.all()
    with pytest.raises(ValueError, match="yaw_jitter"):
        PretrainConfig(yaw_jitter=-0.1).check()


def test_vae_colour_target_is_each_latent_points_mean_input_colour():
    # vae_color: sparse_color is the mean colour of the input points whose voxel pooled into each
    # P_sparse point. Brute force: a point belongs to the P_sparse point of its batch element whose
    # grid cell is its own voxel's grid cell shifted right by the poolings' levels.
    from splatkit.models.point import normalize_coords, voxelize

    torch.manual_seed(0)
    model = build_model("tiny", vae_color=True).eval()
    a, b = _cloud(5, 900), _cloud(6, 700)
    cloud = {"coord": torch.cat([a["coord"], b["coord"] + 3.0]), "color": torch.cat([a["color"], b["color"]]),
             "batch": torch.cat([torch.zeros(900, dtype=torch.long), torch.ones(700, dtype=torch.long)])}
    with torch.no_grad():
        out = model(cloud)
    bb = model.cfg.backbone
    levels = sum((s - 1).bit_length() for s in bb.stride)
    coord_norm, _, _ = normalize_coords(cloud["coord"], cloud["batch"])
    grid, _ = voxelize(coord_norm, cloud["batch"], bb.grid_size)
    # the sparse grid coordinates, recovered from the P_sparse points' own members
    sparse = model._encode(cloud)[1]
    keys = {(int(bt), *map(int, g)): j for j, (bt, g) in enumerate(zip(sparse.batch, sparse.grid_coord))}
    cells = torch.tensor([keys[(int(bt), *map(int, g >> levels))] for bt, g in zip(cloud["batch"], grid)])
    m = sparse.coord.shape[0]
    assert torch.equal(torch.bincount(cells, minlength=m) > 0, torch.ones(m, dtype=torch.bool))
    expect = torch.stack([cloud["color"][cells == j].double().mean(0) for j in range(m)])
    assert torch.allclose(out["sparse_color"].double(), expect, atol=1e-6)
    assert out["sparse_color_hat"].shape == (m, 3)


def test_vae_colour_term_of_l_vae():
    # L_vae gains vae_color_weight * |c - c^|_1 (summed over RGB, averaged over latent points), and
    # that term trains the PL-VAE's colour head; without the weight nothing changes.
    torch.manual_seed(0)
    model = build_model("tiny", vae_color=True).train()
    out = model(_cloud(3))
    base = total_loss(out, None, {}, 0.5)["vae"]
    with_c = total_loss(out, None, {}, 0.5, vae_color_weight=2.0)["vae"]
    term = (out["sparse_color"] - out["sparse_color_hat"]).abs().sum(1).mean()
    assert torch.allclose(with_c - base, 2.0 * term, rtol=1e-5)
    with_c.backward()
    assert model.plvae.dec_color.weight.grad.abs().sum() > 0
    assert build_model("tiny").plvae.dec_color is None


@pytest.mark.parametrize("skip_coords", [True, False])
def test_positional_skips_without_absolute_coordinates(skip_coords):
    # skip_coords=False: a positional skip reads only each parent point's offset from its coarse
    # point, so moving every point of the hierarchy by one shift leaves the unpooled features as
    # they were; with absolute coordinates they change.
    from splatkit.models.point import Point
    from splatkit.models.ptv3 import SerializedUnpooling

    torch.manual_seed(0)
    up = SerializedUnpooling(8, 4, 6, skip_features=False, skip_coords=skip_coords).eval()
    parent_coord, inverse = torch.rand(30, 3), torch.randint(0, 10, (30,))
    coarse_coord, feat = torch.rand(10, 3), torch.randn(10, 8)

    def run(shift: float):
        zeros = torch.zeros(30, dtype=torch.long)
        parent = Point(coord=parent_coord + shift, feat=torch.zeros(30, 4), batch=zeros,
                       grid_coord=torch.zeros(30, 3, dtype=torch.long))
        coarse = Point(coord=coarse_coord + shift, feat=feat, batch=zeros[:10],
                       grid_coord=torch.zeros(10, 3, dtype=torch.long), pooling_parent=parent, pooling_inverse=inverse)
        with torch.no_grad():
            return up(coarse).feat

    moved = (run(0.0) - run(0.7)).abs().max()
    assert (moved < 1e-6) if not skip_coords else (moved > 1e-3)
    assert up.proj_skip[0].in_features == (6 if skip_coords else 3)


def test_skip_coordinate_noise_in_training_only():
    # skip_coord_noise: in training the positional skip reads coordinates + std * N(0, 1) (one draw
    # from torch's generator), offsets untouched; in evaluation it reads the coordinates as they are.
    from splatkit.models.point import Point
    from splatkit.models.ptv3 import PTv3Config, SerializedUnpooling
    from splatkit.pretrain import PretrainConfig

    torch.manual_seed(0)
    up = SerializedUnpooling(8, 4, 6, skip_features=False, norm="layer", skip_coord_noise=0.25)
    parent_coord, inverse = torch.rand(30, 3), torch.randint(0, 10, (30,))
    coarse_coord, feat = torch.rand(10, 3), torch.randn(10, 8)
    zeros = torch.zeros(30, dtype=torch.long)
    parent = Point(coord=parent_coord, feat=torch.zeros(30, 4), batch=zeros, grid_coord=torch.zeros(30, 3, dtype=torch.long))
    coarse = Point(coord=coarse_coord, feat=feat, batch=zeros[:10], grid_coord=torch.zeros(10, 3, dtype=torch.long),
                   pooling_parent=parent, pooling_inverse=inverse)
    offset = parent_coord - coarse_coord[inverse]

    def by_hand(coord):
        with torch.no_grad():
            return up.proj_skip(torch.cat([coord, offset], 1)) + up.proj(feat)[inverse]

    torch.manual_seed(7)
    with torch.no_grad():
        trained = up.train()(coarse).feat
    torch.manual_seed(7)
    noisy = parent_coord + 0.25 * torch.randn(30, 3)
    assert torch.allclose(trained, by_hand(noisy), atol=1e-6)
    assert (trained - by_hand(parent_coord)).abs().max() > 1e-2
    with torch.no_grad():
        assert torch.allclose(up.eval()(coarse).feat, by_hand(parent_coord), atol=1e-6)
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="skip_coord_noise"):
            PTv3Config(skip_coord_noise=bad).validate()
        with pytest.raises(ValueError, match="skip_coord_noise"):
            PretrainConfig(skip_coord_noise=bad).check()


@pytest.mark.parametrize("point_norm", ["batch", "layer"])
def test_point_norm_decides_whether_other_scenes_change_a_scenes_features(point_norm):
    # point_norm="batch" (Pointcept's BatchNorm) normalises the stem, poolings and unpoolings in
    # training with the statistics of every point of the step, so a second scene in the batch changes
    # the first one's P_sparse; "layer" normalises each point on its own: the first scene's features
    # are the same alone or batched, and the same in training and evaluation.
    torch.manual_seed(0)
    model = build_model("tiny", point_norm=point_norm, drop_path=0.0, shuffle_orders=False).train()
    a, b = _cloud(7, 800), _cloud(8, 600)
    both = {"coord": torch.cat([a["coord"], b["coord"]]), "color": torch.cat([a["color"], b["color"]]),
            "batch": torch.cat([torch.zeros(800, dtype=torch.long), torch.ones(600, dtype=torch.long)])}
    with torch.no_grad():
        alone = model._encode(a)[1]
        batched = model._encode(both)[1]
        first = batched.feat[batched.batch == 0]
        model.eval()
        evaluated = model._encode(a)[1].feat
    assert first.shape == alone.feat.shape
    if point_norm == "layer":
        assert torch.allclose(first, alone.feat, atol=1e-5) and torch.allclose(evaluated, alone.feat, atol=1e-5)
    else:
        assert (first - alone.feat).abs().max() > 1e-3 and (evaluated - alone.feat).abs().max() > 1e-3
    with pytest.raises(ValueError, match="point_norm"):
        build_model("tiny", point_norm="group")
