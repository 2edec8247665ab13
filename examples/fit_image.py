"""Fit random 3D Gaussians to an image with Adam, through ``splatkit.rasterization``.

    python examples/fit_image.py                      # the bundled target, CPU, ~2 minutes
    python examples/fit_image.py --image my.png --steps 3000 --gaussians 8000 --device cuda

Writes TensorBoard logs, progress PNGs (target | render) and the final render under --out.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

import splatkit

ASSET = Path(__file__).resolve().parent / "assets" / "fit_target.png"


@dataclass
class FitResult:
    losses: list[float]
    psnr: float
    seconds: float
    render: torch.Tensor  # [H, W, 3] in [0, 1]


def load_image(path: str | os.PathLike, size: int | None = None) -> torch.Tensor:
    """RGB float image [H, W, 3] in [0, 1]."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"image: cannot read {path}")
    if size is not None:
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)).float() / 255.0


def fit(
    target: torch.Tensor,
    n_gaussians: int = 4000,
    steps: int = 2000,
    lr: float = 0.01,
    seed: int = 0,
    device: str = "cpu",
    time_limit: float | None = None,
    log_every: int = 50,
    out_dir: str | None = None,
    progress: bool = True,
) -> FitResult:
    """Optimises N Gaussians seen by one camera at the origin so that the render matches ``target``."""
    H, W = target.shape[:2]
    g = torch.Generator().manual_seed(seed)
    f = 0.5 * W / math.tan(0.5 * math.radians(50))
    z = 3.0
    half_w, half_h = 0.5 * W * z / f, 0.5 * H * z / f
    means = torch.stack([(torch.rand(n_gaussians, generator=g) * 2 - 1) * half_w,
                         (torch.rand(n_gaussians, generator=g) * 2 - 1) * half_h,
                         z + torch.rand(n_gaussians, generator=g) - 0.5], -1)
    params = {
        "means": means,
        "log_scales": torch.full((n_gaussians, 3), math.log(1.5 * half_w / math.sqrt(n_gaussians))),
        "quats": torch.randn(n_gaussians, 4, generator=g),
        "logit_opacities": torch.zeros(n_gaussians),
        "logit_colors": torch.randn(n_gaussians, 3, generator=g) * 0.5,
    }
    params = {k: v.to(device).requires_grad_(True) for k, v in params.items()}
    opt = torch.optim.Adam([
        {"params": [params["means"]], "lr": lr * half_w * 0.2},
        {"params": [params["log_scales"]], "lr": lr * 0.5},
        {"params": [params["quats"]], "lr": lr * 0.1},
        {"params": [params["logit_opacities"]], "lr": lr * 5},
        {"params": [params["logit_colors"]], "lr": lr * 2},
    ])
    viewmat = torch.eye(4, device=device)[None]
    K = torch.tensor([[[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]], device=device)
    target = target.to(device)
    writer = None
    if out_dir is not None:
        from torch.utils.tensorboard import SummaryWriter

        os.makedirs(out_dir, exist_ok=True)
        writer = SummaryWriter(out_dir)

    def render():
        img, _, _ = splatkit.rasterization(
            params["means"], params["quats"], torch.exp(params["log_scales"]), torch.sigmoid(params["logit_opacities"]),
            torch.sigmoid(params["logit_colors"]), viewmat, K, W, H)
        return img[0]

    losses: list[float] = []
    t0 = time.perf_counter()
    bar = tqdm(range(steps), desc="fit", disable=not progress)
    for step in bar:
        img = render()
        loss = torch.nn.functional.mse_loss(img, target) + 0.2 * (img - target).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if step % log_every == 0:
            psnr = -10 * math.log10(max(torch.nn.functional.mse_loss(img.detach(), target).item(), 1e-12))
            bar.set_postfix(loss=f"{losses[-1]:.4f}", psnr=f"{psnr:.2f}")
            if writer is not None:
                writer.add_scalar("loss", losses[-1], step)
                writer.add_scalar("psnr", psnr, step)
                _save_pair(Path(out_dir) / "progress.png", target, img.detach())
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            break
    with torch.no_grad():
        final = render().clamp(0, 1)
    psnr = -10 * math.log10(max(torch.nn.functional.mse_loss(final, target).item(), 1e-12))
    seconds = time.perf_counter() - t0
    if writer is not None:
        writer.add_scalar("psnr", psnr, len(losses))
        writer.close()
        _save_pair(Path(out_dir) / "final.png", target, final)
    return FitResult(losses=losses, psnr=psnr, seconds=seconds, render=final.cpu())


def _save_pair(path: Path, target: torch.Tensor, img: torch.Tensor) -> None:
    pair = torch.cat([target, img.clamp(0, 1)], dim=1).cpu().numpy()
    cv2.imwrite(str(path), cv2.cvtColor((pair * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--image", default=str(ASSET))
    ap.add_argument("--size", type=int, default=None, help="resize to size x size first")
    ap.add_argument("--gaussians", type=int, default=4000)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--time-limit", type=float, default=120.0, help="seconds; stop early once reached")
    ap.add_argument("--lr", type=float, default=0.01)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="outputs/fit_image")
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    res = fit(load_image(args.image, args.size), args.gaussians, args.steps, args.lr, args.seed, args.device,
              args.time_limit, out_dir=args.out)
    print(f"PSNR {res.psnr:.2f} dB after {len(res.losses)} steps in {res.seconds:.1f} s; images in {args.out}")


if __name__ == "__main__":
    main()
