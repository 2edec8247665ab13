"""Pretraining under DDP (two gloo processes on the CPU, as ``torchrun`` would start them):
gradients equal a single process's over the same global batch, one all-reduce per step, each
rank its own random streams, and exact resume."""

from __future__ import annotations

import os
import socket
import time

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from splatkit.models import AnnealSchedule
from splatkit.pretrain import (PretrainConfig, Pretrainer, jitter_colors, load_checkpoint, make_optimizer, rank_seed,
                               sample_indices, seed_everything, subsample, train)
from safetensors.torch import load_file


@pytest.fixture(scope="module")
def samples(pretrain_dataset):
    return [pretrain_dataset[i] for i in range(len(pretrain_dataset))]


def _cfg(out_dir, **kw) -> dict:
    base = dict(out_dir=str(out_dir), steps=2, lr=3e-3, warmup_steps=1, max_points=600, semantic_dim=8, log_every=1,
                image_every=0, ckpt_every=100, progress=False, seed=3, teacher="class")
    base.update(kw)
    return base


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, runs: list, samples: list, out: str, count_hooks: bool) -> None:
    """Trains each of ``runs`` ((config kwargs, resume, stop_at)) in turn; saves each run's
    history and the number of DDP communication-hook calls to ``out.<run>.<rank>``."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    calls = []
    if count_hooks:
        from torch.distributed.algorithms.ddp_comm_hooks.default_hooks import allreduce_hook

        base = torch.nn.parallel.DistributedDataParallel

        class Counting(base):
            def __init__(self, *a, **k):
                super().__init__(*a, **k)

                def hook(state, bucket):
                    calls.append(1)
                    return allreduce_hook(None, bucket)

                self.register_comm_hook(None, hook)

        torch.nn.parallel.DistributedDataParallel = Counting
    for r, (kw, resume, stop_at) in enumerate(runs):
        calls.clear()
        res = train(PretrainConfig(**kw), samples, resume=resume, stop_at=stop_at)
        torch.save({"history": res.history, "calls": len(calls)}, f"{out}.{r}.{rank}")
    dist.destroy_process_group()


def _spawn(tmp_path, runs, samples, count_hooks=False, timeout=300.0):
    """Runs the workers; a hang (a collective one rank never reaches) fails the test, not CI."""
    out = str(tmp_path / "result")
    ctx = mp.spawn(_worker, args=(2, _free_port(), runs, samples, out, count_hooks), nprocs=2, join=False)
    deadline = time.monotonic() + timeout
    while not ctx.join(timeout=1.0):
        if time.monotonic() > deadline:
            for p in ctx.processes:
                p.kill()
            pytest.fail(f"the DDP workers did not finish in {timeout:.0f} s")
    return [[torch.load(f"{out}.{r}.{rank}") for rank in range(2)] for r in range(len(runs))]


def test_ddp_gradients_equal_one_process_over_the_global_batch(samples, tmp_path):
    """The first step's gradients, read back from AdamW's first moment in the checkpoint
    (exp_avg = (1 - beta1) g after one step), against one process that computes every rank's
    samples with that rank's random streams and averages."""
    kw = _cfg(tmp_path / "ddp", steps=1, batch_size=2)
    _spawn(tmp_path, [(kw, False, None)], samples)
    cfg = PretrainConfig(**kw)
    ckpt_module = Pretrainer(cfg)
    opt, sched = make_optimizer(ckpt_module, cfg)
    load_checkpoint(os.path.join(cfg.out_dir, "checkpoint.safetensors"), ckpt_module, opt, sched, restore_rng=False)
    beta1 = opt.param_groups[0]["betas"][0]

    seed_everything(cfg.seed)
    module = Pretrainer(cfg)
    w = AnnealSchedule(cfg.w_start, cfg.w_end, cfg.w_steps or cfg.steps, cfg.w_kind)(0)
    for rank in range(2):
        if rank > 0:
            seed_everything(rank_seed(cfg.seed, rank))
        gen = torch.Generator().manual_seed(cfg.seed * 7919 + rank)
        batch = [jitter_colors(subsample(samples[i], cfg.max_points, gen), 0.0, 0.0, gen)
                 for i in sample_indices(0, cfg.batch_size, len(samples), cfg.seed, rank, 2)]
        (module(batch, w, cfg.kl_at(0))[0]["total"] / 2).backward()  # each rank's batch in one pass
    checked = 0
    for (name, p), q in zip(module.named_parameters(), ckpt_module.parameters()):
        if p.grad is None:
            continue
        got = opt.state[q]["exp_avg"] / (1 - beta1)
        torch.testing.assert_close(got, p.grad, atol=1e-6, rtol=1e-4, msg=name)
        checked += 1
    assert checked > 10


def test_one_all_reduce_per_step_and_each_rank_draws_its_own_noise(samples, tmp_path):
    """Two samples per rank and step all-reduce as often as one (the hook runs once per gradient
    bucket of each backward; a rank's samples go through one); and two ranks given the same sample (one sample in all,
    every point kept) score it differently: only their VAE noise differs."""
    one = _cfg(tmp_path / "one", batch_size=1)
    two = _cfg(tmp_path / "two", batch_size=2)
    (one_r, two_r) = _spawn(tmp_path, [(one, False, None), (two, False, None)], samples, count_hooks=True)
    assert one_r[0]["calls"] > 0 and two_r[0]["calls"] == one_r[0]["calls"]
    same = _cfg(tmp_path / "same", steps=1, max_points=0)
    (same_r,) = _spawn(tmp_path, [(same, False, None)], samples[:1])
    a, b = same_r[0]["history"][0], same_r[1]["history"][0]
    assert a["render"] != b["render"] and a["vae"] != b["vae"]


def test_ddp_kill_and_resume_reproduces_the_run_bitwise(samples, tmp_path):
    full = _cfg(tmp_path / "full", steps=4)
    part = _cfg(tmp_path / "part", steps=4)
    full_r, first, rest = _spawn(tmp_path, [(full, False, None), (part, False, 2), (part, True, None)], samples)
    def logs(hist):  # (wall time aside)
        return [{k: v for k, v in h.items() if k != "seconds"} for h in hist]

    for rank in range(2):
        assert len(first[rank]["history"]) == 2 and len(rest[rank]["history"]) == 2
        assert logs(first[rank]["history"] + rest[rank]["history"]) == logs(full_r[rank]["history"])
    a = load_file(os.path.join(full["out_dir"], "checkpoint.safetensors"))
    b = load_file(os.path.join(part["out_dir"], "checkpoint.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        if k.startswith(("model.", "optim.", "rng.")):
            assert torch.equal(a[k], b[k]), k
    assert "rng.torch.rank1" in a and not torch.equal(a["rng.torch"], a["rng.torch.rank1"])
