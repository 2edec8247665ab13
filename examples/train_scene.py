"""Fit a full 3D Gaussian Splatting scene to a multi-view image set with splatkit (gsplat's simple_trainer recipe).

    python examples/train_scene.py                       # bundled tabletop scene, 40 views at 128x96, CPU, a few minutes
    python examples/train_scene.py --strategy mcmc       # MCMC densification instead of gsplat's DefaultStrategy
    python examples/train_scene.py --colmap scene/sparse/0 --images scene/images --downscale 4 \\
        --steps 30000 --sh-degree-interval 1000 --refine-start 500 --refine-stop 15000 \\
        --refine-every 100 --reset-every 3000 --eval-every 7000 --device cuda   # gsplat's full schedule

The recipe: SH degree 3 switched on one degree every --sh-degree-interval steps; Adam per parameter
with simple_trainer's learning rates (means' scaled by the scene extent, 1.1 x the largest camera
distance from the cameras' mean, and decayed exponentially to 1% over the run); loss (1 - lambda) L1
+ lambda (1 - SSIM) with lambda = 0.2; DefaultStrategy (or MCMCStrategy, with simple_trainer's
mcmc settings: opacity 0.5 and scale 0.1 at init, opacity and scale regularisers 0.01)
densification. The embedded default has a short schedule of its own (few steps, early refinement,
no opacity reset) so that it finishes on two CPU cores in a few minutes.

Every view ``i`` with ``i % 8 == 0`` is held out. Under --out: TensorBoard logs (tb/), labelled
GT | render grids of the held-out views at every evaluation (grids/), metrics.json (held-out PSNR
and SSIM per evaluation, the mean-colour baseline's PSNR, Gaussian counts, timings) and the
trained scene as a 3DGS PLY (point_cloud.ply), which SuperSplat, the Inria viewers and
``newton.Gaussian.create_from_ply`` open.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

import splatkit
from splatkit.losses import fused_ssim, psnr
from splatkit.ply import export_splats
from splatkit.scenes.multiview import MultiViewScene, bundled_views, colmap_views, mean_color_psnr
from splatkit.strategy import DefaultStrategy, MCMCStrategy

SH_C0 = 0.28209479177387814


@dataclass
class TrainSceneConfig:
    """Every setting of a run (the command-line flags are these names with dashes)."""

    # data: a COLMAP capture (--colmap, --images), else a bundled scene rendered from many cameras
    colmap: str | None = None
    images: str | None = None
    downscale: float = 1.0
    scene: str = "tabletop_a"
    views: int = 40
    width: int = 128
    height: int = 96
    test_every: int = 8
    data_dir: str = "outputs/train_scene_data"
    # initialisation: "points" = fused depth (bundled) or SfM points (COLMAP); "random" = gsplat's cube
    init: Literal["points", "random"] = "points"
    init_num_pts: int = 100_000
    init_extent: float = 3.0
    init_opa: float | None = None  # None: 0.1 (default strategy) or 0.5 (mcmc), as simple_trainer
    init_scale: float | None = None  # None: 1.0 (default) or 0.1 (mcmc)
    voxel_size: float = 0.04
    # schedule
    steps: int = 400
    sh_degree: int = 3
    sh_degree_interval: int = 80
    strategy: Literal["default", "mcmc"] = "default"
    refine_start: int = 100
    refine_stop: int = 320
    refine_every: int = 50
    reset_every: int = 100_000  # no opacity reset in a short run
    cap_max: int = 40_000  # MCMC's Gaussian budget
    # loss and learning rates (gsplat simple_trainer)
    ssim_lambda: float = 0.2
    opacity_reg: float | None = None  # None: 0 (default) or 0.01 (mcmc)
    scale_reg: float | None = None  # None: 0 (default) or 0.01 (mcmc)
    visible_adam: bool = False  # simple_trainer's visible_adam: SelectiveAdam, only visible Gaussians step
    means_lr: float = 1.6e-4
    scales_lr: float = 5e-3
    opacities_lr: float = 5e-2
    quats_lr: float = 1e-3
    sh0_lr: float = 2.5e-3
    shN_lr: float = 2.5e-3 / 20
    near_plane: float = 0.01
    far_plane: float = 1e10
    # run
    eval_every: int = 200
    out: str = "outputs/train_scene"
    device: str = "cpu"
    seed: int = 0
    progress: bool = True


# --------------------------------------------------------------------------------------------
# model


def init_splats(cfg: TrainSceneConfig, points: torch.Tensor, colors: torch.Tensor, scene_scale: float,
                generator: torch.Generator, center: torch.Tensor) -> dict[str, torch.nn.Parameter]:
    """gsplat's create_splats_with_optimizers: log scales from the mean distance to the 3 nearest
    neighbours, random quaternions, constant opacity, SH degree 0 from the colours and the rest 0.
    ``init="random"`` draws points in a cube of half width init_extent x scene_scale about ``center``
    (the cameras' mean: the origin of gsplat's normalised COLMAP frame)."""
    mcmc = cfg.strategy == "mcmc"
    init_opa = cfg.init_opa if cfg.init_opa is not None else (0.5 if mcmc else 0.1)
    init_scale = cfg.init_scale if cfg.init_scale is not None else (0.1 if mcmc else 1.0)
    if cfg.init == "random":
        points = center + cfg.init_extent * scene_scale * (torch.rand(cfg.init_num_pts, 3, generator=generator) * 2 - 1)
        colors = torch.rand(cfg.init_num_pts, 3, generator=generator)
    sqd, _ = splatkit.knn(points.float(), 4)
    dist = sqd[:, 1:].clamp_min(0).mean(-1).sqrt().clamp_min(1e-7)
    N = points.shape[0]
    sh = torch.zeros(N, (cfg.sh_degree + 1) ** 2, 3)
    sh[:, 0] = (colors - 0.5) / SH_C0
    params = {
        "means": points.float(),
        "scales": torch.log(dist * init_scale)[:, None].repeat(1, 3),
        "quats": torch.rand(N, 4, generator=generator),
        "opacities": torch.logit(torch.full((N,), init_opa)),
        "sh0": sh[:, :1].contiguous(),
        "shN": sh[:, 1:].contiguous(),
    }
    return {k: torch.nn.Parameter(v.to(cfg.device)) for k, v in params.items()}


def make_optimizers(cfg: TrainSceneConfig, params: dict, scene_scale: float) -> dict[str, torch.optim.Adam]:
    """Adam per parameter (SelectiveAdam with ``visible_adam``), simple_trainer's rates and eps."""
    lrs = {"means": cfg.means_lr * scene_scale, "scales": cfg.scales_lr, "quats": cfg.quats_lr,
           "opacities": cfg.opacities_lr, "sh0": cfg.sh0_lr, "shN": cfg.shN_lr}
    cls = splatkit.SelectiveAdam if cfg.visible_adam else torch.optim.Adam
    return {k: cls([{"params": [params[k]], "lr": lr, "name": k}], eps=1e-15, betas=(0.9, 0.999))
            for k, lr in lrs.items()}


def render(params: dict, viewmats: torch.Tensor, Ks: torch.Tensor, width: int, height: int, sh_degree: int,
           cfg: TrainSceneConfig, absgrad: bool = False):
    """[B, H, W, 3] images, [B, H, W, 1] alphas and the rasterizer's info of B cameras."""
    colors = torch.cat([params["sh0"], params["shN"]], 1)
    return splatkit.rasterization(
        params["means"], params["quats"], torch.exp(params["scales"]), torch.sigmoid(params["opacities"]), colors,
        viewmats, Ks, width, height, sh_degree=sh_degree, near_plane=cfg.near_plane, far_plane=cfg.far_plane,
        packed=False, absgrad=absgrad)


# --------------------------------------------------------------------------------------------
# evaluation and images


def _label_strip(width: int, labels: list[str], h: int = 14) -> np.ndarray:
    strip = np.full((h, width * len(labels), 3), 255, np.uint8)
    scale = min(0.4, 0.4 * width / 96)
    for i, text in enumerate(labels):
        (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        cv2.putText(strip, text, (i * width + max(0, (width - tw) // 2), h - 4), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def eval_grid(gt: torch.Tensor, pred: torch.Tensor, names: list[str], psnrs: list[float]) -> np.ndarray:
    """[rows, cols, 3] uint8 RGB: a labelled header, then one GT | render row per held-out view."""
    W = gt.shape[2]
    rows = [_label_strip(W, ["GT", "render"])]
    for v in range(gt.shape[0]):
        pair = torch.cat([gt[v], pred[v]], 1).clamp(0, 1).cpu().numpy()
        rows.append(_label_strip(W, [names[v], f"{psnrs[v]:.2f} dB"], h=12))
        rows.append((pair * 255 + 0.5).astype(np.uint8))
    return np.concatenate(rows, 0)


@torch.no_grad()
def evaluate(params: dict, data: MultiViewScene, cfg: TrainSceneConfig, sh_degree: int):
    """Held-out PSNR and SSIM (means over the views) and the rendered held-out images."""
    dev = params["means"].device
    idx = data.test
    preds = []
    for i in idx.tolist():  # one view at a time: the same peak memory as a training step
        img, _, _ = render(params, data.viewmats[i:i + 1].to(dev), data.Ks[i:i + 1].to(dev), data.width,
                           data.height, sh_degree, cfg)
        preds.append(img.clamp(0, 1))
    pred = torch.cat(preds)
    gt = data.images[idx].to(dev)
    p = psnr(pred, gt)
    s = torch.stack([fused_ssim(pred[i:i + 1].permute(0, 3, 1, 2), gt[i:i + 1].permute(0, 3, 1, 2), padding="valid",
                                train=False) for i in range(pred.shape[0])])
    return float(p.mean()), float(s.mean()), p.tolist(), pred


# --------------------------------------------------------------------------------------------
# training


def load_data(cfg: TrainSceneConfig) -> MultiViewScene:
    if cfg.colmap is not None or cfg.images is not None:
        if cfg.colmap is None or cfg.images is None:
            raise ValueError("--colmap and --images: give both (the sparse model folder and the image folder)")
        return colmap_views(cfg.colmap, cfg.images, cfg.downscale, cfg.test_every)
    return bundled_views(cfg.data_dir, cfg.scene, cfg.views, cfg.width, cfg.height, cfg.seed, cfg.test_every,
                         cfg.voxel_size)


def train_scene(cfg: TrainSceneConfig) -> dict:
    """Runs one fit; returns (and writes to ``cfg.out/metrics.json``) the metrics."""
    if cfg.strategy not in ("default", "mcmc"):
        raise ValueError(f"strategy: expected 'default' or 'mcmc', got {cfg.strategy!r}")
    if cfg.init not in ("points", "random"):
        raise ValueError(f"init: expected 'points' or 'random', got {cfg.init!r}")
    if not 0 <= cfg.sh_degree <= 3:
        raise ValueError(f"sh_degree: expected 0..3, got {cfg.sh_degree}")
    if cfg.steps < 1 or cfg.eval_every < 1 or cfg.sh_degree_interval < 1:
        raise ValueError("steps, eval_every, sh_degree_interval: expected integers >= 1")
    t_start = time.perf_counter()
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    out = Path(cfg.out)
    (out / "grids").mkdir(parents=True, exist_ok=True)
    data = load_data(cfg)
    if data.test.numel() == 0:
        raise ValueError("test_every: the run needs held-out views (use 2 or more)")
    t_data = time.perf_counter() - t_start
    dev = torch.device(cfg.device)
    scene_scale = data.scene_scale() * 1.1  # simple_trainer's margin
    baseline = mean_color_psnr(data)

    params = init_splats(cfg, data.points, data.colors, scene_scale, g, data.camera_centers().mean(0))
    optimizers = make_optimizers(cfg, params, scene_scale)
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizers["means"], gamma=0.01 ** (1.0 / cfg.steps))
    mcmc = cfg.strategy == "mcmc"
    if mcmc:
        strategy = MCMCStrategy(cap_max=cfg.cap_max, refine_start_iter=cfg.refine_start,
                                refine_stop_iter=cfg.refine_stop, refine_every=cfg.refine_every)
        strategy_state = strategy.initialize_state()
    else:
        strategy = DefaultStrategy(refine_start_iter=cfg.refine_start, refine_stop_iter=cfg.refine_stop,
                                   refine_every=cfg.refine_every, reset_every=cfg.reset_every)
        strategy_state = strategy.initialize_state(scene_scale=scene_scale)
    strategy.check_sanity(params, optimizers)
    opacity_reg = cfg.opacity_reg if cfg.opacity_reg is not None else (0.01 if mcmc else 0.0)
    scale_reg = cfg.scale_reg if cfg.scale_reg is not None else (0.01 if mcmc else 0.0)

    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(out / "tb"))
    images = data.images.to(dev)
    viewmats, Ks = data.viewmats.to(dev), data.Ks.to(dev)
    H, W = data.height, data.width
    metrics: dict = {"baseline_mean_color_psnr": baseline, "scene_scale": scene_scale,
                     "train_views": data.train.numel(), "test_views": data.test.numel(), "width": W, "height": H,
                     "init_gaussians": int(params["means"].shape[0]), "data_seconds": t_data, "evals": [],
                     "config": dataclasses.asdict(cfg)}
    losses: list[float] = []
    order = data.train[torch.randperm(data.train.numel(), generator=g)]
    t_train = time.perf_counter()
    bar = tqdm(range(cfg.steps), desc="train", disable=not cfg.progress, dynamic_ncols=True)
    for step in bar:
        k = step % order.numel()
        if k == 0 and step > 0:
            order = data.train[torch.randperm(data.train.numel(), generator=g)]
        i = int(order[k])
        sh_degree = min(step // cfg.sh_degree_interval, cfg.sh_degree)
        img, _, info = render(params, viewmats[i:i + 1], Ks[i:i + 1], W, H, sh_degree, cfg,
                              absgrad=getattr(strategy, "absgrad", False))
        strategy.step_pre_backward(params, optimizers, strategy_state, step, info)
        gt = images[i:i + 1]
        l1 = F.l1_loss(img, gt)
        ssim = fused_ssim(img.permute(0, 3, 1, 2), gt.permute(0, 3, 1, 2), padding="valid")
        loss = (1.0 - cfg.ssim_lambda) * l1 + cfg.ssim_lambda * (1.0 - ssim)
        if opacity_reg > 0:
            loss = loss + opacity_reg * torch.sigmoid(params["opacities"]).mean()
        if scale_reg > 0:
            loss = loss + scale_reg * torch.exp(params["scales"]).mean()
        loss.backward()
        visible = (info["radii"] > 0).all(-1).any(0) if cfg.visible_adam else None
        for opt in optimizers.values():
            opt.step(visible) if cfg.visible_adam else opt.step()
            opt.zero_grad(set_to_none=True)
        scheduler.step()
        if mcmc:
            strategy.step_post_backward(params, optimizers, strategy_state, step, info, lr=scheduler.get_last_lr()[0])
        else:
            strategy.step_post_backward(params, optimizers, strategy_state, step, info, packed=False)
        losses.append(float(loss.detach()))
        n = int(params["means"].shape[0])
        if step % 10 == 0:
            with torch.no_grad():
                train_psnr = float(psnr(img.detach(), gt).mean())
            writer.add_scalar("train/loss", losses[-1], step)
            writer.add_scalar("train/l1", float(l1.detach()), step)
            writer.add_scalar("train/ssim", float(ssim.detach()), step)
            writer.add_scalar("train/psnr", train_psnr, step)
            writer.add_scalar("train/num_gaussians", n, step)
            writer.add_scalar("train/sh_degree", sh_degree, step)
            bar.set_postfix(loss=f"{losses[-1]:.4f}", n=n, sh=sh_degree)
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
            p, s, per_view, pred = evaluate(params, data, cfg, sh_degree)
            grid = eval_grid(images[data.test], pred, [data.names[j] for j in data.test.tolist()], per_view)
            cv2.imwrite(str(out / "grids" / f"step_{step + 1:06d}.png"), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
            writer.add_image("eval/grid", grid, step + 1, dataformats="HWC")
            writer.add_scalar("eval/psnr", p, step + 1)
            writer.add_scalar("eval/ssim", s, step + 1)
            writer.add_scalar("eval/num_gaussians", n, step + 1)
            metrics["evals"].append({"step": step + 1, "psnr": p, "ssim": s, "psnr_per_view": per_view,
                                     "num_gaussians": n, "train_seconds": time.perf_counter() - t_train})
            bar.write(f"step {step + 1}: held-out PSNR {p:.2f} dB, SSIM {s:.4f}, {n} Gaussians "
                      f"(mean-colour baseline {baseline:.2f} dB)")
    writer.close()
    ply = out / "point_cloud.ply"
    export_splats(params["means"], params["scales"], params["quats"], params["opacities"], params["sh0"],
                  params["shN"], save_to=str(ply))
    last = metrics["evals"][-1]
    metrics.update({"psnr": last["psnr"], "ssim": last["ssim"], "num_gaussians": last["num_gaussians"],
                    "train_seconds": time.perf_counter() - t_train, "total_seconds": time.perf_counter() - t_start,
                    "losses_first_last": [losses[0], float(np.mean(losses[-10:]))], "ply": str(ply)})
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    metrics["losses"] = losses
    return metrics


def parse_args(argv: list[str] | None = None) -> TrainSceneConfig:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    defaults = TrainSceneConfig()
    for f in dataclasses.fields(TrainSceneConfig):
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        if isinstance(default, bool):
            ap.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default)
            continue
        typ = {"int": int, "float": float, "float | None": float}.get(str(f.type), str)
        choices = {"init": ["points", "random"], "strategy": ["default", "mcmc"]}.get(f.name)
        ap.add_argument(flag, dest=f.name, type=typ, default=default, choices=choices, help=f"default: {default}")
    return TrainSceneConfig(**vars(ap.parse_args(argv)))


def main(argv: list[str] | None = None) -> dict:
    cfg = parse_args(argv)
    m = train_scene(cfg)
    print(f"held-out PSNR {m['psnr']:.2f} dB, SSIM {m['ssim']:.4f} (mean-colour baseline {m['baseline_mean_color_psnr']:.2f} dB), "
          f"{m['num_gaussians']} Gaussians, {m['total_seconds']:.0f} s; outputs in {cfg.out}")
    return m


if __name__ == "__main__":
    main()
