"""The fitting example optimises Gaussians through the rasterizer: a tiny run must cut the loss tenfold."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import torch

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "fit_image.py"


def _load():
    spec = importlib.util.spec_from_file_location("fit_image", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_tiny_fit_lowers_loss_tenfold(tmp_path):
    fit_image = _load()
    target = fit_image.load_image(fit_image.ASSET, size=32)
    res = fit_image.fit(target, n_gaussians=400, steps=150, lr=0.02, seed=0, out_dir=str(tmp_path), progress=False)
    assert min(res.losses[-10:]) < res.losses[0] / 10, (res.losses[0], res.losses[-10:])
    assert res.psnr > 20.0
    assert (tmp_path / "final.png").exists() and (tmp_path / "progress.png").exists()
    assert torch.isfinite(res.render).all()
