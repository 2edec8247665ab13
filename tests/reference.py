"""An independent float64 PyTorch implementation of gsplat 1.5.3's rasterizer, for the tests.

It never calls splatkit's kernels. Everything is vectorised dense math: every pixel against every
Gaussian of its image, front to back by depth, with the same tile membership, thresholds and
early termination as the kernels. Autograd through it is the gradient reference.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

ALPHA_T = 1.0 / 255.0


def rotmat(quats: Tensor) -> Tensor:
    """[..., 4] wxyz (any norm) -> [..., 3, 3]."""
    w, x, y, z = F.normalize(quats, dim=-1).unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(quats.shape[:-1] + (3, 3))


def covar_preci(quats: Tensor, scales: Tensor) -> tuple[Tensor, Tensor]:
    R = rotmat(quats)
    M = R * scales[..., None, :]
    Mi = R / scales[..., None, :]
    return M @ M.transpose(-1, -2), Mi @ Mi.transpose(-1, -2)


def project(means, quats, scales, opacities, viewmats, Ks, width, height, eps2d=0.3, near_plane=0.01,
            far_plane=1e10, radius_clip=0.0, calc_compensations=False, covars=None, camera_model="pinhole"):
    """Unpacked projection: dict of radii [C,N,2] (int64), means2d, depths, conics, comps, valid.
    ``camera_model`` "ortho": u = fx x + cx, v = fy y + cy, J = [[fx, 0, 0], [0, fy, 0]];
    "fisheye": u = fx x theta / r + cx with theta = atan2(r, z), J written out (gsplat's form)."""
    if covars is None:
        covars, _ = covar_preci(quats, scales)
    R = viewmats[:, None, :3, :3]
    t = viewmats[:, None, :3, 3]
    p = (R @ means[None, :, :, None])[..., 0] + t  # [C,N,3]
    cov_c = R @ covars[None] @ R.transpose(-1, -2)
    x, y, z = p.unbind(-1)
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lim_xp, lim_xn = (width - cx) / fx + 0.3 * tan_x, cx / fx + 0.3 * tan_x
    lim_yp, lim_yn = (height - cy) / fy + 0.3 * tan_y, cy / fy + 0.3 * tan_y
    tx = z * torch.minimum(lim_xp, torch.maximum(-lim_xn, x / z))
    ty = z * torch.minimum(lim_yp, torch.maximum(-lim_yn, y / z))
    zero = torch.zeros_like(z)
    if camera_model == "ortho":
        fxe, fye = fx.expand_as(z), fy.expand_as(z)
        J = torch.stack([fxe, zero, zero, zero, fye, zero], -1).reshape(z.shape + (2, 3))
        means2d = torch.stack([fx * x + cx, fy * y + cy], -1)
    elif camera_model == "fisheye":  # equidistant: radius f theta, theta the angle off the axis (gsplat's form)
        r2 = x * x + y * y
        r = torch.sqrt(r2)
        theta = torch.atan2(r, z)
        inv = 1 / (r2 + z * z)
        b, a = theta / (r * r2), z * inv / r2
        J = torch.stack([fx * (x * x * a + y * y * b), fx * x * y * (a - b), -fx * x * inv,
                         fy * x * y * (a - b), fy * (y * y * a + x * x * b), -fy * y * inv], -1).reshape(z.shape + (2, 3))
        means2d = torch.stack([fx * x * theta / r + cx, fy * y * theta / r + cy], -1)
    else:
        J = torch.stack([fx / z, zero, -fx * tx / z**2, zero, fy / z, -fy * ty / z**2], -1).reshape(z.shape + (2, 3))
        means2d = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)
    cov2d = J @ cov_c @ J.transpose(-1, -2)
    det0 = cov2d[..., 0, 0] * cov2d[..., 1, 1] - cov2d[..., 0, 1] ** 2
    cov2d = cov2d + eps2d * torch.eye(2, dtype=cov2d.dtype)
    det = cov2d[..., 0, 0] * cov2d[..., 1, 1] - cov2d[..., 0, 1] ** 2
    comps = torch.sqrt(torch.clamp(det0 / det, min=0.0))
    conics = torch.stack([cov2d[..., 1, 1] / det, -cov2d[..., 0, 1] / det, cov2d[..., 0, 0] / det], -1)
    opac = opacities[None].expand_as(z)
    if calc_compensations:
        opac = opac * comps
    valid = (z >= near_plane) & (z <= far_plane) & (det > 0) & (opac >= ALPHA_T)
    extend = torch.clamp(torch.sqrt(2.0 * torch.log(torch.clamp(opac / ALPHA_T, min=1.0))), max=3.33)
    rx = torch.ceil(extend * torch.sqrt(cov2d[..., 0, 0]))
    ry = torch.ceil(extend * torch.sqrt(cov2d[..., 1, 1]))
    valid &= ~((rx <= radius_clip) & (ry <= radius_clip))
    valid &= (rx > 0) & (ry > 0)  # a box without area touches no tile
    rx, ry = torch.clamp(rx, max=float(2**30)), torch.clamp(ry, max=float(2**30))  # int32 radii
    u, v = means2d.unbind(-1)
    valid &= ~((u + rx <= 0) | (u - rx >= width) | (v + ry <= 0) | (v - ry >= height))
    radii = torch.stack([rx, ry], -1).detach().long() * valid[..., None]
    return dict(radii=radii, means2d=means2d, depths=z, conics=conics, comps=comps, valid=valid,
                extend_x=extend * torch.sqrt(cov2d[..., 0, 0]), extend_y=extend * torch.sqrt(cov2d[..., 1, 1]))


def tile_rects(means2d: Tensor, radii: Tensor, tile_size: int, tile_width: int, tile_height: int) -> Tensor:
    """[..., 4] (x0, y0, x1, y1) tile ranges, empty for culled entries."""
    m = means2d.detach().float().double() / tile_size
    r = radii.double() / tile_size
    x0 = torch.floor(m[..., 0] - r[..., 0]).clamp(0, tile_width)
    y0 = torch.floor(m[..., 1] - r[..., 1]).clamp(0, tile_height)
    x1 = torch.ceil(m[..., 0] + r[..., 0]).clamp(0, tile_width)
    y1 = torch.ceil(m[..., 1] + r[..., 1]).clamp(0, tile_height)
    rect = torch.stack([x0, y0, x1, y1], -1).long()
    culled = (radii <= 0).any(-1)
    rect[culled] = 0
    return rect


def intersections(means2d, radii, depths, tile_size, tile_width, tile_height):
    """Brute force: sorted (image, tile, depth) keys and flat entry ids, and tiles per entry.

    means2d [I,N,2], radii [I,N,2], depths [I,N] (float32 depth bits are used in the key).
    """
    I, N = radii.shape[:2]
    rect = tile_rects(means2d, radii, tile_size, tile_width, tile_height).reshape(-1, 4)
    counts = (rect[:, 2] - rect[:, 0]) * (rect[:, 3] - rect[:, 1])
    n_tiles = tile_width * tile_height
    tbits = int(math.floor(math.log2(n_tiles))) + 1
    dbits = depths.detach().float().reshape(-1).contiguous().view(torch.int32).long() & 0xFFFFFFFF
    keys, ids = [], []
    for e in range(I * N):
        x0, y0, x1, y1 = rect[e].tolist()
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                keys.append(((e // N) << (32 + tbits)) | ((ty * tile_width + tx) << 32) | int(dbits[e]))
                ids.append(e)
    keys_t = torch.tensor(keys, dtype=torch.int64)
    ids_t = torch.tensor(ids, dtype=torch.int64)
    order = torch.sort(keys_t, stable=True).indices if keys else torch.zeros(0, dtype=torch.long)
    return counts.reshape(I, N), keys_t[order], ids_t[order]


def composite_image(means2d, conics, opacities, colors, depths, rect, width, height, tile_size, background=None):
    """One image: features [H,W,D], accumulated depth [H,W], alpha [H,W] (float64).

    Entries are composited in (depth, index) order; only pixels inside an entry's tile rectangle see it.
    """
    dt = torch.float64
    order = torch.sort(depths.detach().float(), stable=True).indices
    means2d, conics, opacities, depths, rect = means2d[order], conics[order], opacities[order], depths[order], rect[order]
    colors = colors[order] if colors is not None else None
    jj, ii = torch.meshgrid(torch.arange(width), torch.arange(height), indexing="xy")
    px = (jj.reshape(-1).to(dt) + 0.5)[:, None]
    py = (ii.reshape(-1).to(dt) + 0.5)[:, None]
    tx = (jj.reshape(-1) // tile_size)[:, None]
    ty = (ii.reshape(-1) // tile_size)[:, None]
    inside = (tx >= rect[None, :, 0]) & (tx < rect[None, :, 2]) & (ty >= rect[None, :, 1]) & (ty < rect[None, :, 3])
    dx = means2d[None, :, 0].to(dt) - px
    dy = means2d[None, :, 1].to(dt) - py
    a, b, c = conics.to(dt).unbind(-1)
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp(opacities.to(dt)[None] * torch.exp(-sigma), max=0.999)
    use = inside & (sigma >= 0) & (alpha >= ALPHA_T)
    alpha = torch.where(use, alpha, torch.zeros_like(alpha))
    T_after = torch.cumprod(1 - alpha, dim=1)
    stop = T_after <= 1e-4
    keep = torch.cumsum(stop.to(torch.int64), dim=1) == 0
    alpha = alpha * keep
    T_before = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], dim=1), dim=1)
    w = alpha * T_before
    T_final = torch.prod(1 - alpha, dim=1)
    feats = None
    if colors is not None:
        feats = w @ colors.to(dt)
        if background is not None:
            feats = feats + T_final[:, None] * background.to(dt)[None]
        feats = feats.reshape(height, width, -1)
    depth = (w @ depths.to(dt)).reshape(height, width)
    return feats, depth, (1 - T_final).reshape(height, width)


def sh_colors(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """Real SH up to degree 4 in the 3DGS basis (Condon-Shortley phase), written out independently."""
    d = F.normalize(dirs, dim=-1)
    x, y, z = d.unbind(-1)
    basis = [torch.full_like(x, 0.5 / math.sqrt(math.pi))]
    if degree >= 1:
        k1 = math.sqrt(3 / (4 * math.pi))
        basis += [-k1 * y, k1 * z, -k1 * x]
    if degree >= 2:
        k2 = 0.5 * math.sqrt(15 / math.pi)
        k20 = 0.25 * math.sqrt(5 / math.pi)
        basis += [k2 * x * y, -k2 * y * z, k20 * (3 * z * z - 1), -k2 * x * z, 0.5 * k2 * (x * x - y * y)]
    if degree >= 3:
        k30 = 0.25 * math.sqrt(35 / (2 * math.pi))
        k31 = 0.5 * math.sqrt(105 / math.pi)
        k32 = 0.25 * math.sqrt(21 / (2 * math.pi))
        k33 = 0.25 * math.sqrt(7 / math.pi)
        basis += [
            -k30 * y * (3 * x * x - y * y), k31 * x * y * z, -k32 * y * (5 * z * z - 1),
            k33 * z * (5 * z * z - 3), -k32 * x * (5 * z * z - 1), 0.5 * k31 * z * (x * x - y * y),
            -k30 * x * (x * x - 3 * y * y),
        ]
    if degree >= 4:
        x2, y2, z2 = x * x, y * y, z * z
        a, b = math.sqrt(35 / math.pi), math.sqrt(5 / math.pi)
        basis += [
            0.75 * a * x * y * (x2 - y2), -0.75 * a / math.sqrt(2) * y * z * (3 * x2 - y2),
            0.75 * b * x * y * (7 * z2 - 1), -0.75 * b / math.sqrt(2) * y * z * (7 * z2 - 3),
            3 / 16 / math.sqrt(math.pi) * (35 * z2 * z2 - 30 * z2 + 3), -0.75 * b / math.sqrt(2) * x * z * (7 * z2 - 3),
            3 / 8 * b * (x2 - y2) * (7 * z2 - 1), -0.75 * a / math.sqrt(2) * x * z * (x2 - 3 * y2),
            3 / 16 * a * (x2 * (x2 - 3 * y2) - y2 * (3 * x2 - y2)),
        ]
    B = torch.stack(basis, -1)
    return (B[..., None] * coeffs[..., : B.shape[-1], :]).sum(-2)


def render(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane=0.01, far_plane=1e10,
           radius_clip=0.0, eps2d=0.3, sh_degree=None, tile_size=16, backgrounds=None, render_mode="RGB",
           rasterize_mode="classic", covars=None, camera_model="pinhole"):
    """The whole of ``rasterization`` in float64: (render [C,H,W,X], alphas [C,H,W,1], projection dict)."""
    dt = torch.float64
    args = [x.to(dt) if x is not None else None for x in (means, quats, scales, opacities, viewmats, Ks, covars)]
    means, quats, scales, opacities, viewmats, Ks, covars = args
    C, N = viewmats.shape[0], means.shape[0]
    pr = project(means, quats, scales, opacities, viewmats, Ks, width, height, eps2d, near_plane, far_plane,
                 radius_clip, rasterize_mode == "antialiased", covars=covars, camera_model=camera_model)
    opac = opacities[None].expand(C, N)
    if rasterize_mode == "antialiased":
        opac = opac * pr["comps"]
    feats = None
    if render_mode not in ("D", "ED"):
        if sh_degree is None:
            feats = colors.to(dt).expand(C, N, colors.shape[-1]) if colors.dim() == 2 else colors.to(dt)
        else:
            campos = torch.linalg.inv(viewmats)[:, :3, 3]
            shs = colors.to(dt).expand(C, *colors.shape) if colors.dim() == 3 else colors.to(dt)
            feats = torch.clamp_min(sh_colors(sh_degree, means[None] - campos[:, None], shs) + 0.5, 0.0)
    tw, th = math.ceil(width / tile_size), math.ceil(height / tile_size)
    rects = tile_rects(pr["means2d"], pr["radii"], tile_size, tw, th)
    outs, alphas = [], []
    for c in range(C):
        m = pr["valid"][c]
        f, d, a = composite_image(
            pr["means2d"][c][m], pr["conics"][c][m], opac[c][m], None if feats is None else feats[c][m],
            pr["depths"][c][m], rects[c][m], width, height, tile_size,
            None if backgrounds is None or feats is None else backgrounds[c],
        )
        chans = [] if f is None else [f]
        if render_mode in ("D", "RGB+D"):
            chans.append(d[..., None])
        elif render_mode in ("ED", "RGB+ED"):
            chans.append((d / torch.clamp(a, min=1e-10))[..., None])
        outs.append(torch.cat(chans, -1))
        alphas.append(a[..., None])
    return torch.stack(outs), torch.stack(alphas), pr


def render_batched(**kw):
    """:func:`render` over gsplat's leading batch dims (means [..., N, 3], viewmats
    [..., C, 4, 4], every other tensor with the same leading dims), one batch at a time:
    (render [..., C, H, W, X], alphas [..., C, H, W, 1])."""
    lead = kw["means"].shape[:-2]
    B = math.prod(lead)

    def part(x, b):
        return x.reshape(B, *x.shape[len(lead):])[b] if isinstance(x, Tensor) else x

    outs = [render(**{k: part(v, b) for k, v in kw.items()})[:2] for b in range(B)]
    img, alpha = (torch.stack([o[i] for o in outs]) for i in (0, 1))
    return img.reshape(*lead, *img.shape[1:]), alpha.reshape(*lead, *alpha.shape[1:])
