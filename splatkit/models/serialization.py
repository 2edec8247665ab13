"""Serialization of sparse points along space-filling curves (PTv3's point ordering).

Each order ("z", "z-trans", "hilbert", "hilbert-trans") sorts the voxels of every batch element
along a curve; the batch index sits in the high bits of the code, so batch elements stay
contiguous. Codes come from `splatkit.geometry.curve_codes`. Coarser levels are plain right
shifts of the codes (code >> 3 is the parent voxel's code), which is how pooling reuses them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import Tensor

from splatkit.geometry import CURVE_ORDERS

from .point import Point

ORDERS = CURVE_ORDERS


def invert_permutation(order: Tensor) -> Tensor:
    """[..., N] permutations -> their inverses: inverse[..., order[..., i]] = i."""
    arange = torch.arange(order.shape[-1], device=order.device).expand_as(order)
    return torch.empty_like(order).scatter_(-1, order, arange)


def serialization_depth(grid_coord: Tensor) -> int:
    """Bits per axis that hold every voxel coordinate (Pointcept: bit_length(max + 1))."""
    return max(1, int(grid_coord.max().item() + 1).bit_length()) if grid_coord.numel() else 1


def serialize(point: Point, orders: Sequence[str] = ORDERS, shuffle: bool = False) -> Point:
    """Attach curve codes, orders and inverses for `orders` to `point`.

    Args:
        point: a `Point` with unique non-negative `grid_coord` [N, 3] per batch element.
        orders: names from `ORDERS`.
        shuffle: randomly permute the orders (torch's global RNG), as PTv3 does while training, so
            blocks see a different curve each step.
    Returns:
        a copy of `point` with serialized_code / order / inverse [O, N] and serialized_depth.
    """
    from splatkit.geometry import curve_codes  # written alongside the kNN-geometry kernels

    bad = [o for o in orders if o not in ORDERS]
    if not orders or bad:
        raise ValueError(f"orders: expected a non-empty subset of {ORDERS}, got {list(orders)}")
    if point.grid_coord.numel():
        lo, hi = torch.stack(point.grid_coord.aminmax()).tolist()  # one host read, as before
        if lo < 0:
            # floor(NaN) cast to int64 is its minimum: non-finite coordinates land here
            raise ValueError(f"grid_coord: expected non-negative voxel coordinates, got a minimum of {lo}; "
                             "are the point coordinates finite?")
        depth = max(1, (hi + 1).bit_length())
    else:
        depth = 1
    # One depth for the whole batch: a cloud's Hilbert order depends on it (its Z order does not),
    # so a cloud orders as it would alone when every cloud spans the same number of bits, as clouds
    # normalised to [-1, 1] on their longest axis do unless 2 / grid_size lies next to a power of 2.
    batch_bits = max(1, point.num_batches).bit_length()
    if depth > 16 or 3 * depth + batch_bits > 63:
        raise ValueError(f"grid_coord: needs {depth} bits per axis (max 16): the cloud spans up to {hi + 1} voxels "
                         "along an axis; use a coarser grid_size")
    code = torch.stack([curve_codes(point.grid_coord.long(), o, depth=depth, batch=point.batch)
                        for o in orders])
    order = torch.argsort(code, dim=1, stable=True)
    inverse = invert_permutation(order)
    if shuffle:
        perm = torch.randperm(len(orders)).to(code.device)
        code, order, inverse = code[perm], order[perm], inverse[perm]
    return dataclasses.replace(point, serialized_code=code, serialized_order=order,
                               serialized_inverse=inverse, serialized_depth=depth)
