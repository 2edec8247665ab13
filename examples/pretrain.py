"""Pretrain the structural-latent-points model end to end: splatkit's main job.

    python examples/pretrain.py                          # embedded default: bundled scenes, tiny model, CPU
    python examples/pretrain.py --model small --device cuda --steps 5000 --data-dir data/big --frames 16
    torchrun --nproc_per_node 4 examples/pretrain.py --device cuda ...   # DDP, one sample stream per rank
    python examples/pretrain.py --no-plvae               # ablations: --no-plvae, --no-reasoned-geometry,
                                                         #            --splat-color

With no dataset at --data-dir it first simulates one from the bundled scenes (Newton, CPU). The run
writes TensorBoard logs (tb/), image grids (images/), a safetensors checkpoint that resumes
exactly, and metrics.json with held-out-view depth and RGB errors, under --out-dir.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

import torch
import torch.distributed as dist

from splatkit.data import TabletopDataset, build_dataset
from splatkit.pretrain import PretrainConfig, evaluate, load_pretrained, train, to_device
from splatkit.visualize import render_grid


def parse_args() -> tuple[PretrainConfig, argparse.Namespace]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(PretrainConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            if f.default:
                ap.add_argument("--no-" + f.name.replace("_", "-"), dest=f.name, action="store_false")
            else:
                ap.add_argument(flag, dest=f.name, action="store_true")
        else:
            typ = {"int": int, "float": float, "str": str}.get(str(f.type), str)
            ap.add_argument(flag, dest=f.name, type=typ, default=f.default)
    ap.add_argument("--frames", type=int, default=4, help="frames per bundled scene when building the dataset")
    ap.add_argument("--views", type=int, default=6, help="views per frame (first half are inputs)")
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint in --out-dir")
    args = ap.parse_args()
    cfg = PretrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(PretrainConfig)})
    return cfg, args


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
        build_dataset(data_dir, frames_per_scene=args.frames, views=args.views, width=args.width,
                      height=args.height, seed=cfg.seed, progress=cfg.progress)  # resumes / no-op when complete
    if world > 1:
        dist.barrier()
    dataset = TabletopDataset(data_dir, voxel_size=cfg.voxel_size)

    result = train(cfg, dataset, resume=not args.fresh)
    if rank == 0:
        module = load_pretrained(Path(cfg.out_dir) / "checkpoint.safetensors", cfg.device)
        metrics = evaluate(module, dataset)
        first, last = result.history[:10], result.history[-10:]
        if first and last:
            metrics["render_loss_first10"] = sum(h["render"] for h in first) / len(first)
            metrics["render_loss_last10"] = sum(h["render"] for h in last) / len(last)
        metrics["train_seconds"] = result.seconds
        metrics["steps_per_s"] = len(result.history) / max(result.seconds, 1e-9)
        metrics["samples"] = len(dataset)
        (Path(cfg.out_dir) / "metrics.json").write_text(json.dumps(metrics, indent=1))
        with torch.no_grad():
            _, renders = module(to_device(dataset[0], torch.device(cfg.device)), 0.0)
        render_grid(renders, Path(cfg.out_dir) / "final_grid.png")
        print(json.dumps(metrics, indent=1))
        print(f"outputs in {cfg.out_dir}")
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
