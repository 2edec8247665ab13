"""End-to-end pretraining: loss falls, exact resume, DDP gradients, the z_vae API."""

from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from splatkit.data import TabletopDataset, build_dataset
from splatkit.pretrain import (PretrainConfig, Pretrainer, encode, load_pretrained, sample_indices, subsample,
                               train)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain_data")
    build_dataset(root, scenes=["tabletop_a"], frames_per_scene=2, views=4, width=48, height=36, workers=1,
                  progress=False)
    return TabletopDataset(root, voxel_size=0.02)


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
    cfg = _cfg(tmp_path, steps=10, w_kind="constant", w_start=0.5)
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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, cfg: PretrainConfig, samples: list, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(cfg.seed)
    module = Pretrainer(cfg).eval()  # eval: no sampling noise, so ranks and the reference agree
    net = torch.nn.parallel.DistributedDataParallel(module)
    loss, _ = net(samples[rank], 0.5)
    loss["total"].backward()
    if rank == 0:
        torch.save({k: p.grad.clone() for k, p in module.named_parameters() if p.grad is not None}, out)
    dist.destroy_process_group()


def test_two_process_ddp_matches_single_process_gradients(dataset, tmp_path):
    cfg = _cfg(tmp_path)
    gen = torch.Generator().manual_seed(1)
    samples = [subsample(dataset[i], 800, gen) for i in range(2)]
    out = str(tmp_path / "ddp_grads.pt")
    mp.spawn(_ddp_worker, args=(2, _free_port(), cfg, samples, out), nprocs=2, join=True)
    ddp = torch.load(out)
    torch.manual_seed(cfg.seed)
    module = Pretrainer(cfg).eval()
    total = sum(module(s, 0.5)[0]["total"] for s in samples) / 2
    total.backward()
    ref = {k: p.grad for k, p in module.named_parameters() if p.grad is not None}
    assert ddp.keys() == ref.keys() and len(ref) > 10
    for k in ref:
        torch.testing.assert_close(ddp[k], ref[k], atol=1e-5, rtol=1e-4, msg=k)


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
