"""Per-pixel Gaussian indices and compositing over them in plain torch (gsplat 1.5.3's
``rasterize_to_indices_in_range`` and ``accumulate``): a playground for new compositing ideas,
differentiated by torch's autograd."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

from splatkit import _checks
from splatkit._warp import launch, launch_scope, run_pieces, split_range
from splatkit.compositing import _check_ranges, check_tile_grid
from splatkit.kernels import indices as K


@torch.no_grad()
def rasterize_to_indices_in_range(
    range_start: int,
    range_end: int,
    transmittances: Tensor,
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    image_width: int,
    image_height: int,
    tile_size: int,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """The (Gaussian, pixel, image) pairs that compositing blends, from near to far.

    Each tile's sorted intersections are taken in batches of ``tile_size**2`` (gsplat's CUDA
    block), and only batches ``[range_start, range_end)`` are walked, starting from the given
    transmittances; a pixel stops where its transmittance would reach 1e-4, as in
    ``rasterize_to_pixels``. ``range_end`` may be any large number (1e10: everything).

    Args:
        transmittances: [..., H, W] transmittance before the range (ones for the first).
        means2d: [..., N, 2], conics: [..., N, 3], opacities: [..., N] (unpacked).
        image_width, image_height, tile_size: pixels. isect_offsets: int32 [..., th, tw] and
        flatten_ids: int32 [n_isects] from ``isect_offset_encode`` / ``isect_tiles``.

    Returns:
        gaussian_ids [M] (within the image's N), pixel_ids [M] (row-major in the image) and
        image_ids [M] (flat over the leading dims), int64, ordered by image, pixel, then depth.
    """
    image_width, image_height = _checks.image_size(image_width, image_height)
    tile_size = _checks.integer("tile_size", tile_size)
    range_start = _checks.integer("range_start", int(range_start) if isinstance(range_start, float) else range_start, 0)
    range_end = _checks.integer("range_end", int(min(range_end, 2**62)) if isinstance(range_end, float) else range_end, 0)
    _checks.tensor("means2d", means2d, (..., None, 2))
    lead = tuple(means2d.shape[:-1])
    image_dims = lead[:-1]
    _checks.tensor("conics", conics, lead + (3,))
    _checks.tensor("opacities", opacities, lead)
    _checks.tensor("transmittances", transmittances, image_dims + (image_height, image_width))
    th, tw = check_tile_grid(isect_offsets, flatten_ids, image_dims, tile_size, image_width, image_height)
    _checks.same_device(transmittances=transmittances, means2d=means2d, conics=conics, opacities=opacities,
                        isect_offsets=isect_offsets, flatten_ids=flatten_ids)
    _check_ranges(isect_offsets, flatten_ids, math.prod(lead))
    I, N = math.prod(image_dims), lead[-1]
    args = [image_width, image_height, tile_size, tw, th, means2d.contiguous(), conics.contiguous(),
            opacities.contiguous(), isect_offsets.contiguous(), flatten_ids.contiguous(), transmittances.contiguous()]
    return walk_in_range(K.indices_in_range_kernel, range_start, range_end, N, args, I * image_height * image_width,
                         flatten_ids.numel(), tile_size, image_height * image_width, means2d)


def walk_in_range(kernel: Any, range_start: int, range_end: int, n_gauss: int, args: list, n_pix: int,
                  n_isects: int, tile_size: int, hw: int, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The two passes of an indices-in-range ``kernel`` (3DGS's or 2DGS's) over ``n_pix`` pixels:
    count each pixel's pairs, then write them into the pixel's slots of the output.

    ``args`` are the kernel's arguments from ``width`` to ``transmittances``. Returns
    (gaussian_ids, pixel_ids within the image, image_ids), int64, on ``like``'s device."""
    batch = tile_size * tile_size
    # (batches past the last intersection are empty: clamping keeps the kernel's int32 products in range)
    most = n_isects // batch + 1
    range_start, range_end = min(range_start, most), min(range_end, most)
    dev_t = like.device
    empty = torch.empty(0, dtype=torch.int64, device=dev_t)
    if n_pix == 0 or n_isects == 0 or range_end <= range_start:
        return empty, empty.clone(), empty.clone()
    counts = torch.zeros(n_pix, dtype=torch.int32, device=dev_t)
    head = [range_start, range_end, batch, n_gauss, n_isects]
    with launch_scope(like) as dev:
        def walk(starts, write, gids, pids):
            run_pieces(lambda p, o, n: launch(kernel, dim=n, inputs=[o, *head, *args, starts, write],
                                              outputs=[counts, gids, pids], device=dev),
                       split_range(n_pix, dev, 1024))

        walk(empty, 0, empty, empty)
        ends = torch.cumsum(counts, 0, dtype=torch.int64)
        total = int(ends[-1])
        gaussian_ids = torch.empty(total, dtype=torch.int64, device=dev_t)
        flat_pixels = torch.empty(total, dtype=torch.int64, device=dev_t)
        if total:
            walk(ends - counts, 1, gaussian_ids, flat_pixels)
    return gaussian_ids, flat_pixels % hw, flat_pixels // hw


def check_pairs(gaussian_ids: Tensor, pixel_ids: Tensor, image_ids: Tensor) -> None:
    """The (Gaussian, pixel, image) ids of the accumulate functions: int64 [M] each."""
    _checks.tensor("gaussian_ids", gaussian_ids, (None,), dtype=torch.int64, finite=False)
    m = gaussian_ids.shape[0]
    _checks.tensor("pixel_ids", pixel_ids, (m,), dtype=torch.int64, finite=False)
    _checks.tensor("image_ids", image_ids, (m,), dtype=torch.int64, finite=False)


def pair_weights(alpha: Tensor, ray: Tensor) -> Tensor:
    """Blending weights [M] of pairs grouped by pixel (``ray`` [M], each pixel's pairs contiguous
    and near to far): alpha times the exclusive product of (1 - alpha) over the pixel's earlier
    pairs. The running sum of log(1 - alpha) over all pixels grows large: float64 keeps each
    pixel's differences exact."""
    log_t = torch.log1p(-alpha.double())
    inclusive = torch.cumsum(log_t, 0)
    first = torch.ones_like(ray, dtype=torch.bool)
    first[1:] = ray[1:] != ray[:-1]
    seg_start = torch.cummax(torch.where(first, torch.arange(ray.shape[0], device=ray.device), 0), 0).values
    before = inclusive - log_t - (inclusive[seg_start] - log_t[seg_start])
    return alpha * torch.exp(before).to(alpha.dtype)


def accumulate(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Tensor,
    gaussian_ids: Tensor,
    pixel_ids: Tensor,
    image_ids: Tensor,
    image_width: int,
    image_height: int,
) -> tuple[Tensor, Tensor]:
    """Alpha compositing over given (Gaussian, pixel, image) pairs in plain torch (gsplat's
    ``accumulate``, without its nerfacc dependency); differentiable by autograd.

    The pairs of one pixel must be contiguous and ordered near to far, as
    :func:`rasterize_to_indices_in_range` returns them.

    Args:
        means2d: [..., N, 2], conics: [..., N, 3], opacities: [..., N], colors: [..., N, D].
        gaussian_ids, pixel_ids, image_ids: int64 [M].

    Returns:
        renders [..., H, W, D] and alphas [..., H, W, 1].
    """
    image_width, image_height = _checks.image_size(image_width, image_height)
    _checks.tensor("means2d", means2d, (..., None, 2), dtype=None)
    lead = tuple(means2d.shape[:-1])
    image_dims, N = lead[:-1], lead[-1]
    _checks.tensor("conics", conics, lead + (3,), dtype=None)
    _checks.tensor("opacities", opacities, lead, dtype=None)
    _checks.tensor("colors", colors, lead + (None,), dtype=None)
    check_pairs(gaussian_ids, pixel_ids, image_ids)
    I, D, hw = math.prod(image_dims), colors.shape[-1], image_height * image_width
    rows = image_ids * N + gaussian_ids
    px = torch.stack([pixel_ids % image_width, pixel_ids // image_width], -1).to(means2d.dtype) + 0.5
    delta = px - means2d.reshape(-1, 2)[rows]
    c = conics.reshape(-1, 3)[rows]
    sigma = 0.5 * (c[:, 0] * delta[:, 0] ** 2 + c[:, 2] * delta[:, 1] ** 2) + c[:, 1] * delta[:, 0] * delta[:, 1]
    alpha = torch.clamp_max(opacities.reshape(-1)[rows] * torch.exp(-sigma), 0.999)
    ray = image_ids * hw + pixel_ids
    weights = pair_weights(alpha, ray)
    renders = torch.zeros(I * hw, D, dtype=colors.dtype, device=colors.device)
    renders = renders.index_add(0, ray, weights[:, None] * colors.reshape(-1, D)[rows])
    alphas = torch.zeros(I * hw, dtype=weights.dtype, device=weights.device).index_add(0, ray, weights)
    return renders.reshape(*image_dims, image_height, image_width, D), alphas.reshape(*image_dims, image_height, image_width, 1)
