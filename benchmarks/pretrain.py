"""Pretraining throughput: steps per second of the real training loop (model, G_theta, rasterizer, losses, AdamW).

    python benchmarks/pretrain.py --model tiny --device cpu --steps 60 --out cpu.json
    python benchmarks/pretrain.py --model small --device cuda --steps 200 --out cuda.json
    python benchmarks/pretrain.py --save-samples samples.pt      # decode the dataset once, here (compact)
    python benchmarks/pretrain.py --samples samples.pt --device cuda ...   # on a machine without cv2
    torchrun --nproc_per_node 4 benchmarks/pretrain.py --device cuda ...   # DDP over 4 GPUs (NCCL)

Runs ``splatkit.pretrain.train`` on an existing dataset (default: the one ``examples/pretrain.py`` builds)
with images and checkpoints off, and reports the median per-step wall time after ``--warmup`` steps
(kernel compilation and allocator warm-up fall in those). Under ``torchrun`` every rank trains
``--batch-size`` samples per step on its own GPU; samples/s counts all ranks, and the scaling
efficiency is samples/s over (world size x ``--single-samples-per-s``) when that is given.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile

import torch
import torch.distributed as dist

from splatkit.data import TabletopDataset
from splatkit.pretrain import PretrainConfig, train


_COMPACT = {"images": torch.uint8, "depths": torch.float16, "segmentation": torch.int16,
            "point_instances": torch.int16, "colors": torch.uint8}


def compact(sample: dict) -> dict:
    """A sample in small dtypes (colours as 8-bit, depth as half, ids as int16) for carrying."""
    out = {}
    for k, v in sample.items():
        if k in ("images", "colors"):
            out[k] = (v * 255).round().to(torch.uint8)
        elif k in _COMPACT:
            out[k] = v.to(_COMPACT[k])
        else:
            out[k] = v
    return out


def expand(sample: dict) -> dict:
    """The inverse of :func:`compact` (colours and depth to float32, ids to int64)."""
    out = {}
    for k, v in sample.items():
        if k in ("images", "colors"):
            out[k] = v.float() / 255
        elif k == "depths":
            out[k] = v.float()
        elif k in _COMPACT:
            out[k] = v.long()
        else:
            out[k] = v
    return out


class _NullWriter:
    def add_scalar(self, *args, **kwargs) -> None:
        pass

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="tiny")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--data-dir", default="data/pretrain")
    ap.add_argument("--max-points", type=int, default=6000)
    ap.add_argument("--render-scale", type=float, default=1.0)
    ap.add_argument("--samples", default=None, help="pre-decoded samples (.pt) to use instead of --data-dir")
    ap.add_argument("--save-samples", default=None, help="decode --data-dir into this .pt file and exit")
    ap.add_argument("--batch-size", type=int, default=1)
    ap.add_argument("--lr", type=float, default=PretrainConfig.lr)
    ap.add_argument("--metrics", action="store_true", help="also evaluate the held-out views and the latent")
    ap.add_argument("--precision", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--single-samples-per-s", type=float, default=None,
                    help="one GPU's samples/s with the same config: gives the scaling efficiency")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.steps <= args.warmup:
        ap.error("--steps must exceed --warmup")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = 0
    if world > 1:  # started by torchrun
        cuda = args.device.startswith("cuda")
        dist.init_process_group("nccl" if cuda else "gloo")
        rank = dist.get_rank()
        if cuda:
            args.device = f"cuda:{int(os.environ.get('LOCAL_RANK', rank))}"
    if args.samples:
        # a list of sample dicts: len() and [] are all train() needs
        dataset = [expand(s) for s in torch.load(args.samples)]
    else:
        ds = TabletopDataset(args.data_dir, voxel_size=PretrainConfig.voxel_size)  # as a training run loads it
        dataset = [ds[i] for i in range(len(ds))]
    if args.save_samples:
        torch.save([compact(s) for s in dataset], args.save_samples)
        print(f"saved {len(dataset)} samples to {args.save_samples}")
        return
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = tmp
        if world > 1:  # one folder for all ranks: rank 0's
            shared = [tmp]
            dist.broadcast_object_list(shared, src=0)
            out_dir = shared[0]
        cfg = PretrainConfig(data_dir=args.data_dir, out_dir=out_dir, model=args.model, steps=args.steps,
                             device=args.device, max_points=args.max_points, render_scale=args.render_scale,
                             batch_size=args.batch_size, lr=args.lr, image_every=0, ckpt_every=10**9, progress=False,
                             precision=args.precision)
        result = train(cfg, dataset, resume=False, writer=_NullWriter())
        metrics = {}
        if world > 1:
            secs = torch.tensor([h["seconds"] for h in result.history])
            dist.all_reduce(secs, op=dist.ReduceOp.MAX)  # a step ends when its slowest rank does
            for h, t in zip(result.history, secs.tolist()):
                h["seconds"] = t
        if args.metrics and rank == 0:
            from splatkit.pretrain import evaluate, latent_diagnostics, load_pretrained

            module = load_pretrained(f"{tmp}/checkpoint.safetensors", args.device)
            metrics = {**evaluate(module, dataset), **latent_diagnostics(module, dataset, seed=cfg.seed)}
    secs = [h["seconds"] for h in result.history[args.warmup:]]
    med = statistics.median(secs)
    row = dict(model=args.model, device=args.device, steps=args.steps, warmup=args.warmup, samples=len(dataset),
               batch_size=args.batch_size, world_size=world, precision=args.precision, max_points=args.max_points,
               median_step_s=med, steps_per_s=1.0 / med, samples_per_s=world * args.batch_size / med,
               total_s=result.seconds,
               first_render_loss=result.history[0]["render"], last_render_loss=result.history[-1]["render"],
               **metrics)
    if args.single_samples_per_s:
        row["scaling_efficiency"] = row["samples_per_s"] / (world * args.single_samples_per_s)
    row["machine"] = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor()
    row["torch"] = torch.__version__
    if world > 1:
        dist.destroy_process_group()
        if rank > 0:
            return
    print(json.dumps(row, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(row, f, indent=1)


if __name__ == "__main__":
    main()
