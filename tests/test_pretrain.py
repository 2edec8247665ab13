"""End-to-end pretraining: loss falls, exact resume, the z_vae API (DDP: test_ddp.py)."""

from __future__ import annotations

import math
import os

import pytest
import torch

from splatkit.pretrain import (PretrainConfig, Pretrainer, encode, load_pretrained, sample_indices, subsample,
                               train)


@pytest.fixture(scope="module")
def dataset(pretrain_dataset):
    return pretrain_dataset


def _cfg(tmp_path, **kw) -> PretrainConfig:
    base = dict(out_dir=str(tmp_path / "run"), steps=6, lr=3e-3, warmup_steps=2, max_points=800, semantic_dim=8,
                log_every=1, image_every=0, ckpt_every=100, progress=False, seed=3)
    base.update(kw)
    return PretrainConfig(**base)


def test_sample_order_is_a_seeded_permutation_per_epoch():
    n = 7
    seen = [sample_indices(s, 1, n, seed=5)[0] for s in range(n)]
    assert sorted(seen) == list(range(n))
    assert [sample_indices(s, 1, n, seed=5)[0] for s in range(n)] == seen
    assert [sample_indices(s, 1, n, seed=6)[0] for s in range(n)] != seen
    # Two ranks split each step's samples without overlap.
    both = sample_indices(0, 2, n, 5, rank=0, world=2) + sample_indices(0, 2, n, 5, rank=1, world=2)
    assert len(set(both)) == 4


def test_few_steps_lower_the_total_loss(dataset, tmp_path):
    # (without free bits: they put a constant floor under the KL term of the total)
    cfg = _cfg(tmp_path, steps=20, w_kind="constant", w_start=0.5, kl_free_bits=0.0)
    sample = subsample(dataset[0], cfg.max_points, torch.Generator().manual_seed(0))

    def eval_loss(module):
        # Training mode (batch statistics), with the same sampling noise for both evaluations.
        torch.manual_seed(123)
        with torch.no_grad():
            return float(module(sample, 0.5)[0]["total"])

    torch.manual_seed(cfg.seed)
    before = eval_loss(Pretrainer(cfg))
    train(cfg, [dataset[0]], resume=False)
    after = eval_loss(load_pretrained(os.path.join(cfg.out_dir, "checkpoint.safetensors")).train())
    assert after < 0.7 * before, (before, after)
    assert os.path.exists(os.path.join(cfg.out_dir, "tb"))


def test_resume_reproduces_the_uninterrupted_run_exactly(dataset, tmp_path):
    full = train(_cfg(tmp_path / "a"), dataset, resume=False).history
    cfg_b = _cfg(tmp_path / "b")
    first = train(cfg_b, dataset, resume=False, stop_at=3).history
    rest = train(cfg_b, dataset, resume=True).history
    assert len(first) == 3 and len(rest) == 3
    keys = ("total", "render", "recon", "vae", "kl", "lr", "w")
    assert [[h[k] for k in keys] for h in first + rest] == [[h[k] for k in keys] for h in full]


def test_a_batch_scores_each_sample_as_it_would_alone(dataset):
    """A list of samples runs the networks once over all their clouds, then renders and scores
    each sample alone: in eval mode (z = mu, no shuffled orders, BatchNorm's running statistics)
    every sample's outputs, renders and losses, and the gradients of the mean loss, equal those of
    the samples run one by one."""
    torch.manual_seed(0)
    module = Pretrainer(PretrainConfig(max_points=700, semantic_dim=8, teacher="class")).eval()
    gen = torch.Generator().manual_seed(1)
    # clouds of different sizes, the second one twice (equal clouds in one batch stay apart)
    second = subsample(dataset[1], 500, gen)
    samples = [subsample(dataset[0], 700, gen), second, second]
    assert len({s["points"].shape[0] for s in samples}) == 2
    w = 0.4
    losses, renders = module(samples, w)
    assert isinstance(renders, list) and len(renders) == 3
    losses["total"].backward()
    batch_grads = {n: p.grad.clone() for n, p in module.named_parameters() if p.grad is not None}
    module.zero_grad(set_to_none=True)
    alone = []
    for s in samples:
        l, r = module(s, w)
        (l["total"] / len(samples)).backward()
        alone.append((l, r))
    for (l, r), rb in zip(alone, renders):
        for k in ("rgb", "depth", "semantic", "alpha"):
            torch.testing.assert_close(rb[k], r[k], msg=k)
        assert rb["latent"].keys() == r["latent"].keys()
        for k, v in r["latent"].items():
            torch.testing.assert_close(rb["latent"][k], v, msg=k)
    for k in losses:
        torch.testing.assert_close(losses[k], torch.stack([l[k] for l, _ in alone]).mean(), msg=k)
    assert alone[1][0]["render"] != alone[0][0]["render"]
    grads = {n: p.grad for n, p in module.named_parameters() if p.grad is not None}
    assert grads.keys() == batch_grads.keys() and len(grads) > 20
    for n, g in grads.items():  # (float32 sums over the points in another order; the attention
        # pooling's score bias has a gradient of 0 up to rounding, the softmax being shift-invariant)
        torch.testing.assert_close(batch_grads[n], g, rtol=1e-4, atol=max(1e-7, 1e-6 * float(g.abs().max())), msg=n)


def test_a_batch_needs_samples_with_points(dataset):
    module = Pretrainer(PretrainConfig(semantic_dim=8, teacher="class"))
    s = subsample(dataset[0], 300, torch.Generator().manual_seed(0))
    empty = {**s, "points": s["points"][:0], "colors": s["colors"][:0]}
    for bad in ([], [s, 3], [s, s, empty], [s, empty, s]):
        with pytest.raises(ValueError, match="samples"):
            module(bad, 0.5)
    _, renders = module([s], 0.5)  # a list of one gives a list
    assert isinstance(renders, list) and len(renders) == 1


def test_batched_training_is_deterministic(dataset, tmp_path):
    a = train(_cfg(tmp_path / "a", steps=3, batch_size=2), dataset, resume=False).history
    b = train(_cfg(tmp_path / "b", steps=3, batch_size=2), dataset, resume=False).history
    keys = ("total", "render", "recon", "vae", "kl")
    assert len(a) == 3 and [[h[k] for k in keys] for h in a] == [[h[k] for k in keys] for h in b]
    assert all(math.isfinite(h["total"]) for h in a)


def test_encode_returns_z_vae_from_a_checkpoint(dataset, tmp_path):
    cfg = _cfg(tmp_path, steps=2)
    train(cfg, dataset, resume=False)
    module = load_pretrained(os.path.join(cfg.out_dir, "checkpoint.safetensors"))
    s = dataset[1]
    z1 = encode(module, s["points"], s["colors"])
    z2 = encode(module, s["points"], s["colors"])
    m = z1["z_f"].shape[0]
    assert z1["z_f"].shape == (m, module.model.cfg.latent_dim) and z1["z_p"].shape == (m, 3) and m > 0
    assert torch.equal(z1["z_f"], z2["z_f"]) and torch.equal(z1["z_p"], z2["z_p"])  # eval mode uses mu
    assert torch.isfinite(z1["z_f"]).all()


# ------------------------------------------------------------------------------------------------
# resume semantics and bad input (issue 18, items 7 and 9)
# ------------------------------------------------------------------------------------------------


def _read(path):
    with open(path, "rb") as f:
        return f.read()


def test_resume_with_a_new_lr_trains_at_it_and_records_it(dataset, tmp_path):
    import json

    from splatkit.pretrain import make_optimizer

    cfg = _cfg(tmp_path, steps=4)
    train(cfg, dataset, resume=False, stop_at=2)
    new = _cfg(tmp_path, steps=4, lr=0.1)
    rest = train(new, dataset, resume=True).history
    _, sched = make_optimizer(torch.nn.Linear(1, 1), new)
    want = [0.1 * sched.lr_lambdas[0](s + 1) for s in (2, 3)]  # the logged lr is the one after the step
    assert [h["step"] for h in rest] == [2, 3]
    assert [h["lr"] for h in rest] == pytest.approx(want, rel=1e-12)
    from safetensors import safe_open

    with safe_open(os.path.join(cfg.out_dir, "checkpoint.safetensors"), framework="pt") as f:
        groups = json.loads(f.metadata()["optimizer"])["param_groups"]
    assert groups[0]["lr"] == pytest.approx(want[-1], rel=1e-12)  # the optimiser itself, not just the log
    recorded = json.loads(open(os.path.join(cfg.out_dir, "config.json")).read())
    assert recorded["lr"] == 0.1
    assert recorded["schedule_changes"] == [{"step": 2, "lr": [3e-3, 0.1]}]


def test_resume_refuses_fewer_steps_than_the_checkpoint_and_keeps_the_outputs(dataset, tmp_path):
    cfg = _cfg(tmp_path, steps=3)
    train(cfg, dataset, resume=False)
    files = {n: _read(os.path.join(cfg.out_dir, n)) for n in ("config.json", "checkpoint.safetensors")}
    with pytest.raises(ValueError, match=r"steps: 2 is below the step 3 .*--fresh"):
        train(_cfg(tmp_path, steps=2), dataset, resume=True)
    assert {n: _read(os.path.join(cfg.out_dir, n)) for n in files} == files
    # as many steps as the checkpoint has: nothing to train, nothing rewritten
    result = train(_cfg(tmp_path, steps=3, log_every=5), dataset, resume=True)
    assert result.history == [] and result.start_step == 3 and [h["step"] for h in result.run_history] == [0, 1, 2]
    assert {n: _read(os.path.join(cfg.out_dir, n)) for n in files} == files


def test_resume_refuses_a_checkpoint_of_another_model_config(dataset, tmp_path):
    train(_cfg(tmp_path, steps=2), dataset, resume=False, stop_at=1)
    with pytest.raises(ValueError, match=r"semantic_dim: checkpoint 8, asked 4.*plvae: checkpoint True, asked False"
                                         r".*--fresh"):
        train(_cfg(tmp_path, steps=2, semantic_dim=4, plvae=False), dataset, resume=True)
    train(_cfg(tmp_path, steps=2, semantic_dim=4, plvae=False), dataset, resume=False)  # --fresh starts over


def test_truncated_or_foreign_checkpoints_are_named(dataset, tmp_path):
    cfg = _cfg(tmp_path, steps=1)
    train(cfg, dataset, resume=False)
    ckpt = os.path.join(cfg.out_dir, "checkpoint.safetensors")
    data = _read(ckpt)
    with open(ckpt, "wb") as f:
        f.write(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"checkpoint\.safetensors: not a readable .*truncated.*--fresh"):
        train(cfg, dataset, resume=True)
    with pytest.raises(ValueError, match=r"checkpoint\.safetensors: not a readable"):
        load_pretrained(ckpt)
    from safetensors.torch import save_file

    save_file({"a": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(ValueError, match=r"plain\.safetensors: not a splatkit pretraining checkpoint"):
        load_pretrained(tmp_path / "plain.safetensors")
    with pytest.raises(IsADirectoryError, match=r"is a folder"):
        load_pretrained(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"nothing\.safetensors"):
        load_pretrained(tmp_path / "nothing.safetensors")


def test_encode_rejects_empty_non_finite_and_out_of_range_clouds(dataset, tmp_path):
    cfg = _cfg(tmp_path, steps=1)
    train(cfg, dataset, resume=False)
    module = load_pretrained(os.path.join(cfg.out_dir, "checkpoint.safetensors"))
    s = dataset[0]
    pts, cols = s["points"], s["colors"]
    with pytest.raises(ValueError, match=r"points: the cloud is empty"):
        encode(module, pts[:0], cols[:0])
    nan = pts.clone()
    nan[5, 1] = float("nan")
    with pytest.raises(ValueError, match=r"points: 1 of .* not finite.*row 5"):
        encode(module, nan, cols)
    with pytest.raises(ValueError, match=r"colors: expected values in \[0, 1\]"):
        encode(module, pts, torch.full_like(cols, 1e30))
    with pytest.raises(ValueError, match=r"colors: expected \[%d, 3\]" % len(pts)):
        encode(module, pts, cols[:3])


def test_serialize_names_non_finite_coordinates():
    from splatkit.models.point import Point
    from splatkit.models.serialization import serialize

    grid = torch.floor(torch.tensor([[0.0, 1.0, 2.0], [float("nan"), 0.0, 0.0]])).long()
    point = Point(coord=torch.zeros(2, 3), feat=torch.zeros(2, 1), batch=torch.zeros(2, dtype=torch.long),
                  grid_coord=grid)
    with pytest.raises(ValueError, match=r"grid_coord: .*non-negative.*finite"):
        serialize(point)


def _run_example(monkeypatch, name: str, argv: list[str], builds: list | None = None) -> None:
    """Runs examples/<name>.py's main() in this process with ``argv`` (the keyword arguments of
    each dataset build it asks for are appended to ``builds``)."""
    import importlib.util
    import sys

    path = os.path.join(os.path.dirname(__file__), os.pardir, "examples", f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"_example_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    if hasattr(mod, "build_dataset"):
        # the fixture's dataset is complete
        monkeypatch.setattr(mod, "build_dataset", lambda *a, **k: None if builds is None else builds.append(k))
    monkeypatch.setattr(sys, "argv", [f"{name}.py", *argv])
    mod.main()


def test_pretrain_cli_resume_keeps_what_was_asked_and_never_loses_metrics(dataset, tmp_path, monkeypatch, capsys):
    import json

    out = tmp_path / "cli"
    common = ["--data-dir", str(dataset.root), "--out-dir", str(out), "--no-progress", "--image-every", "0",
              "--max-points", "800", "--semantic-dim", "8", "--voxel-size", "0.02", "--warmup-steps", "1"]
    _run_example(monkeypatch, "pretrain", [*common, "--steps", "2", "--lr", "0.01"])
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"render_loss_first10", "train_seconds", "steps_per_s", "depth_l1_m"} <= metrics.keys()
    # a plain rerun with the run complete: the checkpoint's settings, nothing trained, nothing lost
    config = (out / "config.json").read_text()
    _run_example(monkeypatch, "pretrain", ["--data-dir", str(dataset.root), "--out-dir", str(out), "--no-progress"])
    assert (out / "config.json").read_text() == config and json.loads(config)["lr"] == 0.01
    again = json.loads((out / "metrics.json").read_text())
    assert again.keys() >= metrics.keys()
    assert again["render_loss_first10"] == metrics["render_loss_first10"]
    # fewer steps than the checkpoint's: a clear error, outputs untouched
    before = {p: p.read_bytes() for p in (out / "config.json", out / "metrics.json", out / "checkpoint.safetensors")}
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        _run_example(monkeypatch, "pretrain", [*common, "--steps", "1"])
    assert exc.value.code != 0
    assert "steps: 1 is below the step 2" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in before} == before
    # another model: the differing settings are listed, with the way out
    with pytest.raises(SystemExit):
        _run_example(monkeypatch, "pretrain", [*common, "--steps", "3", "--no-plvae"])
    err = capsys.readouterr().err
    assert "plvae: checkpoint True, asked False" in err and "--fresh" in err


def test_pretrain_cli_training_seeds_share_one_dataset(dataset, tmp_path, monkeypatch):
    # The study pretrains seeds 0, 1, 2 into one data folder: the simulated data follow --data-seed
    # (default 0), not the training seed, which config.json records beside it.
    import json

    common = ["--data-dir", str(dataset.root), "--no-progress", "--image-every", "0", "--max-points", "400",
              "--semantic-dim", "8", "--voxel-size", "0.02", "--warmup-steps", "1", "--steps", "1"]
    builds: list = []
    for argv in (["--seed", "2"], ["--seed", "2", "--data-seed", "5"]):
        out = tmp_path / "_".join(argv)
        _run_example(monkeypatch, "pretrain", [*common, *argv, "--out-dir", str(out)], builds)
        config = json.loads((out / "config.json").read_text())
        assert config["seed"] == 2 and config["data_seed"] == (5 if "--data-seed" in argv else 0)
    assert [b["seed"] for b in builds] == [0, 5]


def test_encode_cli_names_the_bad_argument(dataset, tmp_path, monkeypatch, capsys):
    import numpy as np
    from safetensors.torch import save_file

    cfg = _cfg(tmp_path, steps=1)
    train(cfg, dataset, resume=False)
    ckpt = os.path.join(cfg.out_dir, "checkpoint.safetensors")
    save_file({"a": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    np.save(tmp_path / "bright.npy", np.concatenate([np.random.rand(50, 3), np.full((50, 3), 1e30)], 1))
    np.save(tmp_path / "empty.npy", np.zeros((0, 6), np.float32))
    cases = [(["--checkpoint", str(tmp_path)], "--checkpoint: %s: is a folder" % tmp_path),
             (["--checkpoint", str(tmp_path / "plain.safetensors")], "not a splatkit pretraining checkpoint"),
             (["--checkpoint", ckpt, "--points", str(tmp_path)], "--points: %s is a folder" % tmp_path),
             (["--checkpoint", ckpt, "--points", str(tmp_path / "empty.npy")], "the cloud is empty"),
             (["--checkpoint", ckpt, "--points", str(tmp_path / "bright.npy")], "colors: expected values in [0, 1]")]
    for argv, message in cases:
        capsys.readouterr()
        with pytest.raises(SystemExit) as exc:
            _run_example(monkeypatch, "encode", [*argv, "--out", str(tmp_path / "z.safetensors")])
        assert exc.value.code == 2, argv
        assert message in capsys.readouterr().err, argv
    assert not (tmp_path / "z.safetensors").exists()


def test_bf16_autocast_trains_the_networks_close_to_float32(dataset, tmp_path):
    """bf16 autocast covers the networks only (the rasterizer and the losses stay float32): the
    first steps' losses agree with float32's to bf16 precision."""
    runs = {p: train(_cfg(tmp_path / p, steps=2, precision=p), dataset, resume=False).history
            for p in ("float32", "bfloat16")}
    for a, b in zip(runs["float32"], runs["bfloat16"]):
        for k in ("render", "recon", "total"):
            assert math.isfinite(b[k]) and abs(a[k] - b[k]) <= 0.03 * abs(a[k]) + 1e-4, (k, a[k], b[k])
    with pytest.raises(ValueError, match="^precision: expected one of"):
        _cfg(tmp_path, precision="fp16").check()
