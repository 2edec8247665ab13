"""Tile binning: gsplat 1.5.3's ``isect_tiles`` and ``isect_offset_encode`` over Warp kernels."""

from __future__ import annotations

import math
from typing import Optional

import torch
import warp as wp
from torch import Tensor

from splatkit import _checks, _ops
from splatkit._host_read import check_finite
from splatkit._warp import device_of, dummy, launch_scope, launch_split, sort_pairs
from splatkit.kernels import tiles as K


def tile_bits(n_tiles: int) -> int:
    """Bits of the tile id in a sort key (gsplat: floor(log2(n)) + 1)."""
    return int(math.floor(math.log2(n_tiles))) + 1


def count_tiles(means2d: Tensor, radii: Tensor, tile_size: int, tile_width: int, tile_height: int) -> Tensor:
    """Tiles touched by each entry: int32 [M] for flat means2d [M,2] and radii [M,2]."""
    counts = torch.empty(means2d.shape[0], dtype=torch.int32, device=means2d.device)
    if counts.numel():
        with launch_scope(means2d) as dev:
            launch_split(K.tiles_per_gauss_kernel, counts.numel(),
                         [means2d, radii, tile_size, tile_width, tile_height], [counts], dev)
    return counts


# Intersections must fit int32 (flatten ids, offsets, the scan), twice over: the radix sort's
# key and value buffers hold 2 * n_isects entries, and Warp array shapes are int32.
INT32_LIMIT = 2**30


def tile_scan(counts: Tensor, n_tiles: int) -> tuple[Tensor, Optional[Tensor]]:
    """Inclusive int32 scan of tiles per entry (int32 halves the packed copy; flatten ids are int32
    too), and, where int32 could overflow, the exact int64 sum [1] (else None: the scan's last
    value is the intersection count). Pass the read count through :func:`check_total`."""
    exact = counts.sum(dtype=torch.int64).reshape(1) if counts.numel() * n_tiles >= INT32_LIMIT else None
    return torch.cumsum(counts, dim=0, dtype=torch.int32), exact


def check_total(total: int) -> int:
    """The read intersection count, checked against ``INT32_LIMIT``."""
    if total >= INT32_LIMIT:
        raise ValueError(f"means2d/radii: {total} tile intersections; at most {INT32_LIMIT - 1} are supported")
    return total


def fill_and_sort(
    means2d: Tensor,
    radii: Tensor,
    depths: Tensor,
    cum_counts: Tensor,
    n_isects: int,
    n_images: int,
    n_per_image: int,
    image_ids: Optional[Tensor],
    tile_size: int,
    tile_width: int,
    tile_height: int,
    sort: bool = True,
) -> tuple[Tensor, Tensor]:
    """Writes the keys and flat ids of every intersection, then radix-sorts them by key."""
    if cum_counts.dtype != torch.int32:  # the kernel reads int32 (see tile_scan)
        raise TypeError(f"cum_counts: expected int32, got {cum_counts.dtype}")
    n_tiles = tile_width * tile_height
    tbits = tile_bits(n_tiles)
    ibits = tile_bits(max(n_images, 1))
    if tbits + ibits > 32:
        raise ValueError(f"tile_size: {n_images} images of {n_tiles} tiles need {tbits + ibits} key bits (max 32)")
    keys, vals = _fill_sort_op(means2d, radii, depths, cum_counts, n_isects, image_ids, max(n_per_image, 1),
                               tile_size, tile_width, tile_height, tbits, 32 + tbits + ibits if sort else 0)
    return keys[:n_isects], vals[:n_isects]  # the second halves are the sort's scratch


def _fill_sort_impl(means2d: Tensor, radii: Tensor, depths: Tensor, cum_counts: Tensor, n_isects: int,
                    image_ids: Optional[Tensor], n_per_image: int, tile_size: int, tile_width: int, tile_height: int,
                    tbits: int, sort_bits: int) -> tuple[Tensor, Tensor]:
    keys, vals = _fill_sort_buffers(n_isects, means2d)
    if n_isects:
        with launch_scope(means2d) as dev:
            # (each entry writes its own range of the scan)
            launch_split(K.isect_fill_kernel, means2d.shape[0],
                         [means2d, radii, depths.view(torch.int32), cum_counts,
                          image_ids if image_ids is not None else dummy(wp.int64, dev),
                          int(image_ids is not None), n_per_image, tile_size, tile_width, tile_height, tbits],
                         [keys, vals], dev)
            if sort_bits:
                sort_pairs(keys, vals, n_isects, sort_bits)
    return keys, vals


def _fill_sort_buffers(n_isects: int, like: Tensor) -> tuple[Tensor, Tensor]:
    # radix_sort_pairs needs room for 2 * count.
    return (like.new_empty(2 * n_isects, dtype=torch.int64), like.new_empty(2 * n_isects, dtype=torch.int32))


def _fill_sort_fake(means2d, radii, depths, cum_counts, n_isects, image_ids, n_per_image, tile_size, tile_width,
                    tile_height, tbits, sort_bits):
    return _fill_sort_buffers(n_isects, means2d)


_fill_sort_op = _ops.define_plain("splatkit::isect_fill_sort", _fill_sort_impl, _fill_sort_fake)


@torch.no_grad()
def isect_tiles(
    means2d: Tensor,
    radii: Tensor,
    depths: Tensor,
    tile_size: int,
    tile_width: int,
    tile_height: int,
    sort: bool = True,
    segmented: bool = False,
    packed: bool = False,
    n_images: Optional[int] = None,
    image_ids: Optional[Tensor] = None,
    gaussian_ids: Optional[Tensor] = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Maps projected Gaussians to the tiles their boxes touch (gsplat 1.5.3 semantics).

    Args:
        means2d: [I, N, 2] (unpacked) or [nnz, 2] (packed) pixel positions.
        radii: int32 [I, N, 2] or [nnz, 2] box half-sizes in pixels (0 = culled).
        depths: [I, N] or [nnz] camera z.
        tile_size, tile_width, tile_height: tile edge in pixels and the tile grid.
        sort: sort by key. segmented: accepted; one global sort is used.
        packed: inputs are packed; then n_images and image_ids [nnz] are required.

    Returns:
        tiles_per_gauss int32 [I, N] or [nnz]; isect_ids int64 [n_isects]
        (image | tile | depth bits); flatten_ids int32 [n_isects] into the flat entries.
    """
    tile_size = _checks.integer("tile_size", tile_size)
    tile_width = _checks.integer("tile_width", tile_width)
    tile_height = _checks.integer("tile_height", tile_height)
    if packed:
        _checks.tensor("means2d", means2d, (None, 2), finite=False)
        nnz = means2d.shape[0]
        _checks.tensor("radii", radii, (nnz, 2), dtype=torch.int32)
        _checks.tensor("depths", depths, (nnz,), finite=False)
        if n_images is None or image_ids is None:
            raise ValueError("n_images, image_ids: required when packed=True")
        _checks.tensor("image_ids", image_ids, (nnz,), dtype=torch.int64)
        I, n_per_image, lead = _checks.integer("n_images", n_images), nnz, (nnz,)
        if nnz and bool(((image_ids < 0) | (image_ids >= I)).any()):
            raise ValueError(f"image_ids: expected values in [0, n_images = {I})")
    else:
        _checks.tensor("means2d", means2d, (..., None, 2), finite=False)
        lead = means2d.shape[:-1]
        _checks.tensor("radii", radii, tuple(lead) + (2,), dtype=torch.int32)
        _checks.tensor("depths", depths, tuple(lead), finite=False)
        I, n_per_image = math.prod(lead[:-1]), lead[-1]
    _checks.same_device(means2d=means2d, radii=radii, depths=depths, image_ids=image_ids)
    counts, isect_ids, flatten_ids = intersect(means2d, radii, depths, tile_size, tile_width, tile_height, I,
                                               n_per_image, image_ids if packed else None, sort,
                                               {"means2d": means2d, "depths": depths})
    return counts.reshape(lead), isect_ids, flatten_ids


def intersect(means2d: Tensor, radii: Tensor, depths: Tensor, tile_size: int, tile_width: int, tile_height: int,
              n_images: int, n_per_image: int, image_ids: Optional[Tensor], sort: bool,
              finite: dict[str, Optional[Tensor]]) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`isect_tiles` on checked inputs (flat counts, isect_ids, flatten_ids), with one host
    read for the intersection count and the finiteness of the tensors in ``finite`` (a caller's
    inputs, named: see :func:`splatkit._host_read.check_finite`)."""
    m2 = means2d.reshape(-1, 2).contiguous()
    r2 = radii.reshape(-1, 2).contiguous()
    counts = count_tiles(m2, r2, tile_size, tile_width, tile_height)
    cum, exact = tile_scan(counts, tile_width * tile_height)
    n_isects = check_total(check_finite(finite, cum, exact)[0])
    isect_ids, flatten_ids = fill_and_sort(
        m2, r2, depths.reshape(-1).contiguous(), cum, n_isects, n_images, n_per_image,
        image_ids.contiguous() if image_ids is not None else None, tile_size, tile_width, tile_height, sort,
    )
    return counts, isect_ids, flatten_ids


@torch.no_grad()
def isect_offset_encode(isect_ids: Tensor, n_images: int, tile_width: int, tile_height: int) -> Tensor:
    """First sorted intersection of every (image, tile): int32 [I, tile_height, tile_width].

    Tile t of image i owns ``isect_ids[offsets[i, t] : next offset)`` (``n_isects`` after the last).
    """
    _checks.tensor("isect_ids", isect_ids, (None,), dtype=torch.int64)
    n_images = _checks.integer("n_images", n_images)
    tile_width = _checks.integer("tile_width", tile_width)
    tile_height = _checks.integer("tile_height", tile_height)
    return _offsets_op(isect_ids.contiguous(), n_images, tile_width, tile_height, False)[0]


def offsets_and_order(isect_ids: Tensor, n_images: int, tile_width: int, tile_height: int) -> tuple[Tensor, Tensor]:
    """:func:`isect_offset_encode` and the tiles (flat over images; int32 [I * n_tiles]) by
    decreasing intersection count, ties by index, from one launch and a radix sort: a launch
    order for the compositing kernels (see ``splatkit.compositing.composite``).

    A busy tile's pixels walk lists many times longer than the average. On CUDA, started last
    they trail the launch; on the CPU, whose launches are split into one contiguous range per
    thread, image-major order leaves the threads unevenly loaded (renders do not depend on the
    order)."""
    offsets, order = _offsets_op(isect_ids, n_images, tile_width, tile_height, True)
    return offsets, order[: offsets.numel()]  # the rest is the sort's scratch


def _offsets_impl(isect_ids: Tensor, n_images: int, tile_width: int, tile_height: int,
                  with_order: bool) -> tuple[Tensor, Tensor]:
    """Offsets, and with ``with_order`` the ranking (followed by the sort's scratch; else [0])."""
    offsets, order_tiles = _offsets_fake(isect_ids, n_images, tile_width, tile_height, with_order)
    n_tiles = tile_width * tile_height
    T, n = offsets.numel(), isect_ids.shape[0]
    if T:
        order_keys = torch.empty_like(order_tiles) if with_order else dummy(wp.int32, device_of(offsets))
        with launch_scope(isect_ids) as dev:
            launch_split(K.tile_offsets_kernel, T,
                         [isect_ids if n else dummy(wp.int64, dev), n, n_tiles, tile_bits(n_tiles), int(with_order)],
                         [offsets, order_keys, order_tiles if with_order else order_keys], dev, min_per_thread=1024)
            if with_order:
                sort_pairs(order_keys, order_tiles, T, max(n.bit_length(), 1))
    return offsets, order_tiles


def _offsets_fake(isect_ids, n_images, tile_width, tile_height, with_order):
    T = n_images * tile_width * tile_height
    return (isect_ids.new_empty((n_images, tile_height, tile_width), dtype=torch.int32),
            isect_ids.new_empty(2 * T if with_order else 0, dtype=torch.int32))


_offsets_op = _ops.define_plain("splatkit::isect_offset_encode", _offsets_impl, _offsets_fake)
