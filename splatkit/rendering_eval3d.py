"""gsplat 1.5.3's 3D-evaluated compositing (``rasterize_to_pixels_eval3d``, ``with_eval3d=True``):
each Gaussian's response on a pixel is its maximum along the pixel's camera ray, so the image is
exact for any camera model the rays come from (kernels/composite_eval3d.py, kernels/rays.py).
Differentiable to means, quats, scales, colours, opacities and backgrounds. The compositing and
its backward are registered custom ops (``splatkit::eval3d``), as the 2D path's.
"""

from __future__ import annotations

import math
from typing import Any, Literal, Optional

import torch
import warp as wp
from torch import Tensor

from splatkit import _checks, _ops
from splatkit._warp import dummy, launch, launch_scope, launch_split, load_module, run_pieces, split_range
from splatkit.cameras import RollingShutterType
from splatkit.compositing import _check_ranges, _masked, check_tile_grid
from splatkit.projection import quat_to_rotmat
from splatkit.kernels import composite_eval3d as K
from splatkit.kernels import rays as R
from splatkit.projection_ut import (_RADIAL, UnscentedTransformParameters, _ut_settings, check_shutter_axis,
                                   check_ut_options, ftheta_table, shutter_code)


def camera_rays(
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    camera_model: Literal["pinhole", "fisheye", "ftheta"] = "pinhole",
    radial_coeffs: Optional[Tensor] = None,
    tangential_coeffs: Optional[Tensor] = None,
    thin_prism_coeffs: Optional[Tensor] = None,
    rolling_shutter: RollingShutterType = RollingShutterType.GLOBAL,
    viewmats_rs: Optional[Tensor] = None,
    ftheta_coeffs: Any = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """World rays through the pixel centres (j + 0.5, i + 0.5), as gsplat's camera models cast them.

    Args:
        viewmats: [..., C, 4, 4] world-to-camera (OpenCV). Ks: [..., C, 3, 3] intrinsics (pixels).
        width, height: image size (pixels). camera_model: "pinhole" (OpenCV, with the optional
            radial [..., C, 6], tangential [..., C, 2] and thin-prism [..., C, 4] distortion) or
            "fisheye" (OpenCV fisheye, radial [..., C, 4]) or "ftheta" (``ftheta_coeffs``, see
            ``fully_fused_projection_with_ut``). rolling_shutter, viewmats_rs: a
            rolling shutter whose frame starts at ``viewmats`` and ends at ``viewmats_rs``
            [..., C, 4, 4]: each pixel's ray leaves at the pose (translation linear, rotation
            slerped) of its row's or column's read-out time.

    Returns:
        origins [..., C, H, W, 3] (the camera centres), unit directions [..., C, H, W, 3] and
        valid [..., C, H, W] (bool: False where the lens model has no ray for the pixel). Not
        differentiable.
    """
    width, height = _checks.image_size(width, height)
    check_shutter_axis(rolling_shutter, width, height)
    _checks.tensor("viewmats", viewmats, (..., None, 4, 4))
    lead, C = tuple(viewmats.shape[:-3]), viewmats.shape[-3]
    _checks.tensor("Ks", Ks, lead + (C, 3, 3))
    camera = check_ut_options(camera_model, lead, C, radial_coeffs, tangential_coeffs, thin_prism_coeffs, ftheta_coeffs,
                              rolling_shutter, viewmats_rs)
    _checks.same_device(viewmats=viewmats, Ks=Ks, radial_coeffs=radial_coeffs, tangential_coeffs=tangential_coeffs,
                        thin_prism_coeffs=thin_prism_coeffs, viewmats_rs=viewmats_rs)
    return rays(viewmats, Ks, width, height, camera_model, camera, radial_coeffs, tangential_coeffs, thin_prism_coeffs,
                rolling_shutter, viewmats_rs, ftheta_coeffs)


def rays(viewmats: Tensor, Ks: Tensor, width: int, height: int, camera_model: str, camera: int,
         radial_coeffs: Optional[Tensor], tangential_coeffs: Optional[Tensor], thin_prism_coeffs: Optional[Tensor],
         rolling_shutter: Any, viewmats_rs: Optional[Tensor], ftheta_coeffs: Any) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`camera_rays` of validated inputs (``camera``: the camera model's kernel code), no
    host reads: rasterization's entry point."""
    lead, C = tuple(viewmats.shape[:-3]), viewmats.shape[-3]
    I = math.prod(lead) * C

    def flat(t: Optional[Tensor], n: int) -> Optional[Tensor]:
        return None if t is None else t.detach().reshape(I, n).contiguous()

    origins, dirs, valid = _rays_op(
        viewmats.detach().reshape(I, 4, 4).contiguous(),
        None if viewmats_rs is None else viewmats_rs.detach().reshape(I, 4, 4).contiguous(),
        Ks.detach().reshape(I, 3, 3).contiguous(), flat(radial_coeffs, _RADIAL.get(camera_model, 0)),
        flat(tangential_coeffs, 2), flat(thin_prism_coeffs, 4),
        None if ftheta_coeffs is None else ftheta_table(ftheta_coeffs, viewmats.device), int(width), int(height),
        int(camera), shutter_code(rolling_shutter))
    shape = lead + (C, height, width)
    return origins.reshape(*shape, 3), dirs.reshape(*shape, 3), valid.reshape(shape).bool()


def _rays_impl(viewmats: Tensor, viewmats_rs: Optional[Tensor], Ks: Tensor, radial: Optional[Tensor],
               tangential: Optional[Tensor], prism: Optional[Tensor], ftheta: Optional[Tensor], width: int, height: int,
               camera: int, rs_type: int) -> tuple[Tensor, Tensor, Tensor]:
    """origins, directions [I*H*W, 3] and int32 validity [I*H*W] of validated flat inputs."""
    n = viewmats.shape[0] * height * width
    origins = viewmats.new_empty(n, 3)
    dirs = viewmats.new_empty(n, 3)
    valid = viewmats.new_empty(n, dtype=torch.int32)
    with launch_scope(viewmats) as dev:
        launch_split(R.camera_rays, n,
                     [viewmats, viewmats_rs if viewmats_rs is not None else dummy(wp.mat44, dev), rs_type, Ks,
                      radial if radial is not None else dummy(float, dev, 2),
                      tangential if tangential is not None else dummy(wp.vec2, dev),
                      prism if prism is not None else dummy(wp.vec4, dev),
                      ftheta if ftheta is not None else dummy(float, dev), width, height, camera,
                      int(radial is not None), int(tangential is not None), int(prism is not None)],
                     [origins, dirs, valid], dev)
    return origins, dirs, valid


def _rays_fake(viewmats, viewmats_rs, Ks, radial, tangential, prism, ftheta, width, height, camera, rs_type):
    n = viewmats.shape[0] * height * width
    return viewmats.new_empty(n, 3), viewmats.new_empty(n, 3), viewmats.new_empty(n, dtype=torch.int32)


_rays_op = _ops.define_plain("splatkit::camera_rays", _rays_impl, _rays_fake)


# Scales below this (in magnitude) are taken as this: a flat Gaussian (scale 0, as surfels have)
# then gets its limit response on the ray, the disc's, instead of inf / inf. The squares of the
# whitened offsets stay finite for offsets up to 1e7 world units.
MIN_SCALE = 1e-12


def _iscl_rot(quats: Tensor, scales: Tensor) -> Tensor:
    """M = diag(1 / scale) R^T [..., 3, 3] of wxyz quats (normalised here) and scales (those
    below ``MIN_SCALE`` in magnitude taken as MIN_SCALE)."""
    scales = torch.where(scales.abs() < MIN_SCALE, torch.full_like(scales, MIN_SCALE), scales)
    rot = quat_to_rotmat(torch.nn.functional.normalize(quats, dim=-1))
    return rot.transpose(-1, -2) / scales[..., :, None]


def _eval3d_impl(
    means: Tensor, iscl: Tensor, opacities: Tensor, colors: Tensor, backgrounds: Optional[Tensor], ray_o: Tensor,
    ray_d: Tensor, ray_ok: Tensor, tile_offsets: Tensor, flatten_ids: Tensor, width: int, height: int,
    tile_size: int, C: int, N: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """render [I, H, W, D], alphas [I, H, W, 1] and the last contributors [I, H, W] (int32) of flat
    inputs: means [B*N, 3], iscl [B*N, 3, 3], opacities [B*C*N], colours [B*C*N, D], backgrounds
    [I, D] or None, rays [I*H*W, 3] and their int32 validity."""
    I = tile_offsets.shape[0]
    D = colors.shape[-1]
    dev_t = means.device
    render = torch.empty(I * height * width, D, device=dev_t)
    alphas = torch.empty(I * height * width, device=dev_t)
    last_ids = torch.empty(I * height * width, dtype=torch.int32, device=dev_t)
    with launch_scope(means) as dev:
        args = _args(dev, means, iscl, opacities, colors, backgrounds, ray_o, ray_d, ray_ok, tile_offsets,
                     flatten_ids, width, height, tile_size, C, N)
        launch_split(K.eval3d_fwd, I * height * width, args, [render, alphas, last_ids], dev)
    return (render.reshape(I, height, width, D), alphas.reshape(I, height, width, 1),
            last_ids.reshape(I, height, width))


def _eval3d_fake(means, iscl, opacities, colors, backgrounds, ray_o, ray_d, ray_ok, tile_offsets, flatten_ids, width,
                 height, tile_size, C, N):
    I, D = tile_offsets.shape[0], colors.shape[-1]
    f = means.new_empty
    return f((I, height, width, D)), f((I, height, width, 1)), f((I, height, width), dtype=torch.int32)


def _eval3d_bwd_impl(
    means: Tensor, iscl: Tensor, opacities: Tensor, colors: Tensor, backgrounds: Optional[Tensor], ray_o: Tensor,
    ray_d: Tensor, ray_ok: Tensor, tile_offsets: Tensor, flatten_ids: Tensor, alphas: Tensor, last_ids: Tensor,
    v_render: Tensor, v_alphas: Tensor, width: int, height: int, tile_size: int, C: int, N: int,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Gradients of means, iscl, opacities and colours (the compositing's inputs, same shapes)."""
    I = tile_offsets.shape[0]
    buf = torch.empty(I * height * width * colors.shape[-1], device=means.device)
    with launch_scope(means) as dev:
        args = _args(dev, means, iscl, opacities, colors, backgrounds, ray_o, ray_d, ray_ok, tile_offsets,
                     flatten_ids, width, height, tile_size, C, N)
        pieces = split_range(I * height * width, dev)
        # CPU atomics are plain read-modify-writes: each piece (thread) gets its own buffers
        grads = [[torch.zeros_like(means), torch.zeros_like(iscl), torch.zeros_like(opacities),
                  colors.new_zeros(colors.numel())] for _ in pieces]
        if dev.is_cpu and pieces:
            load_module(K.eval3d_bwd.module, dev)
        fixed = [alphas.reshape(-1), last_ids.reshape(-1), v_render.reshape(-1), v_alphas.reshape(-1), buf]

        def piece(p: int, offset: int, count: int) -> None:
            launch(K.eval3d_bwd, dim=count, inputs=args + [offset] + fixed, outputs=grads[p], device=dev)

        run_pieces(piece, pieces)
    total = grads[0] if grads else [torch.zeros_like(t) for t in (means, iscl, opacities, colors)]
    for extra in grads[1:]:  # fixed order: deterministic sums
        for a, b in zip(total, extra):
            a += b
    return total[0], total[1], total[2], total[3].reshape(colors.shape)


def _eval3d_bwd_fake(means, iscl, opacities, colors, backgrounds, ray_o, ray_d, ray_ok, tile_offsets, flatten_ids,
                     alphas, last_ids, v_render, v_alphas, width, height, tile_size, C, N):
    return (torch.empty_like(means), torch.empty_like(iscl), torch.empty_like(opacities), torch.empty_like(colors))


_eval3d_bwd_op = _ops.define_plain("splatkit::eval3d_backward", _eval3d_bwd_impl, _eval3d_bwd_fake)

def _eval3d_setup(ctx, inputs, output):
    ctx.sizes = tuple(inputs[10:15])
    ctx.set_materialize_grads(False)  # (no zero tensor for the int last_ids)
    ctx.save_for_backward(*inputs[:10], output[1], output[2])  # the tensor inputs, alphas, last_ids


def _eval3d_backward(ctx, v_render, v_alphas, v_last_ids):
    *saved, alphas, last_ids = ctx.saved_tensors
    backgrounds = saved[4]
    v_render = alphas.new_zeros(alphas.shape[:-1] + saved[3].shape[-1:]) if v_render is None else v_render.contiguous()
    v_alphas = torch.zeros_like(alphas) if v_alphas is None else v_alphas.contiguous()
    g_means, g_iscl, g_opac, g_colors = _eval3d_bwd_op(*saved, alphas, last_ids, v_render, v_alphas, *ctx.sizes)
    v_bg = None
    if backgrounds is not None and ctx.needs_input_grad[4]:
        v_bg = (v_render * (1.0 - alphas)).sum(dim=(1, 2))
    return (g_means, g_iscl, g_opac, g_colors, v_bg) + (None,) * 10


_eval3d_op = _ops.define("splatkit::eval3d", _eval3d_impl, _eval3d_fake, _eval3d_setup, _eval3d_backward)


def _args(dev, means, iscl, opacities, colors, backgrounds, ray_o, ray_d, ray_ok, tile_offsets, flatten_ids, width,
          height, tile_size, C, N) -> list:
    I, th, tw = tile_offsets.shape
    return [means, iscl, opacities, colors.reshape(-1), colors.shape[-1],
            backgrounds.reshape(-1) if backgrounds is not None else dummy(float, dev), int(backgrounds is not None),
            ray_o, ray_d, ray_ok, tile_offsets.reshape(-1),
            flatten_ids if flatten_ids.numel() else dummy(wp.int32, dev), flatten_ids.shape[0],
            width, height, tile_size, tw, th * tw, C, N]


def rasterize_to_pixels_eval3d(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    colors: Tensor,
    opacities: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    image_width: int,
    image_height: int,
    tile_size: int,
    isect_offsets: Tensor,
    flatten_ids: Tensor,
    backgrounds: Optional[Tensor] = None,
    masks: Optional[Tensor] = None,
    camera_model: Literal["pinhole", "ortho", "fisheye", "ftheta"] = "pinhole",
    ut_params: Any = UnscentedTransformParameters(),
    radial_coeffs: Optional[Tensor] = None,
    tangential_coeffs: Optional[Tensor] = None,
    thin_prism_coeffs: Optional[Tensor] = None,
    ftheta_coeffs: Any = None,
    rolling_shutter: RollingShutterType = RollingShutterType.GLOBAL,
    viewmats_rs: Optional[Tensor] = None,
) -> tuple[Tensor, Tensor]:
    """Rasterizes Gaussians evaluated in 3D along each pixel's camera ray (gsplat 1.5.3 semantics).

    Args:
        means: [..., N, 3], quats: [..., N, 4] (wxyz), scales: [..., N, 3] (world units).
        colors: [..., C, N, D] features per camera (D >= 1). opacities: [..., C, N].
        viewmats: [..., C, 4, 4] world-to-camera, Ks: [..., C, 3, 3]. image_width, image_height,
            tile_size: pixels. isect_offsets: int32 [..., C, th, tw] and flatten_ids: int32
            [n_isects], entries indexing the dense [..., C, N] (from any projection and
            ``isect_tiles`` / ``isect_offset_encode``). backgrounds: [..., C, D] or None. masks:
            bool [..., C, th, tw] or None (tiles where False render the background, alpha 0).
        camera_model, radial_coeffs, tangential_coeffs, thin_prism_coeffs: the rays' lens model
            ("pinhole", "fisheye" or "ftheta" with ``ftheta_coeffs``, see :func:`camera_rays`).
            rolling_shutter, viewmats_rs: the rays' rolling shutter (see :func:`camera_rays`).
            ut_params: accepted, unused (the rays need none of it, as in gsplat).

    Returns:
        (render_colors [..., C, H, W, D], render_alphas [..., C, H, W, 1]).
    """
    _ut_settings(ut_params)
    image_width, image_height = _checks.image_size(image_width, image_height)
    tile_size = _checks.integer("tile_size", tile_size, 1, 32)
    _checks.tensor("means", means, (..., None, 3))
    lead, N = tuple(means.shape[:-2]), means.shape[-2]
    _checks.tensor("quats", quats, lead + (N, 4))
    _checks.tensor("scales", scales, lead + (N, 3))
    _checks.tensor("viewmats", viewmats, lead + (None, 4, 4))
    C = viewmats.shape[-3]
    _checks.tensor("Ks", Ks, lead + (C, 3, 3))
    _checks.tensor("colors", colors, lead + (C, N, None))
    _checks.tensor("opacities", opacities, lead + (C, N))
    D = colors.shape[-1]
    if D < 1:
        raise ValueError("colors: expected at least one channel, got D = 0")
    I = math.prod(lead) * C
    _checks.int32_extent("width, height", f"{I} images x {image_height} x {image_width} x {D} channels",
                         I * image_height * image_width * D)  # (before the rays are allocated)
    if backgrounds is not None:
        _checks.tensor("backgrounds", backgrounds, lead + (C, D))
    check_tile_grid(isect_offsets, flatten_ids, lead + (C,), tile_size, image_width, image_height)
    _checks.same_device(means=means, quats=quats, scales=scales, colors=colors, opacities=opacities,
                        viewmats=viewmats, Ks=Ks, isect_offsets=isect_offsets, flatten_ids=flatten_ids,
                        backgrounds=backgrounds, radial_coeffs=radial_coeffs, tangential_coeffs=tangential_coeffs,
                        thin_prism_coeffs=thin_prism_coeffs, viewmats_rs=viewmats_rs)
    B = math.prod(lead)
    _check_ranges(isect_offsets, flatten_ids, B * C * N)
    if masks is not None:
        _checks.tensor("masks", masks, tuple(isect_offsets.shape), dtype=torch.bool)
        isect_offsets, flatten_ids = _masked(isect_offsets, flatten_ids, masks)
    check_shutter_axis(rolling_shutter, image_width, image_height)
    camera = check_ut_options(camera_model, lead, C, radial_coeffs, tangential_coeffs, thin_prism_coeffs, ftheta_coeffs,
                              rolling_shutter, viewmats_rs)
    ray_o, ray_d, ok = rays(viewmats, Ks, image_width, image_height, camera_model, camera, radial_coeffs,
                            tangential_coeffs, thin_prism_coeffs, rolling_shutter, viewmats_rs, ftheta_coeffs)
    return eval3d_composite(means, quats, scales, colors, opacities, ray_o, ray_d, ok, isect_offsets, flatten_ids,
                            image_width, image_height, tile_size, backgrounds)


def eval3d_composite(means: Tensor, quats: Tensor, scales: Tensor, colors: Tensor, opacities: Tensor, ray_o: Tensor,
                     ray_d: Tensor, ray_ok: Tensor, isect_offsets: Tensor, flatten_ids: Tensor, width: int, height: int,
                     tile_size: int, backgrounds: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
    """The compositing of validated inputs (as :func:`rasterize_to_pixels_eval3d`'s, rays from
    :func:`camera_rays`): rasterization's entry point."""
    lead, N = tuple(means.shape[:-2]), means.shape[-2]
    C = colors.shape[-3]
    B, D = math.prod(lead), colors.shape[-1]
    I = B * C  # (the images' size is checked by the callers, before the rays are allocated)
    _checks.int32_extent("colors", f"{B * C * N} entries x {D} channels", B * C * N * D)
    th, tw = isect_offsets.shape[-2:]
    render, alphas, _ = _eval3d_op(
        means.reshape(B * N, 3).contiguous(), _iscl_rot(quats, scales).reshape(B * N, 3, 3).contiguous(),
        opacities.reshape(-1).contiguous(), colors.reshape(-1, D).contiguous(),
        None if backgrounds is None else backgrounds.reshape(I, D).contiguous(),
        ray_o.reshape(-1, 3).contiguous(), ray_d.reshape(-1, 3).contiguous(),
        ray_ok.reshape(-1).to(torch.int32).contiguous(), isect_offsets.reshape(I, th, tw).contiguous(), flatten_ids,
        int(width), int(height), int(tile_size), int(C), int(N))
    return render.reshape(*lead, C, height, width, D), alphas.reshape(*lead, C, height, width, 1)
