"""An independent float64 PyTorch implementation of gsplat 1.5.3's 2D Gaussian (surfel) rasterizer.

It never calls splatkit's kernels. The projection builds the ray transform as a matrix product
and finds the pixel mean and extent by solving the surfel's bounding quadric; compositing is
dense: every pixel against every surfel of its image, front to back by depth, with the tile
membership, thresholds and early stop of the kernels. Autograd through it is the gradient reference.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from reference import ALPHA_T, rotmat, sh_colors, tile_rects


def project_2dgs(means, quats, scales, viewmats, Ks, width, height, near_plane=0.01, far_plane=1e10, radius_clip=0.0):
    """Unpacked projection for means [N, 3], viewmats [C, 4, 4]: dict of radii [C, N, 2] (int64),
    means2d, depths, ray_transforms [C, N, 3, 3], normals [C, N, 3], valid [C, N]."""
    R = viewmats[:, None, :3, :3]
    t = viewmats[:, None, :3, 3]
    p = (R @ means[None, :, :, None])[..., 0] + t  # [C, N, 3]
    Rl = rotmat(quats)  # [N, 3, 3]
    S = torch.diag_embed(torch.cat([scales[:, :2], torch.ones_like(scales[:, :1])], -1))
    RS = R @ (Rl @ S)[None]  # [C, N, 3, 3]: columns s0 R r0, s1 R r1, R r2
    WH = torch.cat([RS[..., :2], p[..., None]], -1)
    P = torch.zeros_like(Ks)
    P[:, 0, 0], P[:, 0, 2], P[:, 1, 1], P[:, 1, 2], P[:, 2, 2] = Ks[:, 0, 0], Ks[:, 0, 2], Ks[:, 1, 1], Ks[:, 1, 2], 1.0
    T = P[:, None] @ WH  # [C, N, 3, 3]
    # Points x of the image plane where the surfel's unit circle projects: the pixel mean solves
    # the quadric Q = T diag(1, 1, -1) T^T; mean = (Q02 / Q22, Q12 / Q22), extent^2 = mean^2 - Qii / Q22.
    Q = T @ torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=T.dtype)) @ T.transpose(-1, -2)
    d = Q[..., 2, 2]
    means2d = torch.stack([Q[..., 0, 2] / d, Q[..., 1, 2] / d], -1)
    ext = means2d**2 - torch.stack([Q[..., 0, 0] / d, Q[..., 1, 1] / d], -1)
    radius = torch.ceil(3.33 * torch.sqrt(torch.clamp(ext, min=1e-4))).detach()
    z = p[..., 2]
    valid = (z > near_plane) & (z < far_plane) & (d != 0)
    valid &= ~((radius[..., 0] <= radius_clip) & (radius[..., 1] <= radius_clip))
    u, v = means2d.unbind(-1)
    rx, ry = radius.unbind(-1)
    valid &= ~((u + rx <= 0) | (u - rx >= width) | (v + ry <= 0) | (v - ry >= height))
    n = RS[..., 2]
    sign = torch.where((-(n * p).sum(-1)) > 0, 1.0, -1.0).to(n.dtype)
    normals = n * sign[..., None]
    radii = radius.long() * valid[..., None]
    return dict(radii=radii, means2d=means2d, depths=z, ray_transforms=T, normals=normals, valid=valid)


def composite_2dgs_image(means2d, rts, opacities, colors, normals, depths, rect, width, height, tile_size,
                         background=None):
    """One image of G surfels: dict of colors [H, W, D], alphas, normals [H, W, 3], distort,
    median (float64; ``colors``' last channel is the depth of distort and median)."""
    order = torch.sort(depths.detach().float(), stable=True).indices
    means2d, rts, opacities, colors, normals, rect = (x[order] for x in (means2d, rts, opacities, colors, normals, rect))
    jj, ii = torch.meshgrid(torch.arange(width), torch.arange(height), indexing="xy")
    px = (jj.reshape(-1).double() + 0.5)[:, None]
    py = (ii.reshape(-1).double() + 0.5)[:, None]
    tx = (jj.reshape(-1) // tile_size)[:, None]
    ty = (ii.reshape(-1) // tile_size)[:, None]
    inside = (tx >= rect[None, :, 0]) & (tx < rect[None, :, 2]) & (ty >= rect[None, :, 1]) & (ty < rect[None, :, 3])
    # the pixel's ray (px, py, 1) in the surfel's (u, v, 1) coordinates: solve T^T-planes by a cross product
    h_u = px[..., None] * rts[None, :, 2, :] - rts[None, :, 0, :]  # [P, G, 3]
    h_v = py[..., None] * rts[None, :, 2, :] - rts[None, :, 1, :]
    cr = torch.linalg.cross(h_u, h_v)
    hit = cr[..., 2] != 0
    czs = torch.where(hit, cr[..., 2], torch.ones_like(cr[..., 2]))
    s2 = (cr[..., 0] / czs) ** 2 + (cr[..., 1] / czs) ** 2
    d2 = 2.0 * ((means2d[None, :, 0] - px) ** 2 + (means2d[None, :, 1] - py) ** 2)
    sigma = 0.5 * torch.minimum(s2, d2)
    alpha = torch.clamp(opacities[None] * torch.exp(-sigma), max=0.999)
    use = inside & hit & (sigma >= 0) & (alpha >= ALPHA_T)
    alpha = torch.where(use, alpha, torch.zeros_like(alpha))
    stop = torch.cumprod(1 - alpha, dim=1) <= 1e-4
    keep = torch.cumsum(stop.to(torch.int64), dim=1) == 0
    alpha = alpha * keep
    T_before = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], dim=1), dim=1)
    w = alpha * T_before  # [P, G]
    T_final = torch.prod(1 - alpha, dim=1)
    feats = w @ colors
    if background is not None:
        feats = feats + T_final[:, None] * background[None]
    depth = colors[:, -1]
    # distortion sum_i 2 w_i (d_i W_<i - D_<i), W_<i and D_<i the weight and weighted depth in front
    W_front = torch.cumsum(w, 1) - w
    D_front = torch.cumsum(w * depth[None], 1) - w * depth[None]
    distort = (2.0 * w * (depth[None] * W_front - D_front)).sum(1)
    # median: the depth of the last contributing surfel met while T > 0.5
    med_mask = (alpha > 0) & (T_before > 0.5)
    idx = torch.where(med_mask, torch.arange(alpha.shape[1])[None], -1).max(1).values
    median = torch.where(idx >= 0, depth[idx.clamp(min=0)], torch.zeros_like(idx, dtype=depth.dtype))
    hw = (height, width)
    return dict(colors=feats.reshape(*hw, -1), alphas=(1 - T_final).reshape(*hw, 1), normals=(w @ normals).reshape(*hw, 3),
                distort=distort.reshape(*hw, 1), median=median.reshape(*hw, 1))


def rasterize_2dgs(means2d, rts, colors, opacities, normals, radii, depths, width, height, tile_size, backgrounds=None):
    """Dense per-image compositing of projected surfels [C, N, *] (the culled ones are those with
    zero radii): dict of [C, H, W, *] maps."""
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    rects = tile_rects(means2d, radii, tile_size, tw, th)
    outs = []
    for c in range(means2d.shape[0]):
        m = (radii[c] > 0).all(-1)
        outs.append(composite_2dgs_image(means2d[c][m], rts[c][m], opacities[c][m], colors[c][m], normals[c][m],
                                         depths[c][m], rects[c][m], width, height, tile_size,
                                         None if backgrounds is None else backgrounds[c]))
    return {k: torch.stack([o[k] for o in outs]) for k in outs[0]}


def surf_normals(depths: Tensor, camtoworlds: Tensor, Ks: Tensor) -> Tensor:
    """World normals of z-depth maps [C, H, W, 1]: cross of the back-projected points' central
    differences (rows, then columns), zero border."""
    C, H, W, _ = depths.shape
    out = torch.zeros(C, H, W, 3, dtype=depths.dtype)
    for c in range(C):
        K = Ks[c]
        ys, xs = torch.meshgrid(torch.arange(H, dtype=depths.dtype), torch.arange(W, dtype=depths.dtype), indexing="ij")
        cam = torch.stack([(xs + 0.5 - K[0, 2]) / K[0, 0], (ys + 0.5 - K[1, 2]) / K[1, 1], torch.ones_like(xs)], -1)
        pts = (cam * depths[c]) @ camtoworlds[c, :3, :3].T + camtoworlds[c, :3, 3]
        a = pts[2:, 1:-1] - pts[:-2, 1:-1]
        b = pts[1:-1, 2:] - pts[1:-1, :-2]
        out[c, 1:-1, 1:-1] = F.normalize(torch.linalg.cross(a, b), dim=-1)
    return out


def render_2dgs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=0.01, far_plane=1e10,
                radius_clip=0.0, sh_degree=None, tile_size=16, backgrounds=None, render_mode="RGB",
                depth_mode="expected"):
    """The whole of ``rasterization_2dgs`` in float64 for unbatched inputs: (colors, alphas,
    world normals, surf normals or None, distort, median, projection dict)."""
    args = [x.double() if x is not None else None for x in (means, quats, scales, opacities, viewmats, Ks, backgrounds)]
    means, quats, scales, opacities, viewmats, Ks, backgrounds = args
    C, N = viewmats.shape[0], means.shape[0]
    pr = project_2dgs(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, radius_clip)
    if sh_degree is None:
        feats = colors.double().expand(C, N, colors.shape[-1]) if colors.dim() == 2 else colors.double()
    else:
        campos = torch.linalg.inv(viewmats)[:, :3, 3]
        shs = colors.double().expand(C, *colors.shape) if colors.dim() == 3 else colors.double()
        feats = torch.clamp_min(sh_colors(sh_degree, means[None] - campos[:, None], shs) + 0.5, 0.0)
    bg = backgrounds
    if render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, pr["depths"][..., None]], -1)
        bg = None if bg is None else torch.cat([bg, torch.zeros_like(bg[:, :1])], -1)
    elif render_mode in ("D", "ED"):
        feats, bg = pr["depths"][..., None], None
    out = rasterize_2dgs(pr["means2d"], pr["ray_transforms"], feats, opacities[None].expand(C, N), pr["normals"],
                         pr["radii"], pr["depths"], width, height, tile_size, bg)
    img, alphas = out["colors"], out["alphas"]
    if render_mode in ("ED", "RGB+ED"):
        img = torch.cat([img[..., :-1], img[..., -1:] / alphas.clamp(min=1e-10)], -1)
    c2w = torch.linalg.inv(viewmats)
    surf = None
    if render_mode in ("RGB+D", "RGB+ED"):
        surf = surf_normals(img[..., -1:] if depth_mode == "expected" else out["median"], c2w, Ks)
    world_normals = out["normals"] @ c2w[:, None, :3, :3].transpose(-1, -2)
    return img, alphas, world_normals, surf, out["distort"], out["median"], pr
