"""``rasterization()``: the drop-in for ``gsplat.rasterization`` (gsplat 1.5.3 semantics)."""

from __future__ import annotations

import contextlib
import math
from typing import Any, Optional

import torch
from torch import Tensor

from splatkit import _checks
from splatkit.cameras import RollingShutterType
from splatkit._host_read import host_stats, non_finite
from splatkit._warp import launch_scope
from splatkit import compositing
from splatkit.compositing import composite
from splatkit.projection import _TRIU, SparseRows, _projection_op, check_sparse_grad, packed_pairs, visibility
from splatkit.projection_ut import (FThetaCameraDistortionParameters, FThetaPolynomialType,  # noqa: F401 (gsplat.rendering has them)
                                   UnscentedTransformParameters, check_shutter_axis, check_ut_options, project_ut,
                                   shutter_code)
from splatkit.rendering_eval3d import eval3d_composite, rays
from splatkit.sh import MAX_DEGREE, spherical_harmonics
from splatkit.tiles import check_total, fill_and_sort, isect_offset_encode, offsets_and_order, tile_scan

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")


def _validate(means, quats, scales, opacities, colors, viewmats, Ks, sh_degree, covars,
              backgrounds, render_mode, rasterize_mode, tile_size, channel_chunk):
    """Returns (batch dims, C, N, feature channels); finiteness is checked later on the device,
    read back with the intersection count."""
    if isinstance(viewmats, torch.Tensor) and viewmats.dim() >= 3 and viewmats.shape[-3] == 0:
        raise ValueError(f"viewmats: expected at least one camera, got shape {list(viewmats.shape)}")
    lead, c, n = _checks.projection_inputs(means, covars, quats, scales, opacities, viewmats, Ks,
                                           covar_shape=(3, 3), finite=False)
    if render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode: expected one of {RENDER_MODES}, got {render_mode!r}")
    if rasterize_mode not in ("classic", "antialiased"):
        raise ValueError(f"rasterize_mode: expected 'classic' or 'antialiased', got {rasterize_mode!r}")
    nb = len(lead)
    if sh_degree is None:
        if not isinstance(colors, torch.Tensor) or colors.dim() not in (nb + 2, nb + 3):
            raise ValueError(f"colors: expected [..., N, D] or [..., C, N, D], got {_shape(colors)}")
        _checks.tensor("colors", colors, lead + ((n, None) if colors.dim() == nb + 2 else (c, n, None)), finite=False)
        if colors.shape[-1] < 1:
            raise ValueError("colors: expected at least one channel")
    else:
        if isinstance(sh_degree, bool) or not isinstance(sh_degree, int) or not 0 <= sh_degree <= MAX_DEGREE:
            raise ValueError(f"sh_degree: expected None or an integer in 0..{MAX_DEGREE}, got {sh_degree!r}")
        if not isinstance(colors, torch.Tensor) or colors.dim() not in (nb + 3, nb + 4):
            raise ValueError(f"colors: with sh_degree expected [..., N, K, 3] or [..., C, N, K, 3], got {_shape(colors)}")
        _checks.tensor("colors", colors, lead + ((n, None, 3) if colors.dim() == nb + 3 else (c, n, None, 3)),
                       finite=False)
        if colors.shape[-2] < (sh_degree + 1) ** 2:
            raise ValueError(f"colors: sh_degree {sh_degree} needs K >= {(sh_degree + 1) ** 2} coefficients, got {colors.shape[-2]}")
    n_feat = 0 if render_mode in ("D", "ED") else (3 if sh_degree is not None else colors.shape[-1])
    if backgrounds is not None:
        _checks.tensor("backgrounds", backgrounds, lead + (c, 3 if sh_degree is not None else colors.shape[-1]),
                       finite=False)
    _checks.same_device(means=means, quats=quats, scales=scales, covars=covars, opacities=opacities, colors=colors,
                        viewmats=viewmats, Ks=Ks, backgrounds=backgrounds)
    return lead, c, n, n_feat


def _shape(x: Any) -> str:
    return str(list(x.shape)) if isinstance(x, torch.Tensor) else type(x).__name__


def rasterization(
    means: Tensor,
    quats: Optional[Tensor],
    scales: Optional[Tensor],
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    radius_clip: float = 0.0,
    eps2d: float = 0.3,
    sh_degree: Optional[int] = None,
    packed: bool = True,
    tile_size: int = 16,
    backgrounds: Optional[Tensor] = None,
    render_mode: str = "RGB",
    sparse_grad: bool = False,
    absgrad: bool = False,
    rasterize_mode: str = "classic",
    channel_chunk: int = 32,
    distributed: bool = False,
    camera_model: str = "pinhole",
    segmented: bool = False,
    covars: Optional[Tensor] = None,
    with_ut: bool = False,
    with_eval3d: bool = False,
    radial_coeffs: Optional[Tensor] = None,
    tangential_coeffs: Optional[Tensor] = None,
    thin_prism_coeffs: Optional[Tensor] = None,
    ftheta_coeffs: Any = None,
    rolling_shutter: RollingShutterType = RollingShutterType.GLOBAL,
    viewmats_rs: Optional[Tensor] = None,
    *,
    _lanes: Optional[bool] = None,
    **unsupported: Any,
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Renders 3D Gaussians into C images of D-channel features, depth and alpha.

    Same arguments, defaults, returns and conventions as ``gsplat.rasterization`` (1.5.3). Runs
    on the device of the inputs: Warp's CPU device for CPU tensors, the same CUDA device and
    torch's current stream for CUDA tensors. Every tensor may carry the same leading batch dims
    ``...`` (gsplat's batched scenes): batch b's cameras see only batch b's Gaussians, and all
    batches go through each stage in one launch.

    Args:
        means: [..., N, 3] centres (world units). quats: [..., N, 4] wxyz rotations (normalised
            inside). scales: [..., N, 3] standard deviations (world units). opacities: [..., N]
            in [0, 1].
        colors: [..., N, D] or per camera [..., C, N, D] features, any D >= 1; with
            ``sh_degree``, SH coefficients [..., N, K, 3] or [..., C, N, K, 3].
        viewmats: [..., C, 4, 4] world-to-camera (OpenCV: x right, y down, z forward).
        Ks: [..., C, 3, 3] intrinsics in pixels. width, height: image size in pixels.
        near_plane, far_plane: camera-z range kept. radius_clip: drop Gaussians whose pixel radii
            are both <= this. eps2d: screen-space dilation (pixels^2).
        packed: project into a compact list of visible (camera, Gaussian) pairs (same images).
        tile_size: tile edge in pixels. backgrounds: [..., C, D] colour behind the Gaussians.
        render_mode: "RGB" (features), "D" (accumulated depth), "ED" (expected depth =
            D / alpha), "RGB+D", "RGB+ED" (features then one depth channel).
        sparse_grad: with packed=True (no batch dims), the gradients of means, quats and scales
        (or covars) come back as sparse COO tensors over the visible Gaussians. absgrad: also accumulate
            |d loss / d means2d| per entry into ``meta["means2d"].absgrad``.
        rasterize_mode: "classic" or "antialiased" (opacity times the compensation factor).
        channel_chunk: widest channel chunk composited per thread, up to 64 (performance only).
            With D >= 64 chunks are 64 wide whatever it says: one 64-channel pass beat two
            32-channel passes on both the H100 and the CPU (docs/benchmarks.md).
        camera_model: "pinhole", "ortho" (u = fx x + cx, v = fy y + cy in camera coordinates) or
            "fisheye" (equidistant: u = fx x theta / r + cx, theta the angle off the axis).
        covars: [..., N, 3, 3] covariances used instead of quats and scales.
        with_ut: project with gsplat's unscented transform (``fully_fused_projection_with_ut``:
            "pinhole" or "fisheye", OpenCV's models with lens distortion, which reduce to the
            pinhole and equidistant fisheye without it; needs quats and scales, packed=False and
            sparse_grad=False). The projection is not differentiable, as gsplat's: means, quats and
            scales get no gradient from it; colours, opacities (and SH directions) still do.
        radial_coeffs: [..., C, 6] (pinhole k1..k6) or [..., C, 4] (fisheye k1..k4),
            tangential_coeffs: [..., C, 2], thin_prism_coeffs: [..., C, 4] (pinhole only): OpenCV
            lens distortion, with ``with_ut=True`` only.
        with_eval3d: composite each Gaussian's maximum response along the pixel's camera ray
            (gsplat's ``rasterize_to_pixels_eval3d``; with ``with_ut`` gsplat's 3DGUT): "pinhole",
            "fisheye" or "ftheta", with the lens distortion above; packed=False, quats and scales; depth is
            composited as one more channel. Differentiable to means, quats, scales, colours and
            opacities through the compositing (means2d gets no gradient, so absgrad is refused).
        rolling_shutter, viewmats_rs: with ``with_ut`` (and so packed=False), a rolling shutter
            (``RollingShutterType``, gsplat's enum works) whose frame starts at ``viewmats`` and ends
            at ``viewmats_rs`` [..., C, 4, 4]; the UT projection and the eval3d rays use each
            point's read-out pose (see ``fully_fused_projection_with_ut``).
        ftheta_coeffs: with ``with_ut`` and camera_model="ftheta", gsplat's ftheta camera
            (:class:`~splatkit.projection_ut.FThetaCameraDistortionParameters`; gsplat's works).
        _lanes: not gsplat's: the compositing loop variant (see ``compositing.composite``); tests
            run CUDA's lane-batched loops on the CPU with it.

    Returns:
        render_colors [..., C, H, W, X] (X = D, 1 or D + 1 by mode), render_alphas
        [..., C, H, W, 1], and meta (radii, means2d, depths, conics, opacities ([..., C, N, *]
        unpacked, [nnz, *] packed), batch_ids, camera_ids, gaussian_ids (packed: the pairs in
        (batch, camera, Gaussian) order, ids within their batch), tiles_per_gauss, isect_ids,
        flatten_ids, isect_offsets [..., C, th, tw], tile_width, tile_height, width, height,
        tile_size, n_cameras, n_batches). With no batch dims, packed ``batch_ids`` (all zero) is
        a broadcast view of one zero, not nnz stored zeros: read it freely, ``.clone()`` it before
        writing to it.
    """
    if unsupported:
        raise ValueError(f"{next(iter(unsupported))}: not supported by splatkit.rasterization")
    if distributed:
        raise ValueError("distributed: not supported by splatkit.rasterization (pass False)")
    if ftheta_coeffs is not None and not with_ut:
        raise ValueError("ftheta_coeffs: the ftheta camera needs with_ut=True (and packed=False), as in gsplat")
    rs_type = shutter_code(rolling_shutter)
    if not with_ut:
        if rs_type != RollingShutterType.GLOBAL.value:
            raise ValueError("rolling_shutter: a rolling shutter needs with_ut=True (and packed=False), as in gsplat")
        if viewmats_rs is not None:
            raise ValueError("viewmats_rs: only for a rolling shutter, which needs with_ut=True (pass None)")
    for mode, on in (("with_ut", with_ut), ("with_eval3d", with_eval3d)):
        if not on:
            continue
        # gsplat's UT projection (dense, from quats and scales, not differentiable) and its
        # 3D-evaluated compositing (dense entries, differentiable to the 3D parameters)
        for name, flag in (("packed", packed), ("sparse_grad", sparse_grad)):
            if flag:
                raise ValueError(f"{mode}: not supported with {name}=True (pass {name}=False)")
        if covars is not None or quats is None or scales is None:
            raise ValueError(f"{mode}: needs quats and scales (covars cannot be used)")
    if with_eval3d:
        if camera_model not in ("pinhole", "fisheye", "ftheta"):
            raise ValueError(f"camera_model: with_eval3d supports 'pinhole', 'fisheye' and 'ftheta', got {camera_model!r}")
        if absgrad:
            raise ValueError("absgrad: the 3D-evaluated compositing gives means2d no gradient (pass False)")
    if not with_ut:
        for name, value in (("radial_coeffs", radial_coeffs), ("tangential_coeffs", tangential_coeffs),
                            ("thin_prism_coeffs", thin_prism_coeffs)):
            if value is not None:
                raise ValueError(f"{name}: lens distortion needs with_ut=True (pass None, or with_ut=True and "
                                 "packed=False)")
    camera = _checks.camera_model(camera_model) if not with_ut else None  # (with_ut: check_ut_options's below)
    width, height = _checks.image_size(width, height)
    check_shutter_axis(rolling_shutter, width, height)
    near_plane, far_plane, radius_clip, eps2d = _checks.planes(near_plane, far_plane, radius_clip, eps2d)
    tile_size = _checks.integer("tile_size", tile_size, 1, 32)
    channel_chunk = _checks.integer("channel_chunk", channel_chunk)
    lead, C, N, n_feat = _validate(means, quats, scales, opacities, colors, viewmats, Ks, sh_degree, covars,
                                   backgrounds, render_mode, rasterize_mode, tile_size, channel_chunk)
    n_out = n_feat + (1 if render_mode in ("D", "ED", "RGB+D", "RGB+ED") else 0)
    _checks.int32_extent("width, height", f"{math.prod(lead) * C} images x {height} x {width} x {n_out} channels",
                         math.prod(lead) * C * height * width * n_out)  # (before anything is allocated)
    if with_ut:
        camera = check_ut_options(camera_model, lead, C, radial_coeffs, tangential_coeffs, thin_prism_coeffs,
                                  ftheta_coeffs, rolling_shutter, viewmats_rs, finite=True)
        _checks.same_device(means=means, radial_coeffs=radial_coeffs, tangential_coeffs=tangential_coeffs,
                            thin_prism_coeffs=thin_prism_coeffs, viewmats_rs=viewmats_rs)
    check_sparse_grad(sparse_grad, packed, lead)
    B = math.prod(lead)
    # One stream scope for all the ops below (each op's own scope then costs nothing). Not under
    # torch.compile: dynamo cannot break a graph inside it (the ops open their own scopes anyway).
    with contextlib.nullcontext() if torch.compiler.is_compiling() else launch_scope(means):
        dev = means.device
        # sparse_grad: the projection's inputs give back sparse gradients (the other uses of means stay dense)
        rows = SparseRows() if sparse_grad else None
        p_means, p_covars, p_quats, p_scales = ((rows.wrap(t) for t in (means, covars, quats, scales)) if rows
                                                else (means, covars, quats, scales))
        covars6 = p_covars[..., _TRIU[0], _TRIU[1]].contiguous() if covars is not None else None

        tile_width = math.ceil(width / tile_size)
        tile_height = math.ceil(height / tile_size)
        args = (p_means.contiguous(), covars6,
                None if covars is not None else p_quats.contiguous(), None if covars is not None else p_scales.contiguous(),
                opacities.contiguous(), viewmats.contiguous(), Ks.contiguous(), int(width), int(height), float(eps2d),
                float(near_plane), float(far_plane), float(radius_clip), rasterize_mode == "antialiased")
        # the projection also counts the tiles each entry touches (one launch fewer than binning apart)
        if packed:  # two passes: only counts and scans are [..., C, N]
            counts, slot = visibility(*args, camera, int(tile_size), tile_width, tile_height)
            if rows:
                rows.set_visible(slot, N)
        elif with_ut:
            radii, means2d, depths, conics, comps, counts, visible = project_ut(
                means, quats, scales, opacities, viewmats, Ks, width, height, eps2d, near_plane, far_plane,
                radius_clip, rasterize_mode == "antialiased", camera, UnscentedTransformParameters(), radial_coeffs,
                tangential_coeffs, thin_prism_coeffs, int(tile_size), tile_width, tile_height, viewmats_rs, rs_type,
                ftheta_coeffs)
            counts, slot = counts.reshape(-1), None
        else:
            radii, means2d, depths, conics, comps, counts, visible = _projection_op(
                *args, int(tile_size), tile_width, tile_height, camera)
            counts, slot = counts.reshape(-1), None
        cum, exact = tile_scan(counts, tile_width * tile_height)

        # The one host read per call: intersection count, packed size and the finiteness flags.
        # (quats and scales are ignored where covars are given, as gsplat does)
        inputs = {"means": means, "covars": covars, "opacities": opacities, "colors": colors, "viewmats": viewmats,
                  "Ks": Ks, "backgrounds": backgrounds}
        if covars is None:
            inputs.update(quats=quats, scales=scales)
        # (the read stays in this frame: torch.compile breaks the graph here, and only here)
        total, nnz, *flags = host_stats(cum, exact, slot, inputs).tolist()
        bad = non_finite(inputs, flags)
        if bad:
            raise ValueError(f"{bad[0]}: contains NaN or infinite values")
        n_isects = check_total(total)

        meta: dict[str, Any] = {}
        if packed:
            (camera_ids, gaussian_ids, src, radii_e, means2d_e, depths_e, conics_e, _, opac_e, tiles_per_gauss,
             cum_e) = packed_pairs(*args, camera, slot, nnz, counts, cum)
            image_ids = camera_ids  # b * C + c
            if B > 1:
                batch_ids, camera_ids = image_ids // C, image_ids % C
                rows = batch_ids * N + gaussian_ids  # the Gaussians' rows in the flattened inputs
            else:
                batch_ids, rows = None, gaussian_ids
            meta.update(camera_ids=camera_ids, gaussian_ids=gaussian_ids)
            del counts, cum, slot  # (the backward keeps slot, the one thing of size [..., C, N])
        else:
            opac_e = opacities[..., None, :].expand(*lead, C, N)
            if comps.numel():
                opac_e = opac_e * comps
            radii_e, means2d_e, depths_e, conics_e = radii, means2d, depths, conics
            cum_e, image_ids = cum, None
            meta.update(batch_ids=None, camera_ids=None, gaussian_ids=None)
            tiles_per_gauss = counts.reshape(*lead, C, N)
        meta.update(radii=radii_e, means2d=means2d_e, depths=depths_e, conics=conics_e, opacities=opac_e)
        flat = (radii_e.reshape(-1, 2), means2d_e.reshape(-1, 2), depths_e.reshape(-1), conics_e.reshape(-1, 3))

        # Colours per flat entry: shared rows (no copy), per-camera rows, or SH evaluated per entry.
        color_rows, color_mod, feats = None, 0, None
        if n_feat:
            shared = colors.dim() == len(lead) + (2 if sh_degree is None else 3)  # not per camera
            if sh_degree is None:
                if shared:
                    feats = colors.reshape(B * N, colors.shape[-1])
                    if packed:
                        color_rows = rows
                    elif B == 1:
                        color_mod = N
                    else:  # dense entry (b, c, n) -> row b * N + n
                        color_rows = torch.arange(B * N, device=dev).view(B, 1, N).expand(B, C, N).reshape(-1)
                else:
                    feats = colors.reshape(B * C * N, colors.shape[-1])
                    color_rows = src.long() if packed else None
            else:
                campos = torch.inverse(viewmats.reshape(B * C, 4, 4))[:, :3, 3]
                if viewmats_rs is not None:  # a rolling shutter: the frame's mid-point, as gsplat's
                    campos = 0.5 * (campos + torch.inverse(viewmats_rs.reshape(B * C, 4, 4))[:, :3, 3])
                if packed:
                    dirs = means.reshape(B * N, 3)[rows] - campos[image_ids]
                    shs = colors.reshape(B * N, *colors.shape[-2:])[rows] if shared else \
                        colors.reshape(B * C * N, *colors.shape[-2:])[src.long()]
                    feats = spherical_harmonics(sh_degree, dirs, shs)
                else:
                    dirs = means.reshape(B, 1, N, 3) - campos.view(B, C, 1, 3)
                    shs = colors.reshape(B, 1, N, *colors.shape[-2:]).expand(B, C, N, *colors.shape[-2:]) if shared \
                        else colors.reshape(B, C, N, *colors.shape[-2:])
                    feats = spherical_harmonics(sh_degree, dirs, shs,
                                                masks=visible.reshape(B, C, N).bool()).reshape(B * C * N, 3)
                feats = torch.clamp_min(feats + 0.5, 0.0)

        n_images = B * C
        isect_ids, flatten_ids = fill_and_sort(
            flat[1], flat[0], flat[2], cum_e, n_isects, n_images, N, image_ids, tile_size, tile_width, tile_height,
        )
        order = None  # the tiles' launch order: busiest first
        if compositing.use_tile_order(dev.type, n_feat):
            isect_offsets, order = offsets_and_order(isect_ids, n_images, tile_width, tile_height)
        else:
            isect_offsets = isect_offset_encode(isect_ids, n_images, tile_width, tile_height)
        meta.update(tile_width=tile_width, tile_height=tile_height, tiles_per_gauss=tiles_per_gauss,
                    isect_ids=isect_ids, flatten_ids=flatten_ids,
                    isect_offsets=isect_offsets.reshape(*lead, C, tile_height, tile_width),
                    width=width, height=height, tile_size=tile_size, n_batches=B, n_cameras=C)

        depth_mode = {"D": "D", "ED": "ED", "RGB+D": "D", "RGB+ED": "ED"}.get(render_mode)
        if with_eval3d:
            render, alphas = _eval3d(means, quats, scales, viewmats, Ks, width, height, tile_size, lead, C, N, camera,
                                     feats, color_rows, color_mod, flat[2], depth_mode, opac_e, backgrounds, isect_offsets,
                                     flatten_ids, camera_model, radial_coeffs, tangential_coeffs, thin_prism_coeffs,
                                     rolling_shutter, viewmats_rs, ftheta_coeffs)
            return render, alphas, meta
        render, alphas = composite(
            flat[1], flat[3], opac_e.reshape(-1), feats, isect_offsets, flatten_ids, width, height, tile_size,
            color_rows=color_rows, color_mod=color_mod, depths=flat[2] if depth_mode else None, depth_mode=depth_mode,
            backgrounds=backgrounds.reshape(n_images, backgrounds.shape[-1]) if n_feat and backgrounds is not None else None,
            max_chunk=64 if n_feat >= 64 else min(channel_chunk, 64),
            absgrad_of=means2d_e if absgrad else None, tile_order=order, lanes=_lanes,
        )
        if packed:  # after the compositing launch: the host time before it is the critical path
            # one batch: batch_ids are all zero, a broadcast view rather than nnz int64 zeros
            meta["batch_ids"] = camera_ids.new_zeros(1).expand(camera_ids.shape[0]) if batch_ids is None else batch_ids
        if lead:
            render, alphas = render.reshape(*lead, C, *render.shape[-3:]), alphas.reshape(*lead, C, *alphas.shape[-3:])
        return render, alphas, meta


def _eval3d(means, quats, scales, viewmats, Ks, width, height, tile_size, lead, C, N, camera, feats, color_rows, color_mod,
            depths, depth_mode, opacities, backgrounds, isect_offsets, flatten_ids, camera_model, radial_coeffs,
            tangential_coeffs, thin_prism_coeffs, rolling_shutter, viewmats_rs, ftheta_coeffs) -> tuple[Tensor, Tensor]:
    """rasterization's compositing with ``with_eval3d``: features per dense entry, the depth as
    one more channel (divided by alpha for "ED", as gsplat does), composited along the rays."""
    chans = []
    if feats is not None:
        if color_rows is not None:
            feats = feats[color_rows]
        elif color_mod:  # one batch, colours shared by its C cameras
            feats = feats.repeat(C, 1)
        chans.append(feats)
    if depth_mode:
        chans.append(depths[:, None])
    colors = torch.cat(chans, -1).reshape(*lead, C, N, -1)
    bg = None
    if backgrounds is not None and feats is not None:
        bg = torch.cat([backgrounds, backgrounds.new_zeros(*backgrounds.shape[:-1], 1)], -1) if depth_mode \
            else backgrounds
    ray_o, ray_d, ok = rays(viewmats, Ks, width, height, camera_model, camera, radial_coeffs, tangential_coeffs,
                            thin_prism_coeffs, rolling_shutter, viewmats_rs, ftheta_coeffs)
    render, alphas = eval3d_composite(means, quats, scales, colors, opacities.reshape(*lead, C, N), ray_o, ray_d, ok,
                                      isect_offsets, flatten_ids, width, height, tile_size, bg)
    if depth_mode == "ED":
        render = torch.cat([render[..., :-1], render[..., -1:] / torch.clamp(alphas, min=1e-10)], -1)
    return render, alphas
