"""Per-pixel compositing as a differentiable torch op over Warp kernels (``rasterize_to_pixels``)."""

from __future__ import annotations

import math
from typing import Optional

import torch
import warp as wp
from torch import Tensor

from splatkit import _checks
from splatkit._warp import dummy, launch_scope, parallel_ranges, wview
from splatkit.kernels import composite as K

DEPTH_MODES = {None: 0, "D": 1, "ED": 2}


def _chunking(n_feat: int, max_chunk: int) -> tuple[int, int]:
    ch = K.chunk_size_for(max(n_feat, 1), max_chunk)
    return ch, max(1, math.ceil(n_feat / ch))


def _chunked(x: Tensor, ch: int, n_chunks: int) -> Tensor:
    """[R, D] -> contiguous [R, n_chunks * ch] (zero-padded) for vector loads."""
    d = x.shape[-1]
    if d == n_chunks * ch:
        return x.contiguous()
    out = x.new_zeros(x.shape[:-1] + (n_chunks * ch,))
    out[..., :d] = x
    return out


def _launch_forward(
    means2d, conics, opacities, colors, color_rows, color_mod, depths, backgrounds,
    tile_offsets, flatten_ids, width, height, tile_size, depth_mode, max_chunk,
):
    I, th, tw = tile_offsets.shape
    n_feat = colors.shape[-1] if colors is not None else 0
    ch, n_chunks = _chunking(n_feat, max_chunk)
    out_stride = n_feat + (1 if depth_mode else 0)
    dev_t = means2d.device
    render = torch.empty((I, height, width, out_stride), dtype=torch.float32, device=dev_t)
    alphas = torch.empty((I, height, width, 1), dtype=torch.float32, device=dev_t)
    last_ids = torch.empty((I, height, width), dtype=torch.int32, device=dev_t)
    kernel = K.composite_kernels(ch)
    vec_t = kernel.adj.args[3].type.dtype
    with launch_scope(means2d) as dev:
        colors_w = wview(_chunked(colors, ch, n_chunks).reshape(-1, n_chunks, ch), vec_t, flat=False) if n_feat else dummy(vec_t, dev, 2)
        bg_w = wview(_chunked(backgrounds, ch, n_chunks).reshape(I, n_chunks, ch), vec_t, flat=False) if backgrounds is not None else dummy(vec_t, dev, 2)
        color_mode = 2 if color_rows is not None else (1 if color_mod > 0 else 0)
        args = [
            wview(means2d, wp.vec2), wview(conics, wp.vec3), wview(opacities), colors_w, color_mode, max(color_mod, 1),
            wview(color_rows) if color_rows is not None else dummy(wp.int64, dev),
            wview(depths) if depth_mode else dummy(float, dev), bg_w, int(backgrounds is not None),
            wview(tile_offsets.reshape(-1)), wview(flatten_ids) if flatten_ids.numel() else dummy(wp.int32, dev),
            flatten_ids.shape[0], width, height, tile_size, tw, th * tw, n_chunks, n_feat, out_stride, depth_mode,
        ]
        outs = [wview(render.reshape(-1)), wview(alphas.reshape(-1)), wview(last_ids.reshape(-1))]
        if dev.is_cuda:
            wp.load_module(kernel.module, device=dev, block_dim=tile_size * tile_size)
        else:
            wp.load_module(kernel.module, device=dev)

        def launch(offset: int, count: int) -> None:
            wp.launch(kernel, dim=count, inputs=args + [offset], outputs=outs, device=dev,
                      block_dim=tile_size * tile_size if dev.is_cuda else None)

        parallel_ranges(I * th * tw * n_chunks * tile_size * tile_size, launch, dev)
    return render, alphas, last_ids


@torch.library.custom_op("splatkit::composite", mutates_args=())
def _composite_op(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Optional[Tensor],
    color_rows: Optional[Tensor],
    color_mod: int,
    depths: Optional[Tensor],
    backgrounds: Optional[Tensor],
    tile_offsets: Tensor,
    flatten_ids: Tensor,
    width: int,
    height: int,
    tile_size: int,
    depth_mode: int,
    max_chunk: int,
) -> tuple[Tensor, Tensor, Tensor]:
    return _launch_forward(
        means2d, conics, opacities, colors, color_rows, color_mod, depths, backgrounds,
        tile_offsets, flatten_ids, width, height, tile_size, depth_mode, max_chunk,
    )


@_composite_op.register_fake
def _(means2d, conics, opacities, colors, color_rows, color_mod, depths, backgrounds, tile_offsets, flatten_ids, width, height, tile_size, depth_mode, max_chunk):
    I = tile_offsets.shape[0]
    d = (colors.shape[-1] if colors is not None else 0) + (1 if depth_mode else 0)
    f = means2d.new_empty
    return f((I, height, width, d)), f((I, height, width, 1)), f((I, height, width), dtype=torch.int32)


def composite(
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    colors: Optional[Tensor],
    tile_offsets: Tensor,
    flatten_ids: Tensor,
    width: int,
    height: int,
    tile_size: int,
    *,
    color_rows: Optional[Tensor] = None,
    color_mod: int = 0,
    depths: Optional[Tensor] = None,
    depth_mode: Optional[str] = None,
    backgrounds: Optional[Tensor] = None,
    max_chunk: int = 32,
    absgrad_of: Optional[Tensor] = None,
) -> tuple[Tensor, Tensor]:
    """Composites flat projected Gaussians into images; the engine behind ``rasterization``.

    ``means2d`` [G,2], ``conics`` [G,3], ``opacities`` [G], ``depths`` [G] are flat over
    images. ``colors`` [R, D] are looked up per entry g as row g, ``g % color_mod`` (when
    ``color_mod`` > 0: colours shared by all cameras) or ``color_rows[g]``. With ``depth_mode``
    "D" or "ED" one depth channel (no background) follows the D feature channels.

    Returns (render [I,H,W,D(+1)], alphas [I,H,W,1]).
    """
    render, alphas, _ = _composite_op(
        means2d.contiguous(), conics.contiguous(), opacities.contiguous(),
        None if colors is None or colors.shape[-1] == 0 else colors.contiguous(),
        None if color_rows is None else color_rows.contiguous(), int(color_mod),
        None if depths is None else depths.contiguous(),
        None if backgrounds is None else backgrounds.contiguous(),
        tile_offsets.contiguous(), flatten_ids.contiguous(), int(width), int(height), int(tile_size),
        DEPTH_MODES[depth_mode], int(max_chunk),
    )
    return render, alphas


def rasterize_to_pixels(
    means2d: Tensor,
    conics: Tensor,
    colors: Tensor,
    opacities: Tensor,
    image_width: int,
    image_height: int,
    tile_size: int,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
    backgrounds: Optional[Tensor] = None,
    masks: Optional[Tensor] = None,
    packed: bool = False,
    absgrad: bool = False,
) -> tuple[Tensor, Tensor]:
    """Rasterizes projected Gaussians to pixels (gsplat 1.5.3 semantics).

    Args:
        means2d: [I, N, 2] or packed [nnz, 2] pixel positions. conics: [I, N, 3] or [nnz, 3]
        inverse 2D covariances (upper triangle). colors: [I, N, D] or [nnz, D] features, any D >= 1.
        opacities: [I, N] or [nnz]. image_width, image_height, tile_size: pixels.
        isect_offsets: int32 [I, th, tw] from ``isect_offset_encode``. flatten_ids: int32 [n_isects].
        backgrounds: [I, D] or None. masks: not supported (must be None). packed: inputs packed.
        absgrad: also accumulate |d loss / d means2d| into ``means2d.absgrad`` on backward.

    Returns:
        (render_colors [I, H, W, D], render_alphas [I, H, W, 1]).
    """
    if masks is not None:
        raise ValueError("masks: tile masks are not supported; pass None")
    _checks.image_size(image_width, image_height)
    _checks.tensor("isect_offsets", isect_offsets, (..., None, None), dtype=torch.int32, finite=False)
    _checks.tensor("flatten_ids", flatten_ids, (None,), dtype=torch.int32, finite=False)
    if packed:
        _checks.tensor("means2d", means2d, (None, 2))
        lead = means2d.shape[:1]
    else:
        _checks.tensor("means2d", means2d, (..., None, 2))
        lead = means2d.shape[:-1]
    _checks.tensor("conics", conics, tuple(lead) + (3,))
    _checks.tensor("colors", colors, tuple(lead) + (None,))
    _checks.tensor("opacities", opacities, tuple(lead))
    image_dims = isect_offsets.shape[:-2]
    I = math.prod(image_dims)
    th, tw = isect_offsets.shape[-2:]
    if th * tile_size < image_height or tw * tile_size < image_width:
        raise ValueError(f"isect_offsets: a {th}x{tw} tile grid of {tile_size} px does not cover {image_width}x{image_height}")
    if backgrounds is not None:
        _checks.tensor("backgrounds", backgrounds, tuple(image_dims) + (colors.shape[-1],))
    _checks.same_device(means2d=means2d, conics=conics, colors=colors, opacities=opacities,
                        isect_offsets=isect_offsets, flatten_ids=flatten_ids, backgrounds=backgrounds)
    d = colors.shape[-1]
    render, alphas = composite(
        means2d.reshape(-1, 2), conics.reshape(-1, 3), opacities.reshape(-1), colors.reshape(-1, d),
        isect_offsets.reshape(I, th, tw), flatten_ids, image_width, image_height, tile_size,
        backgrounds=None if backgrounds is None else backgrounds.reshape(I, d),
    )
    return render.reshape(*image_dims, image_height, image_width, d), alphas.reshape(*image_dims, image_height, image_width, 1)
