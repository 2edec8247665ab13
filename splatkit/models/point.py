"""A light point-cloud batch structure and the preprocessing the PTv3 U-Net needs.

`Point` carries coordinates, voxel coordinates, features and the batch index of every point, plus
the serialization (space-filling-curve codes, orders and inverses) and caches of neighbour / patch
tables that blocks of one stage share. It is a plain dataclass: modules return new `Point`s with
`point.with_feat(...)` rather than mutating tensors, so autograd sees a clean graph.

Coordinates are normalised per batch element (`normalize_coords`): centred on the bounding-box
centre and divided by half the largest bounding-box extent, so every cloud lies in [-1, 1]^3. This
is what makes the N(0, I) prior on the PL-VAE coordinate latent meaningful and lets `grid_size` be
given in those unit-scale coordinates (0.02 = 100 voxels across a scene).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from torch import Tensor


@dataclass
class Point:
    """Sparse points of one U-Net stage, batched by a per-point batch index.

    Attributes:
        coord: [N, 3] float, (normalised) coordinates.
        feat: [N, C] float, features.
        batch: [N] int64, batch index in [0, B).
        grid_coord: [N, 3] int64, non-negative voxel coordinates, unique per batch element.
        serialized_code: [O, N] int64, curve code per order (batch in the high bits), or None.
        serialized_order: [O, N] int64, argsort of each code, or None.
        serialized_inverse: [O, N] int64, inverse permutation of each order, or None.
        serialized_depth: bits per axis used by the codes.
        pooling_parent: the finer `Point` this one was pooled from (for unpooling), or None.
        pooling_inverse: [N_parent] int64, index of the pooled point each parent point fell in.
        cache: tables shared by the blocks of one stage (neighbour tables, patch padding).
    """

    coord: Tensor
    feat: Tensor
    batch: Tensor
    grid_coord: Tensor
    serialized_code: Tensor | None = None
    serialized_order: Tensor | None = None
    serialized_inverse: Tensor | None = None
    serialized_depth: int = 0
    pooling_parent: "Point | None" = None
    pooling_inverse: Tensor | None = None
    cache: dict = field(default_factory=dict)

    @property
    def num_points(self) -> int:
        return int(self.coord.shape[0])

    @property
    def num_batches(self) -> int:
        return int(self.batch.max().item()) + 1 if self.batch.numel() else 0

    def with_feat(self, feat: Tensor) -> "Point":
        """A shallow copy holding `feat` [N, C']; structure and caches are shared."""
        if feat.shape[0] != self.num_points:
            raise ValueError(f"feat: expected {self.num_points} rows, got {feat.shape[0]}")
        return dataclasses.replace(self, feat=feat)


def check_batch(batch: Tensor | None, n: int, device: torch.device) -> Tensor:
    """Validate a batch index vector (or build the all-zeros one)."""
    if batch is None:
        return torch.zeros(n, dtype=torch.long, device=device)
    if batch.dim() != 1 or batch.shape[0] != n:
        raise ValueError(f"batch: expected shape [{n}], got {list(batch.shape)}")
    if batch.dtype not in (torch.int32, torch.int64) or (n and int(batch.min()) < 0):
        raise ValueError("batch: expected non-negative integers")
    return batch.long()


def normalize_coords(coord: Tensor, batch: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Map each batch element's cloud into [-1, 1]^3.

    Args:
        coord: [N, 3] float world coordinates.
        batch: [N] int64 batch index.
    Returns:
        coord_norm [N, 3] = (coord - center[batch]) / scale[batch], center [B, 3] (bounding-box
        centre) and scale [B] (half the largest bounding-box extent, at least 1e-6).
        World coordinates come back as coord_norm * scale + center.
    """
    b = int(batch.max().item()) + 1
    idx = batch[:, None].expand(-1, 3)
    lo = coord.new_full((b, 3), float("inf")).scatter_reduce(0, idx, coord, "amin")
    hi = coord.new_full((b, 3), float("-inf")).scatter_reduce(0, idx, coord, "amax")
    center = 0.5 * (lo + hi)
    scale = (0.5 * (hi - lo).amax(dim=1)).clamp_min(1e-6)
    return (coord - center[batch]) / scale[batch, None], center, scale


def voxelize(coord: Tensor, batch: Tensor, grid_size: float) -> tuple[Tensor, Tensor]:
    """Voxel coordinates relative to each batch element's minimum corner.

    Args:
        coord: [N, 3] float, batch: [N] int64, grid_size: voxel edge in coord units.
    Returns:
        grid_coord [N, 3] int64 (non-negative) and the per-point flat key [N] int64 that is unique
        per (batch, voxel).
    """
    b = int(batch.max().item()) + 1
    lo = coord.new_full((b, 3), float("inf")).scatter_reduce(
        0, batch[:, None].expand(-1, 3), coord, "amin")
    grid = torch.floor((coord - lo[batch]) / grid_size).long()
    extent = int(grid.max().item()) + 1
    key = ((batch * extent + grid[:, 0]) * extent + grid[:, 1]) * extent + grid[:, 2]
    return grid, key


def grid_sample(coord: Tensor, feat: Tensor, batch: Tensor, grid_size: float) -> tuple[Point, Tensor]:
    """Pool points that share a voxel into one sparse point (mean of coord and feat).

    Unlike Pointcept's training-time GridSample (one random point per voxel) this averages all
    points of a voxel, so it is deterministic and every input point contributes.

    Args:
        coord: [N, 3] normalised coordinates, feat: [N, C], batch: [N], grid_size > 0.
    Returns:
        a `Point` with M <= N unique voxels (sorted by batch, then voxel) and `inverse` [N] int64,
        the voxel of every input point, so `voxel_values[inverse]` broadcasts back to the N points.
    """
    if not grid_size > 0:
        raise ValueError(f"grid_size: expected a positive float, got {grid_size}")
    grid, key = voxelize(coord, batch, grid_size)
    _, inverse, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
    m = counts.shape[0]
    denom = counts.to(coord.dtype)[:, None]
    v_coord = coord.new_zeros(m, 3).index_add_(0, inverse, coord) / denom
    v_feat = feat.new_zeros(m, feat.shape[1]).index_add_(0, inverse, feat) / denom
    # Every point of a voxel shares grid and batch: any representative works; take the max index.
    head = torch.full((m,), -1, dtype=torch.long, device=coord.device).scatter_reduce(
        0, inverse, torch.arange(coord.shape[0], device=coord.device), "amax")
    point = Point(coord=v_coord, feat=v_feat, batch=batch[head], grid_coord=grid[head])
    return point, inverse
