"""The labelled image grids a training run writes."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from splatkit.visualize import GRID_COLUMNS, render_grid


def test_render_grid_has_a_labelled_header_and_one_row_per_view(tmp_path):
    g = torch.Generator().manual_seed(0)
    V, H, W = 3, 24, 32
    r = {"rgb": torch.rand(V, H, W, 3, generator=g), "gt_rgb": torch.rand(V, H, W, 3, generator=g),
         "depth": torch.rand(V, H, W, generator=g) + 1, "gt_depth": torch.rand(V, H, W, generator=g) + 1,
         "alpha": torch.ones(V, H, W), "feat": torch.randn(V, H, W, 8, generator=g),
         "semantic": torch.randn(V, H, W, 4, generator=g), "gt_semantic": torch.randn(V, H, W, 4, generator=g)}
    grid = render_grid(r, tmp_path / "g.png")
    header = grid.shape[0] - V * H
    assert grid.shape[1] == W * len(GRID_COLUMNS) and 8 <= header <= 24
    assert (grid[:header] < 128).any() and (grid[:header] == 255).mean() > 0.5  # dark text on white
    np.testing.assert_array_equal(grid[header:header + H, :W], (r["gt_rgb"][0].numpy() * 255).astype(np.uint8))
    on_disk = cv2.cvtColor(cv2.imread(str(tmp_path / "g.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(on_disk, grid)
