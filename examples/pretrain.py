"""Pretrain the structural-latent-points model end to end: splatkit's main job.

    python examples/pretrain.py                          # embedded default: bundled scenes, tiny model, CPU
    python examples/pretrain.py --model small --device cuda --steps 5000 --data-dir data/big --frames 16
    torchrun --nproc_per_node 4 examples/pretrain.py --device cuda ...   # DDP, one sample stream per rank
    python examples/pretrain.py --no-plvae               # ablations: --no-plvae, --no-reasoned-geometry,
                                                         #            --splat-color

With no dataset at --data-dir it first simulates one from the bundled scenes (Newton, CPU). The run
writes TensorBoard logs (tb/), image grids (images/), a safetensors checkpoint that resumes
exactly, and metrics.json with held-out-view depth and RGB errors, under --out-dir.

Resuming: with a checkpoint in --out-dir (and no --fresh) the run continues from it. Settings not
given on the command line are the checkpoint's (except --device, --torch-threads and the logging
and progress flags, which take their defaults); model and data settings given must equal the
checkpoint's; schedule settings given (--steps, --lr, --weight-decay, --warmup-steps, --w-*) take
effect from the checkpoint's step on and are recorded in config.json. --steps below the
checkpoint's step is an error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

import torch
import torch.distributed as dist

from splatkit.data import TabletopDataset
from splatkit.scenes.dataset import build_dataset, generated_scenes
from splatkit.pretrain import (PretrainConfig, latent_diagnostics, config_from_checkpoint, evaluate, load_pretrained, resume_point, train,
                               to_device)
from splatkit.visualize import render_grid

#: machine-side settings: a resumed run takes them from the command line (or their defaults), not the checkpoint
_MACHINE_FIELDS = ("out_dir", "device", "torch_threads", "log_every", "image_every", "ckpt_every", "progress")


def parse_args() -> tuple[PretrainConfig, argparse.Namespace]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(PretrainConfig):
        flag = "--" + f.name.replace("_", "-")
        # SUPPRESS: only the flags the user typed reach the namespace, so a resume knows what was asked
        if f.type in ("bool", bool):  # --flag and --no-flag, whichever the default
            ap.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=argparse.SUPPRESS,
                            help=f"default: {f.default}")
        else:
            typ = {"int": int, "float": float, "str": str}.get(str(f.type), str)
            ap.add_argument(flag, dest=f.name, type=typ, default=argparse.SUPPRESS,
                            help=f"default: {f.default}")
    ap.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint in --out-dir")
    args = ap.parse_args()
    names = [f.name for f in dataclasses.fields(PretrainConfig)]
    given = {n: getattr(args, n) for n in names if hasattr(args, n)}
    cfg = PretrainConfig(**given)
    ckpt = Path(cfg.out_dir) / "checkpoint.safetensors"
    try:
        if not args.fresh and ckpt.exists():
            saved = config_from_checkpoint(ckpt)
            keep = {n: getattr(saved, n) for n in names if n not in _MACHINE_FIELDS}
            cfg = PretrainConfig(**{**keep, **given})
        cfg.check()
        resume_point(cfg, resume=not args.fresh)  # fail now, not after building the dataset
    except (ValueError, OSError) as e:
        ap.error(str(e))
    return cfg, args


def _history_metrics(result) -> dict:
    """Metrics of the run's loss history (the whole run's, when the checkpoint kept it)."""
    out, hist = {}, result.run_history
    if hist and hist[0].get("step") == 0:
        first = hist[:10]
        out["render_loss_first10"] = sum(h["render"] for h in first) / len(first)
    if hist:
        last = hist[-10:]
        out["render_loss_last10"] = sum(h["render"] for h in last) / len(last)
        out["train_seconds"] = result.run_seconds
        out["steps_per_s"] = len(hist) / max(result.run_seconds, 1e-9)
    return out


def _rounded(x):
    """Floats to 6 significant digits (the file reads the same on machines whose last bits differ)."""
    if isinstance(x, float):
        return float(f"{x:.6g}")
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v) for v in x]
    return x


def main() -> None:
    cfg, args = parse_args()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        dist.init_process_group("nccl" if cfg.device.startswith("cuda") else "gloo")
        if cfg.device.startswith("cuda"):
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            cfg = dataclasses.replace(cfg, device=f"cuda:{local}")
    rank = dist.get_rank() if world > 1 else 0

    data_dir = Path(cfg.data_dir)
    if rank == 0:
        scenes = generated_scenes(data_dir, cfg.scenes, cfg.data_seed) if cfg.scenes else None
        build_dataset(data_dir, scenes=scenes, frames_per_scene=cfg.frames, views=cfg.views, width=cfg.width,
                      height=cfg.height, seed=cfg.data_seed, progress=cfg.progress)  # resumes / no-op when complete
    if world > 1:
        dist.barrier()
    dataset = TabletopDataset(data_dir, voxel_size=cfg.voxel_size)

    result = train(cfg, dataset, resume=not args.fresh)
    if rank == 0:
        out_dir = Path(cfg.out_dir)
        if not result.history:
            print(f"nothing to train: the checkpoint in {out_dir} is at step {result.start_step} of {cfg.steps}")
        module = load_pretrained(out_dir / "checkpoint.safetensors", cfg.device)
        metrics_path = out_dir / "metrics.json"
        old = {}
        if result.start_step > 0 and metrics_path.is_file():  # resumed: keep what only the old file knows
            try:
                old = json.loads(metrics_path.read_text())
            except ValueError:  # a corrupt file holds nothing worth keeping
                old = {}
        metrics = {**(old if isinstance(old, dict) else {}), **evaluate(module, dataset), **_history_metrics(result),
                   **latent_diagnostics(module, dataset, seed=cfg.seed)}
        metrics["samples"] = len(dataset)
        metrics["steps"] = result.start_step + len(result.history)
        metrics["schedule_changes"] = result.schedule_changes
        tmp = metrics_path.with_name(f".tmp-metrics.json.{os.getpid()}")
        tmp.write_text(json.dumps(_rounded(metrics), indent=1))
        os.replace(tmp, metrics_path)
        with torch.no_grad():
            _, renders = module(to_device(dataset[0], torch.device(cfg.device)), 0.0)
        render_grid(renders, out_dir / "final_grid.png")
        print(json.dumps(metrics, indent=1))
        print(f"outputs in {cfg.out_dir}")
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
