"""Model-zoo benchmark: parameter counts and forward / forward+backward time per config.

    python benchmarks/models.py --out results/models.json                 # tiny, small, base on CPU
    python benchmarks/models.py --configs tiny --points 20000 50000 --threads 1 --out t.json
    python benchmarks/models.py --device cuda --out cuda.json

The input is a synthetic tabletop (a table top plus boxes and spheres, surface samples with
per-object colours) in metres; the model normalises it to [-1, 1]^3. The backward pass is of the
paper's loss without the render term (recon + vae + kl) plus the mean dense feature, so it reaches
the whole U-Net. Times are the median (and min) of `--repeats` runs after `--warmup` runs.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from _timing import wall_times
from splatkit.models import build_model, total_loss


def tabletop(n: int, seed: int = 0, device: str = "cpu") -> dict[str, torch.Tensor]:
    """n surface points of a table top with three boxes and two spheres; colours per object."""
    gen = torch.Generator().manual_seed(seed)
    shares = [0.4, 0.15, 0.15, 0.1, 0.1, 0.1]
    counts = [int(n * s) for s in shares]
    counts[0] += n - sum(counts)
    parts, colors = [], []
    table = torch.rand(counts[0], 3, generator=gen) * torch.tensor([1.2, 0.8, 0.0]) - torch.tensor([0.6, 0.4, 0.0])
    parts.append(table)
    boxes = [((0.15, 0.1, 0.1), (-0.3, 0.1, 0.05)), ((0.08, 0.08, 0.2), (0.1, -0.15, 0.1)),
             ((0.2, 0.05, 0.06), (0.35, 0.2, 0.03))]
    for (half, centre), c in zip(boxes, counts[1:4]):
        u = torch.rand(c, 3, generator=gen) * 2 - 1
        axis = torch.randint(0, 3, (c,), generator=gen)
        u[torch.arange(c), axis] = torch.sign(u[torch.arange(c), axis])
        parts.append(u * torch.tensor(half) + torch.tensor(centre))
    for (r, centre), c in zip([(0.07, (0.0, 0.2, 0.07)), (0.05, (-0.1, -0.25, 0.05))], counts[4:]):
        v = torch.randn(c, 3, generator=gen)
        parts.append(r * v / v.norm(dim=1, keepdim=True) + torch.tensor(centre))
    for part in parts:
        base = torch.rand(3, generator=gen)
        colors.append((base + 0.05 * torch.randn(part.shape[0], 3, generator=gen)).clamp(0, 1))
    return {"coord": torch.cat(parts).to(device), "color": torch.cat(colors).to(device)}


def _time(fn, device: str, warmup: int, repeats: int) -> list[float]:
    return wall_times(fn, device, repeats, warmup)[0]


def bench_config(name: str, n: int, device: str, warmup: int, repeats: int) -> dict:
    torch.manual_seed(0)
    model = build_model(name).to(device).train()
    pts = tabletop(n, device=device)
    params = {part: sum(p.numel() for p in getattr(model, part).parameters())
              for part in ("encoder", "plvae", "decoder", "recon_head", "render_heads")
              if getattr(model, part) is not None}

    def forward():
        with torch.no_grad():
            return model(pts)

    def forward_backward():
        model.zero_grad(set_to_none=True)
        out = model(pts)
        loss = total_loss(out, None, {}, w=0.5)["total"] + out["feat"].mean()
        loss.backward()

    out = forward()
    fwd = _time(forward, device, warmup, repeats)
    fwd_bwd = _time(forward_backward, device, warmup, repeats)
    return {
        "config": name, "points": n, "voxels": int(out["voxel_inverse"].max()) + 1,
        "sparse_points": int(out["sparse_feat"].shape[0]), "feat_dim": model.feat_dim,
        "params_total": sum(p.numel() for p in model.parameters()), "params": params,
        "forward_s": {"median": statistics.median(fwd), "min": min(fwd)},
        "forward_backward_s": {"median": statistics.median(fwd_bwd), "min": min(fwd_bwd)},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="path of the JSON results file")
    ap.add_argument("--configs", nargs="+", default=["tiny", "small", "base"])
    ap.add_argument("--points", nargs="+", type=int, default=[20000])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda: CUDA is not available")
    rows = []
    for name in args.configs:
        for n in args.points:
            row = bench_config(name, n, args.device, args.warmup, args.repeats)
            rows.append(row)
            print(f"{name:6s} N={n:7d} voxels={row['voxels']:7d} sparse={row['sparse_points']:6d} "
                  f"params={row['params_total'] / 1e6:7.2f}M  fwd {row['forward_s']['median']:.3f}s  "
                  f"fwd+bwd {row['forward_backward_s']['median']:.3f}s (min {row['forward_backward_s']['min']:.3f}s)",
                  flush=True)
    meta = {"device": args.device, "threads": torch.get_num_threads(), "torch": torch.__version__,
            "machine": platform.machine(), "processor": platform.processor(),
            "cuda_device": torch.cuda.get_device_name() if args.device.startswith("cuda") else None,
            "date": time.strftime("%Y-%m-%d")}
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"meta": meta, "results": rows}, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
