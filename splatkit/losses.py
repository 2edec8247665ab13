"""Image losses and metrics for 3DGS training: a fused SSIM over Warp kernels (the ``fused-ssim``
package's ``fused_ssim``, which gsplat's examples train with) and PSNR."""

from __future__ import annotations

from typing import Any, Literal

import torch
import warp as wp
from torch import Tensor

from splatkit import _checks, _ops
from splatkit._warp import dummy, launch, launch_scope, load_module, run_pieces, split_range
from splatkit.kernels import ssim as K

PADDINGS = ("same", "valid")
# Pixels of one launch group: Warp's byte offsets are int32 products (20-byte vec5 * 2**26 < 2**31),
# so larger batches are split by planes; this also bounds the temporary filter buffer.
_MAX_GROUP = 2**26
_MIN_PER_THREAD = 8192  # CPU pixels per thread (one pixel is ~60 multiply-adds)


def _groups(n_planes: int, hw: int) -> list[tuple[int, int]]:
    """(first pixel, pixel count) of the plane-aligned launch groups over ``n_planes`` planes."""
    per = max(1, _MAX_GROUP // hw)
    return [(p * hw, min(per, n_planes - p) * hw) for p in range(0, n_planes, per)]


def _run(kernel: Any, n: int, dev: Any, args: list) -> None:
    """Launches ``kernel(offset, *args)`` over ``n`` pixels, split over CPU threads."""
    run_pieces(lambda p, o, c: launch(kernel, dim=c, inputs=[o, *args], device=dev), split_range(n, dev, _MIN_PER_THREAD))


def _forward(img1: Tensor, img2: Tensor, valid: bool, train: bool) -> tuple[Tensor, Tensor]:
    """(SSIM map [B*C*H*W], partials [B*C*H*W, 3] or [0, 3]) of contiguous float32 images."""
    B, C, H, W = img1.shape
    n = img1.numel()
    x1, x2 = img1.reshape(-1), img2.reshape(-1)
    ssim_map = torch.empty(n, dtype=torch.float32, device=img1.device)
    partials = torch.empty((n, 3) if train else (0, 3), dtype=torch.float32, device=img1.device)
    with launch_scope(img1) as dev:
        if dev.is_cpu:  # before the threads start (CUDA launches load on first use)
            load_module(K.ssim_rows_kernel.module, dev)
        rows = torch.empty((min(n, _MAX_GROUP), 5), dtype=torch.float32, device=img1.device)
        for lo, m in _groups(B * C, H * W):
            s = slice(lo, lo + m)
            p = partials[s] if train else dummy(wp.vec3, dev)
            _run(K.ssim_rows_kernel, m, dev, [W, x1[s], x2[s], rows[:m]])
            _run(K.ssim_cols_kernel, m, dev, [W, H, K.C1, K.C2, int(valid), int(train), rows[:m], ssim_map[s], p])
    return ssim_map, partials


def _mean_of(ssim_map: Tensor, shape: tuple, valid: bool) -> Tensor:
    m = ssim_map.view(shape)
    r = K.RADIUS
    return (m[:, :, r:-r, r:-r] if valid else m).mean()


def _averaged(shape: tuple, valid: bool) -> int:
    """How many map pixels the mean takes."""
    B, C, H, W = shape
    r = 2 * K.RADIUS if valid else 0
    return B * C * (H - r) * (W - r)


def _ssim_impl(img1: Tensor, img2: Tensor, valid: bool, train: bool) -> tuple[Tensor, Tensor]:
    """(mean SSIM [], partials for the backward [B*C*H*W, 3], or [0, 3] when not ``train``)."""
    ssim_map, partials = _forward(img1, img2, valid, train)
    return _mean_of(ssim_map, tuple(img1.shape), valid), partials


def _ssim_fake(img1, img2, valid, train):
    return img1.new_empty(()), img1.new_empty((img1.numel(), 3) if train else (0, 3))


def _ssim_bwd_impl(img1: Tensor, img2: Tensor, partials: Tensor, grad_mean: Tensor, valid: bool) -> Tensor:
    """d loss / d img1 [B, C, H, W] from d loss / d (mean SSIM) ``grad_mean`` []."""
    B, C, H, W = img1.shape
    n = img1.numel()
    if partials.numel() == 0:  # train=False saved nothing: recompute (one more forward)
        partials = _forward(img1, img2, valid, True)[1]
    x1, x2 = img1.reshape(-1), img2.reshape(-1)
    scale = (grad_mean.reshape(1).to(torch.float32) / _averaged(tuple(img1.shape), valid)).contiguous()
    grad = torch.empty(n, dtype=torch.float32, device=img1.device)
    with launch_scope(img1) as dev:
        if dev.is_cpu:
            load_module(K.ssim_grad_rows_kernel.module, dev)
        rows = torch.empty((min(n, _MAX_GROUP), 3), dtype=torch.float32, device=img1.device)
        for lo, m in _groups(B * C, H * W):
            s = slice(lo, lo + m)
            _run(K.ssim_grad_rows_kernel, m, dev, [W, partials[s], rows[:m]])
            _run(K.ssim_grad_cols_kernel, m, dev, [W, H, rows[:m], x1[s], x2[s], scale, grad[s]])
    return grad.view(img1.shape)


def _ssim_bwd_fake(img1, img2, partials, grad_mean, valid):
    return torch.empty_like(img1)


_ssim_bwd_op = _ops.define_plain("splatkit::fused_ssim_backward", _ssim_bwd_impl, _ssim_bwd_fake)


def _ssim_setup(ctx, inputs, output):
    img1, img2, valid, _train = inputs
    ctx.valid = valid
    ctx.set_materialize_grads(False)  # the partials output never gets a gradient
    ctx.save_for_backward(img1, img2, output[1])


def _ssim_backward(ctx, grad_mean, _grad_partials):
    if grad_mean is None:
        return None, None, None, None
    img1, img2, partials = ctx.saved_tensors
    return _ssim_bwd_op(img1, img2, partials, grad_mean.contiguous(), ctx.valid), None, None, None


# A registered op (torch.compile traces it as one node, and opcheck applies) called through a
# plain autograd.Function in eager mode, as the rasterizer's ops are; the backward is its own
# opaque op for the same reason.
_ssim_op = _ops.define("splatkit::fused_ssim", _ssim_impl, _ssim_fake, _ssim_setup, _ssim_backward)


def _check_pair(img1: Any, img2: Any, ndim: int | None) -> None:
    """Both tensors, floating point, equal shapes (``ndim`` dimensions, or >= 1), one device, non-empty."""
    for name, t in (("img1", img1), ("img2", img2)):
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
        if ndim is not None and t.dim() != ndim:
            raise ValueError(f"{name}: expected shape [B, C, H, W], got {list(t.shape)}")
        if ndim is None and t.dim() < 1:
            raise ValueError(f"{name}: expected shape [B, ...], got a 0-d tensor")
        if not t.is_floating_point():
            raise ValueError(f"{name}: expected a floating-point dtype, got {t.dtype}")
    if img2.shape != img1.shape:
        raise ValueError(f"img2: expected the shape of img1 {list(img1.shape)}, got {list(img2.shape)}")
    _checks.same_device(img1=img1, img2=img2)
    if img1.numel() == 0:
        raise ValueError(f"img1: expected a non-empty batch, got shape {list(img1.shape)}")


def _check_finite(img1: Tensor, img2: Tensor) -> None:
    # one host read (under torch.compile, the one graph break)
    if not bool(torch.isfinite(img1).all() & torch.isfinite(img2).all()):
        name = "img1" if not bool(torch.isfinite(img1).all()) else "img2"
        raise ValueError(f"{name}: contains NaN or infinite values")


def fused_ssim(img1: Tensor, img2: Tensor, padding: Literal["same", "valid"] = "same", train: bool = True) -> Tensor:
    """Mean SSIM of two image batches, with the ``fused-ssim`` package's definition and gradient.

    The local statistics come from an 11x11 Gaussian window (sigma 1.5, applied as two separable
    passes) with zero padding, as in the classic pytorch-ssim with ``padding=5``; C1 = 0.01**2,
    C2 = 0.03**2, so pixel values are taken on a [0, 1] scale. As in fused-ssim, local variances
    are clamped at 0 and SSIM values at [-1, 1] (float32 rounding only: neither can leave that
    range in exact arithmetic), a clamped value passing no gradient.

    Args:
        img1: [B, C, H, W] the rendered images; the gradient flows to this one.
        img2: [B, C, H, W] the targets. **img2 gets no gradient** (it is taken as a constant, as
            in fused-ssim), even where it requires grad.
        padding: "same" averages the SSIM map over every pixel; "valid" only over the pixels at
            least 5 from every edge (the map a convolution without padding gives), which needs
            H, W >= 11. gsplat's simple_trainer trains with "valid".
        train: True keeps three float32 maps of img1's size for the backward (only where img1
            requires grad and grad mode is on); False keeps nothing (evaluation): a backward
            through such a result still works, recomputing them (one more forward pass).

    Returns:
        The mean SSIM, a float32 scalar tensor on the inputs' device (1 for identical images).
        Any floating dtype is accepted; the kernels compute in float32 (as fused-ssim does) and
        the gradient reaches img1 in its own dtype.
    """
    if padding not in PADDINGS:
        raise ValueError(f"padding: expected one of {PADDINGS}, got {padding!r}")
    if not isinstance(train, bool):
        raise ValueError(f"train: expected a bool, got {train!r}")
    _check_pair(img1, img2, 4)
    valid = padding == "valid"
    H, W = img1.shape[-2:]
    if valid and (H < 2 * K.RADIUS + 1 or W < 2 * K.RADIUS + 1):
        raise ValueError(f"img1: padding='valid' needs H and W >= 11, got H={H}, W={W}")
    if H * W > _MAX_GROUP:
        raise ValueError(f"img1: images of at most {_MAX_GROUP} pixels are supported, got H={H}, W={W}")
    _check_finite(img1, img2)
    img1 = img1.to(torch.float32).contiguous()
    img2 = img2.detach().to(torch.float32).contiguous()
    # nothing to save where no gradient is wanted (evaluation under no_grad, a constant img1)
    train = train and torch.is_grad_enabled() and img1.requires_grad
    return _ssim_op(img1, img2, valid, train)[0]


def psnr(img1: Tensor, img2: Tensor, max_val: float = 1.0) -> Tensor:
    """Peak signal-to-noise ratio of each image: 10 log10(max_val**2 / MSE), in dB.

    Args:
        img1, img2: [B, ...] image batches of one shape (any layout: [B, C, H, W] or the
            rasterizer's [B, H, W, C]); the MSE of image b is over all of its elements.
        max_val: the largest pixel value (1.0 for images in [0, 1]).

    Returns:
        [B] PSNR per image (+inf where the images are equal), in the inputs' dtype;
        ``psnr(...).mean()`` is the per-image average that 3DGS papers report. Differentiable
        by torch's autograd (plain torch).
    """
    _check_pair(img1, img2, None)
    max_val = _checks.number("max_val", max_val)
    if not max_val > 0:
        raise ValueError(f"max_val: expected a number > 0, got {max_val!r}")
    _check_finite(img1, img2)
    mse = (img1 - img2).square().reshape(img1.shape[0], -1).mean(dim=1)
    return 10.0 * torch.log10(max_val**2 / mse)


__all__ = ["fused_ssim", "psnr"]
