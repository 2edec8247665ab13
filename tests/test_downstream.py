"""Push task, encoders, probe, ACT policy and metrics of the downstream evaluation (CPU)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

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
    torch.manual_seed(0)
    return ds.LatentPointEncoder(build_model("tiny"), trainable=False)  # the z_vae code path, random weights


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
