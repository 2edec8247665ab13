"""Push task, encoders, probe, ACT policy and metrics of the downstream evaluation (CPU)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

torch.set_num_threads(1)

from splatkit import downstream as ds  # noqa: E402
from splatkit.models import build_model  # noqa: E402
from splatkit.scenes.push_task import TASK_CLASSES, PushTask, run_episode  # noqa: E402


@pytest.fixture(scope="module")
def task() -> PushTask:
    import warp as wp

    wp.config.quiet = True
    return PushTask()


@pytest.fixture(scope="module")
def demos(task):
    return ds.collect_demos(task, range(4), chunk=4)


@pytest.fixture(scope="module")
def latent_encoder() -> ds.LatentPointEncoder:
    from splatkit.pretrain import PretrainConfig, model_from_config

    torch.manual_seed(0)
    # the z_vae code path, random weights
    return ds.LatentPointEncoder(model_from_config(PretrainConfig()), trainable=False)


@pytest.fixture(scope="module")
def trained(latent_encoder, demos):
    d, _ = demos
    policy, losses = ds.train_policy(latent_encoder, d, steps=80, batch_size=16, lr=2e-3, seed=0)
    return policy, losses


# ------------------------------------------------------------------------------------------ task


def test_expert_succeeds_and_idle_fails(task):
    seeds = range(20)
    expert = [run_episode(task, s) for s in seeds]
    assert np.mean([r["success"] for r in expert]) >= 0.9
    # the success test can fail: doing nothing leaves the object goal_dist (>= 8 cm) from a 3 cm disc
    idle = [run_episode(task, s, policy=lambda o, t: np.zeros(2)) for s in range(6)]
    assert not any(r["success"] for r in idle)
    assert all(r["final_distance"] > task.cfg.goal_dist[0] - 0.01 for r in idle)
    assert {r["obj_class"] for r in expert} == set(range(len(TASK_CLASSES)))  # both objects get drawn


def test_reset_is_seeded_and_observation_sees_the_object(task):
    o1 = task.reset(3)
    s1 = task.object_state()
    g1 = task.goal.copy()
    o2 = task.reset(3)
    assert torch.equal(o1.points, o2.points) and np.array_equal(g1, task.goal)
    assert np.allclose(task.object_state()["position"], s1["position"])
    task.reset(4)
    assert not np.allclose(task.goal, g1)
    # forced class; the object's top shows in P_raw where the simulator says it is
    obs = task.reset(5, obj_class=1)
    assert task.obj_cls == 1
    pos = task.object_state()["position"]
    above = obs.points[obs.points[:, 2] > 0.02]
    assert above.shape[0] > 10
    assert np.linalg.norm(above[:, :2].mean(0).numpy() - pos[:2]) < 0.02
    assert float(above[:, 2].max()) == pytest.approx(2 * 0.03, abs=0.01)  # cylinder height 6 cm
    # the goal marker: green table-top points around the goal the simulator task holds
    green = (obs.colors - torch.tensor(task.cfg.marker_color)).norm(dim=1) < 0.1
    assert int(green.sum()) >= 5
    assert np.linalg.norm(obs.points[green, :2].mean(0).numpy() - task.goal) < 0.02
    assert float(obs.points[green, 2].abs().max()) < 0.005
    ws = task.workspace
    assert bool(((obs.points >= ws[0] - 1e-5) & (obs.points <= ws[1] + 1e-5)).all())
    # proprio: paddle behind the object along the push direction, facing it
    d = obs.proprio[2:].numpy()
    assert np.dot(pos[:2] - obs.proprio[:2].numpy(), d) > 0.03
    assert np.allclose(obs.goal.numpy(), task.goal)


def test_step_moves_paddle_and_clips(task):
    task.reset(0)
    p0 = task.pusher_xy.copy()
    task.step(np.array([1.0, 0.0]))  # clipped to max_step
    assert np.allclose(task.pusher_xy - p0, [task.cfg.max_step, 0.0])
    q = task.sim.state_0.body_q.numpy()[task.sim.pusher_body]
    assert np.allclose(q[:2], task.pusher_xy, atol=2e-3)  # the simulated paddle followed


def test_bad_input_raises(task):
    with pytest.raises(ValueError, match="action"):
        task.step(np.zeros(3))
    with pytest.raises(ValueError, match="seed"):
        task.reset(-1)
    with pytest.raises(ValueError, match="obj_class"):
        task.reset(0, obj_class=5)
    with pytest.raises(ValueError, match="kind"):
        ds.make_encoder("resnet")
    with pytest.raises(ValueError, match="checkpoint"):
        ds.make_encoder("z_vae", "/nonexistent.safetensors")
    with pytest.raises(ValueError, match="pos"):
        ds.sine_embedding(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="clouds"):
        ds.PointNetEncoder()([])


# ------------------------------------------------------------------------------------------ encoders


def test_latent_tokens_are_world_positions(latent_encoder, demos):
    d, _ = demos
    clouds = d.clouds[:3]
    torch.manual_seed(0)
    sparse_enc = ds.LatentPointEncoder(build_model("tiny", plvae=False), trainable=False)
    tok = sparse_enc(clouds)
    assert tok.feat.shape[-1] == sparse_enc.out_dim == 128
    for b, (p, _) in enumerate(clouds):
        pos = tok.pos[b, tok.mask[b]]
        lo, hi = p.min(0).values, p.max(0).values
        # P_sparse coordinates are means of pooled points: mapped back to metres they lie in the
        # cloud's bounding box, and they spread over the table (not the normalised [-1, 1] box)
        assert bool(((pos >= lo - 1e-4) & (pos <= hi + 1e-4)).all())
        assert float((pos.max(0).values - pos.min(0).values)[:2].min()) > 0.3
    # z_vae tokens: latent size, and batching does not change a cloud's tokens (per-cloud
    # normalisation, eval mode)
    z = latent_encoder(clouds)
    assert z.feat.shape[-1] == latent_encoder.out_dim == 32
    single = latent_encoder(clouds[1:2])
    n = int(z.mask[1].sum())
    assert int(single.mask[0].sum()) == n
    assert torch.allclose(single.feat[0, :n], z.feat[1, :n], atol=1e-4)
    assert torch.allclose(single.pos[0, :n], z.pos[1, :n], atol=1e-5)


def test_pointnet_global_token_and_padding():
    torch.manual_seed(0)
    enc = ds.PointNetEncoder()
    a = (torch.rand(50, 3), torch.rand(50, 3))
    b = (torch.rand(20, 3), torch.rand(20, 3))
    tok = enc([a, b])
    assert tok.feat.shape == (2, 1, enc.out_dim)
    assert torch.allclose(tok.pos[1, 0], b[0].mean(0))
    assert torch.allclose(enc([b]).feat[0], tok.feat[1], atol=1e-6)
    items = [(torch.randn(3, 5), torch.randn(3, 3)), (torch.randn(1, 5), torch.randn(1, 3))]
    back = ds.split_tokens(ds.pad_tokens(items))
    assert all(torch.equal(x[0], y[0]) and torch.equal(x[1], y[1]) for x, y in zip(items, back))


def test_sine_embedding_values():
    e = ds.sine_embedding(torch.tensor([[0.25, 0.0, 0.5]]), num_freqs=2, max_wavelength=1.0)
    # x: sin(2 pi 0.25) = 1, sin(4 pi 0.25) = 0, cos = 0, -1
    assert torch.allclose(e[0, :4], torch.tensor([1.0, 0.0, 0.0, -1.0]), atol=1e-6)
    assert torch.allclose(e[0, 8:12], torch.tensor([0.0, 0.0, -1.0, 1.0]), atol=1e-6)


# ------------------------------------------------------------------------------------------ probe


def test_probe_loss_falls(latent_encoder, demos):
    d, _ = demos
    tokens = ds.encode_all(latent_encoder, d.clouds)
    tgt = ds.probe_targets(d.states)
    probe, losses = ds.train_probe(tokens, tgt, steps=120, batch_size=32, lr=3e-3, seed=0)
    assert np.mean(losses[-10:]) < 0.6 * np.mean(losses[:10])
    m = ds.evaluate_probe(probe, tokens, tgt)
    assert 0.0 <= m["class_acc"] <= 1.0 and m["position_mae_m"] < 0.1


def test_evaluate_probe_metrics_by_hand():
    class Fixed(torch.nn.Module):
        def forward(self, tokens):
            return {"position": torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.0, 0.0]]),
                    "orientation": torch.tensor([[math.cos(4 * 0.1), math.sin(4 * 0.1)], [1.0, 0.0]]),
                    "logits": torch.tensor([[2.0, 0.0], [2.0, 0.0]])}

    states = [{"position": [0.0, 0.0, 0.0], "yaw": 0.1 + math.pi / 2 + math.radians(5.0), "class": 0},
              {"position": [0.0, 0.3, 0.4], "yaw": 1.0, "class": 1}]
    tok = [(torch.zeros(1, 4), torch.zeros(1, 3))] * 2
    m = ds.evaluate_probe(Fixed(), tok, ds.probe_targets(states))
    assert m["position_mae_m"] == pytest.approx((0.1 + 0.5) / 2, abs=1e-6)
    assert m["xy_mae_m"] == pytest.approx((0.1 + 0.3) / 2, abs=1e-6)
    assert m["yaw_mae_deg"] == pytest.approx(5.0, abs=1e-3)  # 90 degree symmetry; cylinder ignored
    assert m["class_acc"] == pytest.approx(0.5)


# ------------------------------------------------------------------------------------------ policy


def test_policy_loss_falls(trained, demos):
    _, losses = trained
    assert np.mean(losses[-10:]) < 0.6 * np.mean(losses[:10])
    d, _ = demos
    assert d.actions.shape[1:] == (4, 2) and bool((d.actions.abs() <= 1.0 + 1e-5).all())
    # chunk t holds actions t..t+3 of its episode; the last chunk is masked past the end
    assert torch.equal(d.actions[0, 1], d.actions[1, 0])
    L = task_len = int((d.episode == 0).sum())
    assert d.action_mask[L - 1].tolist() == [True, False, False, False] and task_len == 16


def test_trainable_encoder_is_updated(demos):
    d, _ = demos
    enc = ds.make_encoder("pointnet", seed=0)
    before = [p.detach().clone() for p in enc.parameters()]
    grad_sums = []  # weight decay alone would also move parameters: check the loss reaches them
    for p in enc.parameters():
        p.register_hook(lambda g: grad_sums.append(float(g.abs().sum())))
    ds.train_policy(enc, d, steps=3, batch_size=4, seed=0)
    assert grad_sums and max(grad_sums) > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, enc.parameters()))


def test_rollout_is_deterministic(task, latent_encoder, trained):
    policy, _ = trained
    runs = []
    for _ in range(2):
        runner = ds.PolicyRunner(latent_encoder, policy, task.cfg.max_step)
        r = run_episode(task, 1234, policy=runner, record=True)
        runs.append((torch.stack(r["actions"]), r["final_distance"], task.object_state()["position"]))
    assert torch.equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1] and np.array_equal(runs[0][2], runs[1][2])
    assert float(runs[0][0].abs().sum()) > 0.0  # it moved the paddle


def test_temporal_ensemble_weights():
    class Stub(torch.nn.Module):
        cfg = ds.PolicyConfig(chunk=3, ensemble_m=math.log(2.0))  # weights 1, 1/2, 1/4 (oldest first)

        def __init__(self):
            super().__init__()
            self.calls = 0

        def forward(self, tokens, low):
            self.calls += 1
            return torch.full((1, 3, 2), float(self.calls))  # chunk predicted at call c is all c

    class Obs:
        points, colors = torch.rand(5, 3), torch.rand(5, 3)
        proprio, goal = torch.zeros(4), torch.zeros(2)

    runner = ds.PolicyRunner(ds.PointNetEncoder(), Stub(), max_step=0.5)
    a = [runner(Obs())[0] for _ in range(4)]
    expect = [1.0, (1 + 2 * 0.5) / 1.5, (1 + 2 * 0.5 + 3 * 0.25) / 1.75, (2 + 3 * 0.5 + 4 * 0.25) / 1.75]
    assert np.allclose(a, 0.5 * np.array(expect))


def test_mean_sr_and_rank_by_hand():
    sr = {"a": {"t1": 0.9, "t2": 0.5}, "b": {"t1": 0.9, "t2": 0.1}, "c": {"t1": 0.2, "t2": 0.6}}
    ranks = ds.rank_methods(sr)
    assert ranks["a"] == {"t1": 1.5, "t2": 2.0} and ranks["b"] == {"t1": 1.5, "t2": 3.0}
    agg = ds.mean_sr_and_rank(sr)
    assert agg["a"] == {"mean_sr": pytest.approx(0.7), "mean_rank": pytest.approx(1.75)}
    assert agg["c"]["mean_rank"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="success"):
        ds.rank_methods({"a": {"t1": 1.0}, "b": {"t2": 1.0}})


# ------------------------------------------------------------------------------------------ controls


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, str]:
    """Untrained checkpoints of the three pretrained arms (the flags, not the weights, matter here)."""
    from splatkit.pretrain import PretrainConfig, Pretrainer, make_optimizer, save_checkpoint

    root = tmp_path_factory.mktemp("ckpt")
    out = {}
    for arm, kw in {"z_vae": {}, "no_geometry": {"reasoned_geometry": False}, "no_plvae": {"plvae": False}}.items():
        cfg = PretrainConfig(seed=7, **kw)
        torch.manual_seed(1)
        module = Pretrainer(cfg)
        opt, sched = make_optimizer(module, cfg)
        save_checkpoint(root / f"{arm}.safetensors", module, opt, sched, step=0)
        out[arm] = str(root / f"{arm}.safetensors")
    return out


def _architecture(module: nn.Module) -> list[tuple[str, str, tuple]]:
    """(name, module type, shapes of its own parameters and buffers) of every submodule."""
    return [(name, type(m).__name__, tuple(tuple(t.shape) for t in [*m.parameters(recurse=False), *m.buffers(recurse=False)]))
            for name, m in module.named_modules()]


def test_arms_without_pretraining_share_the_pretrained_architecture(checkpoints):
    """ptv3_scratch is no_plvae's network and random_frozen z_vae's, at random init: the same
    modules (normalisation layers included) and tensor shapes as the pretraining checkpoints, not
    the model registry's defaults."""
    pairs = (("ptv3_scratch", "no_plvae"), ("random_frozen", "z_vae"))
    for fresh, pretrained in pairs:
        a = ds.make_encoder(fresh, seed=0).model
        b = ds.make_encoder(pretrained, checkpoints[pretrained]).model
        assert _architecture(a.encoder) == _architecture(b.encoder), fresh
        assert (a.plvae is None) == (b.plvae is None), fresh
        if a.plvae is not None:
            assert _architecture(a.plvae) == _architecture(b.plvae)
            assert a.cfg.vae_standardize == b.cfg.vae_standardize
        assert not any(isinstance(m, nn.BatchNorm1d) for m in a.encoder.modules()), fresh  # LayerNorm, the pretraining default


def test_weights_sha1_ignores_the_training_time(tmp_path):
    """Two saves of the same weights, differing in training time, step, history, RNG state and
    run-only settings, differ in their bytes but not in ``weights_sha1``; other weights, or another
    network setting that leaves every tensor as it is, change it."""
    import hashlib

    from splatkit.pretrain import PretrainConfig, Pretrainer, make_optimizer, save_checkpoint

    def save(name, torch_seed, train_seconds, step=0, history=None, **kw):
        cfg = PretrainConfig(seed=7, **kw)
        torch.manual_seed(torch_seed)
        module = Pretrainer(cfg)
        opt, sched = make_optimizer(module, cfg)
        torch.rand(step + 1)  # another RNG state in the file
        save_checkpoint(tmp_path / name, module, opt, sched, step=step, history=history, train_seconds=train_seconds)
        return tmp_path / name

    a = save("a", 1, 1.5)
    b = save("b", 1, 2.25, step=3, history=[{"loss": 1.0}] * 3, out_dir=str(tmp_path / "elsewhere"), progress=False)
    c = save("c", 2, 1.5)
    d = save("d", 1, 1.5, kl_free_bits=1.0)  # a network setting with no tensor of its own
    assert hashlib.sha1(a.read_bytes()).digest() != hashlib.sha1(b.read_bytes()).digest()
    assert ds.weights_sha1(a) == ds.weights_sha1(b)
    assert ds.weights_sha1(c) != ds.weights_sha1(a) and ds.weights_sha1(d) != ds.weights_sha1(a)
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        ds.weights_sha1(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.safetensors"):
        ds.weights_sha1(tmp_path / "junk.safetensors")


def test_checkpoint_arms_are_checked(checkpoints, demos):
    d, _ = demos
    assert ds.checkpoint_flags(checkpoints["no_geometry"]) == {"plvae": True, "reasoned_geometry": False, "seed": 7,
                                                               "steps": 800, "step": 0}
    for kind, ck in (("z_vae", "no_geometry"), ("no_geometry", "z_vae"), ("positions_only", "no_geometry")):
        with pytest.raises(ValueError, match="reasoned geometry"):
            ds.make_encoder(kind, checkpoints[ck])
    for kind in ("z_vae", "positions_only", "no_geometry"):
        with pytest.raises(ValueError, match="PL-VAE"):
            ds.make_encoder(kind, checkpoints["no_plvae"])
    with pytest.raises(ValueError, match="PL-VAE"):
        ds.make_encoder("no_plvae", checkpoints["z_vae"])
    geo = ds.make_encoder("no_geometry", checkpoints["no_geometry"])
    assert geo.out_dim == 32 and not geo.trainable
    # positions_only: z_vae's tokens from the same checkpoint, features zeroed
    z = ds.make_encoder("z_vae", checkpoints["z_vae"])(d.clouds[:2])
    p = ds.make_encoder("positions_only", checkpoints["z_vae"])(d.clouds[:2])
    assert torch.equal(p.pos, z.pos) and torch.equal(p.mask, z.mask)
    assert not bool(p.feat.any()) and float(z.feat.abs().sum()) > 0


def test_random_frozen_is_seeded_and_frozen(demos):
    d, _ = demos
    a, b, c = (ds.make_encoder("random_frozen", seed=s) for s in (0, 0, 1))
    assert not a.trainable and a.out_dim == 32 and a.model.plvae is not None
    assert all(not p.requires_grad for p in a.parameters())
    ta, tb, tc = (e(d.clouds[:2]) for e in (a, b, c))
    assert torch.equal(ta.feat, tb.feat) and not torch.allclose(ta.feat[:, :5], tc.feat[:, :5])
    a.train()  # stays in eval mode: mu, not posterior samples
    assert torch.equal(a(d.clouds[:2]).feat, ta.feat)


def test_blind_policy_reads_only_proprioception(demos):
    d, _ = demos
    enc = ds.make_encoder("blind")
    tok = enc(d.clouds[:3])
    assert tok.feat.shape == (3, 0, 1) and tok.pos.shape == (3, 0, 3) and tok.mask.shape == (3, 0)
    torch.manual_seed(0)
    policy = ds.ACTPolicy(enc.out_dim).eval()
    low = d.low[:3]
    with torch.no_grad():
        out = policy(tok, low)
        assert out.shape == (3, 4, 2) and bool(torch.isfinite(out).all())
        assert torch.equal(policy(enc(d.clouds[20:23]), low), out)  # other clouds, same actions
        assert not torch.allclose(policy(tok, low + 0.5), out)  # other proprioception, other actions
        # masked tokens are ignored: two masked dummy tokens act as none
        dummy = ds.Tokens(torch.randn(3, 2, 1), torch.randn(3, 2, 3), torch.zeros(3, 2, dtype=torch.bool))
        assert torch.allclose(policy(dummy, low), out, atol=1e-6)
    # zero-token samples pad and cache; behaviour cloning trains through the proprioception token
    cache = ds.encode_all(enc, d.clouds)
    assert ds.pad_tokens(cache[:4]).feat.shape == (4, 0, 1)
    _, losses = ds.train_policy(enc, d, steps=40, batch_size=16, lr=2e-3, seed=0, cache=cache)
    assert np.mean(losses[-10:]) < np.mean(losses[:10])
    with pytest.raises(ValueError, match="at least one token"):
        ds.AttentionProbe(1)(tok)


def test_probe_baselines_by_hand():
    train = ds.probe_targets([{"position": [0.1, 0.0, 0.03], "yaw": 0.0, "class": 1},
                              {"position": [0.3, 0.2, 0.03], "yaw": 0.0, "class": 1},
                              {"position": [0.2, 0.1, 0.03], "yaw": 0.1, "class": 0}])
    test = ds.probe_targets([{"position": [0.2, 0.1, 0.03], "yaw": 0.1 + math.radians(10.0), "class": 0},
                             {"position": [0.2, 0.4, 0.03], "yaw": 2.0, "class": 1}])
    b = ds.probe_baselines(train, test)
    assert b["majority_class"] == 1 and b["class_acc"] == pytest.approx(0.5)
    assert b["position_mae_m"] == pytest.approx(0.15, abs=1e-6) and b["xy_mae_m"] == pytest.approx(0.15, abs=1e-6)
    assert b["yaw_mae_deg"] == pytest.approx(10.0, abs=1e-3)  # the only training box has yaw 0.1


def test_balanced_probe_episodes(task):
    d, res = ds.collect_demos(task, [7, 8, 9, 10], chunk=2, obj_classes=[0, 1, 0, 1])
    assert [r["obj_class"] for r in res] == [0, 1, 0, 1]
    assert {s["class"] for s in d.states} == {0, 1}
    with pytest.raises(ValueError, match="obj_classes"):
        ds.collect_demos(task, [1, 2], chunk=2, obj_classes=[0])


def test_jobs_in_workers_equal_jobs_in_process(task, demos):
    """The protocol's jobs give the same bits, distances and losses in spawned workers as here, and
    a job's result does not depend on what the task ran before."""
    full, _ = demos
    n = 16  # a short demo set keeps the encoding cheap
    d = ds.DemoSet(full.clouds[:n], full.low[:n], full.actions[:n], full.action_mask[:n], full.states[:n], full.episode[:n])
    eps, tasks = [100_000], {"push_box": 0, "push_cylinder": 1}
    common = dict(episode_seeds=eps, tasks=tasks, bc_steps=6, batch_size=4)
    jobs = [{"job": "policy", "kind": "random_frozen", "checkpoint": None, "unit": 1, "policy_seed": 0, **common},
            {"job": "policy", "kind": "blind", "checkpoint": None, "unit": 2, "policy_seed": 3, **common},
            {"job": "expert", "episode_seeds": eps, "tasks": tasks}]
    here = dict(ds.run_jobs(jobs, task.cfg.__dict__, d, task=task))
    run_episode(task, 4242)  # something else in between
    again = ds.policy_job(task, d, **{k: v for k, v in jobs[0].items() if k != "job"})
    there = dict(ds.run_jobs(jobs, task.cfg.__dict__, d, workers=2, cpu_threads=1))
    strip = lambda r: {k: v for k, v in r.items() if k != "timing"}  # noqa: E731
    for i in range(len(jobs)):
        assert strip(here[i]) == strip(there[i])
    assert strip(again) == strip(here[0])
    assert here[1]["train_seed"] == 3 + 2 * ds.BLIND_UNIT_STRIDE and here[0]["train_seed"] == 0
    assert here[2]["success"] == {"push_box": [1], "push_cylinder": [1]}
    assert here[0]["timing"]["episodes"] == 2 and here[0]["timing"]["pid"] != there[0]["timing"]["pid"]
    assert any(r["final_distance_m"]["push_box"] != here[2]["final_distance_m"]["push_box"] for r in (here[0], here[1]))
