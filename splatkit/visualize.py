"""Images a person can look at: depth colormaps, PCA of feature maps, render-vs-truth grids."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor


def depth_colormap(depth: Tensor, valid: Tensor | None = None, lo: float | None = None, hi: float | None = None,
                   near_warm: bool = False) -> np.ndarray:
    """[H, W] metres -> [H, W, 3] uint8 RGB (turbo, far = warm unless ``near_warm``); invalid pixels black."""
    d = depth.detach().float().cpu()
    v = (d > 0) if valid is None else valid.detach().cpu()
    if v.any():
        lo = float(d[v].min()) if lo is None else lo
        hi = float(d[v].max()) if hi is None else hi
    else:
        lo, hi = 0.0, 1.0
    x = ((d - lo) / max(hi - lo, 1e-6)).clamp(0, 1).numpy()
    if near_warm:
        x = 1.0 - x
    img = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1].copy()
    img[~v.numpy()] = 0
    return img


def feature_pca(feats: Tensor) -> np.ndarray:
    """[V, H, W, D] feature maps -> [V, H, W, 3] uint8: the first three principal components,
    shared across views so colours are comparable."""
    f = feats.detach().float().cpu()
    flat = f.reshape(-1, f.shape[-1])
    flat = flat - flat.mean(0, keepdim=True)
    if flat.shape[1] >= 3:
        _, _, v = torch.pca_lowrank(flat, q=3, center=False)
        proj = flat @ v[:, :3]
    else:
        proj = torch.cat([flat, flat.new_zeros(flat.shape[0], 3 - flat.shape[1])], 1)
    lo, hi = proj.quantile(0.01, dim=0), proj.quantile(0.99, dim=0)
    proj = ((proj - lo) / (hi - lo).clamp_min(1e-6)).clamp(0, 1)
    return (proj.reshape(*f.shape[:-1], 3).numpy() * 255).astype(np.uint8)


def _rgb8(x: Tensor) -> np.ndarray:
    return (x.detach().float().cpu().clamp(0, 1).numpy() * 255).astype(np.uint8)


GRID_COLUMNS = ("GT RGB", "RGB", "GT depth", "depth", "features", "GT semantic", "semantic")


def _header(width: int, labels: tuple[str, ...]) -> np.ndarray:
    """A white strip with one label centred over each column of ``width`` pixels."""
    h = 14
    strip = np.full((h, width * len(labels), 3), 255, dtype=np.uint8)
    scale = min(0.4, 0.4 * width / 96)
    for i, text in enumerate(labels):
        (tw, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        x = i * width + max(0, (width - tw) // 2)
        cv2.putText(strip, text, (x, h - 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def render_grid(r: dict[str, Tensor], path: str | os.PathLike, max_views: int = 4) -> np.ndarray:
    """A PNG with a labelled header and one row per view: GT RGB | rendered RGB | GT depth |
    rendered depth | feature PCA | semantic target PCA | rendered semantic PCA. Returns the RGB grid."""
    V = min(r["rgb"].shape[0], max_views)
    gt_valid = r["gt_depth"] > 0
    lo = float(r["gt_depth"][gt_valid].min()) if gt_valid.any() else 0.0
    hi = float(r["gt_depth"][gt_valid].max()) if gt_valid.any() else 1.0
    feat = feature_pca(r["feat"][:V])
    sem = torch.cat([r["gt_semantic"][:V], r["semantic"][:V]])
    sem_pca = feature_pca(sem)
    rows = []
    for v in range(V):
        row = [_rgb8(r["gt_rgb"][v]), _rgb8(r["rgb"][v]),
               depth_colormap(r["gt_depth"][v], lo=lo, hi=hi),
               depth_colormap(r["depth"][v], r["alpha"][v] > 0.5, lo=lo, hi=hi),
               feat[v], sem_pca[v], sem_pca[V + v]]
        rows.append(np.concatenate(row, axis=1))
    grid = np.concatenate([_header(rows[0].shape[1] // len(GRID_COLUMNS), GRID_COLUMNS), *rows], axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    return grid
