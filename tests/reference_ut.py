"""An independent float64 PyTorch version of gsplat 1.5.3's unscented-transform projection, for the
tests (written from the math; it never calls splatkit's kernels).

Sigma points are built in world space and their mean taken as the plain weighted sum, as
gsplat's formulas read. The fisheye's maximum angle without k4 is the smallest positive root of
d theta_d / d theta found with numpy's polynomial roots (not gsplat's closed form, which finds the
same root); with k4 gsplat defines it as the root its Newton search from theta = 1.57 reaches,
which need not be the smallest, so that branch runs the search (in float64).
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch
from torch import Tensor

from reference import rotmat

ALPHA_T = 1.0 / 255.0


def sigma_points(means: Tensor, quats: Tensor, scales: Tensor, alpha: float, beta: float, kappa: float):
    """World sigma points [..., N, 7, 3] (mean, mean + gamma s_i R e_i, mean - gamma s_i R e_i) and
    the mean and covariance weights [7]."""
    lam = alpha * alpha * (3.0 + kappa) - 3.0
    gamma = math.sqrt(3.0 + lam)
    axes = rotmat(quats) * scales[..., None, :]  # column i: s_i R e_i
    d = gamma * axes.transpose(-1, -2)  # row i
    pts = torch.cat([means[..., None, :], means[..., None, :] + d, means[..., None, :] - d], dim=-2)
    wm = torch.full((7,), 1.0 / (2.0 * (3.0 + lam)), dtype=torch.float64)
    wc = wm.clone()
    wm[0] = lam / (3.0 + lam)
    wc[0] = lam / (3.0 + lam) + (1.0 - alpha * alpha + beta)
    return pts, wm, wc


def in_image(pt: Tensor, width: int, height: int, margin: float) -> Tensor:
    mx, my = width * margin, height * margin
    return (pt[..., 0] >= -mx) & (pt[..., 0] < width + mx) & (pt[..., 1] >= -my) & (pt[..., 1] < height + my)


def opencv_pinhole(p: Tensor, K: Tensor, radial: Tensor, tangential: Tensor, prism: Tensor, width: int, height: int,
                   margin: float) -> tuple[Tensor, Tensor]:
    """p [..., 3] camera points; K [..., 3, 3], radial [..., 6], tangential [..., 2], prism [..., 4]
    broadcast against p's leading dims. Returns (pixels [..., 2], valid [...])."""
    z = p[..., 2]
    front = z > 0
    zs = torch.where(front, z, torch.ones_like(z))
    x, y = p[..., 0] / zs, p[..., 1] / zs
    r2 = x * x + y * y
    k = radial
    icd = (1 + k[..., 0] * r2 + k[..., 1] * r2 ** 2 + k[..., 2] * r2 ** 3) / \
          (1 + k[..., 3] * r2 + k[..., 4] * r2 ** 2 + k[..., 5] * r2 ** 3)
    p1, p2 = tangential[..., 0], tangential[..., 1]
    s = prism
    xd = x * icd + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s[..., 0] * r2 + s[..., 1] * r2 ** 2
    yd = y * icd + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s[..., 2] * r2 + s[..., 3] * r2 ** 2
    pt = torch.stack([K[..., 0, 0] * xd + K[..., 0, 2], K[..., 1, 1] * yd + K[..., 1, 2]], dim=-1)
    pt = torch.where(front[..., None], pt, torch.zeros_like(pt))
    return pt, front & (icd > 0.8) & in_image(pt, width, height, margin)


def fisheye_max_angle(k: Tensor, fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> float:
    """The angle where theta (1 + k1 theta^2 + ... + k4 theta^8) stops growing, capped at
    max(R / fx, R / fy), R = the principal point's farthest corner. Without k4: the smallest such
    positive angle (inf if none). With k4: the root of d theta_d / d theta that Newton's method
    from 1.57 reaches (at most 20 steps, until a step is below 1e-6), inf if it does not converge
    or reaches a root <= 0."""
    k1, k2, k3, k4 = (float(v) for v in k)
    if k4 == 0.0:
        # d theta_d / d theta = 1 + 3 k1 x + 5 k2 x^2 + 7 k3 x^3, x = theta^2 (highest first)
        coeffs = np.trim_zeros(np.array([7 * k3, 5 * k2, 3 * k1, 1.0]), "f")
        roots = np.roots(coeffs) if len(coeffs) > 1 else np.array([])
        pos = [r.real for r in roots if abs(r.imag) < 1e-9 and r.real > 0]
        root = math.sqrt(min(pos)) if pos else math.inf
    else:
        g = np.polynomial.Polynomial([1.0, 0.0, 3 * k1, 0.0, 5 * k2, 0.0, 7 * k3, 0.0, 9 * k4])  # in theta
        dg = g.deriv()
        root, t = math.inf, 1.57
        for _ in range(20):
            step = g(t) / dg(t)
            t -= step
            if abs(step) < 1e-6:
                root = t if t > 0 else math.inf
                break
    r = math.hypot(max(width - cx, cx), max(height - cy, cy))
    return min(root, max(r / fx, r / fy))


def opencv_fisheye(p: Tensor, K: Tensor, radial: Tensor, max_angle: Tensor, width: int, height: int,
                   margin: float) -> tuple[Tensor, Tensor]:
    """p [..., 3]; K [..., 3, 3], radial [..., 4], max_angle [...] broadcast. Returns (pixels, valid)."""
    z = p[..., 2]
    rho = torch.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)
    rho = torch.where(rho > 0, rho, torch.full_like(rho, 1.1920928955078125e-07))  # on the axis: epsilon, as gsplat
    theta = torch.minimum(torch.atan2(rho, z), max_angle)
    t2 = theta * theta
    k = radial
    theta_d = theta * (1 + k[..., 0] * t2 + k[..., 1] * t2 ** 2 + k[..., 2] * t2 ** 3 + k[..., 3] * t2 ** 4)
    delta = theta_d / rho
    ok = (z > 0) & (delta > 0)
    pt = torch.stack([K[..., 0, 0] * delta * p[..., 0] + K[..., 0, 2], K[..., 1, 1] * delta * p[..., 1] + K[..., 1, 2]],
                     dim=-1)
    pt = torch.where(ok[..., None], pt, torch.zeros_like(pt))
    return pt, ok & in_image(pt, width, height, margin)


def ftheta_point(p: Tensor, K: Tensor, ft, width: int, height: int, margin: float) -> tuple[Tensor, Tensor]:
    """The ftheta camera in float64 (gsplat's ``FThetaCameraModel::camera_ray_to_image_point``),
    ft a splatkit FThetaCameraDistortionParameters; with the backward polynomial as reference its
    inverse takes gsplat's 3 Newton steps from the forward one (valid only where they converge)."""
    d = torch.float64
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    n = torch.sqrt(x * x + y * y)
    n = torch.where(n > 0, n, torch.full_like(n, 1.1920928955078125e-07))
    theta = torch.atan2(n, z)
    theta = torch.where(theta < ft.max_angle, theta, torch.full_like(theta, ft.max_angle))
    a2p = torch.tensor(ft.angle_to_pixeldist_poly, dtype=d)
    p2a = torch.tensor(ft.pixeldist_to_angle_poly, dtype=d)

    def poly(c, t):
        return sum(c[i] * t ** i for i in range(6))

    ok = z > 0
    if ft.reference_poly.name == "PIXELDIST_TO_ANGLE":
        delta = poly(a2p, theta)
        conv = torch.zeros_like(ok)
        for _ in range(3):
            step = (poly(p2a, delta) - theta) / sum(i * p2a[i] * delta ** (i - 1) for i in range(1, 6))
            delta = torch.where(conv, delta, delta - step)
            conv = conv | (step.abs() < 1e-6)
        ok = ok & conv
    else:
        delta = poly(a2p, theta)
    c, dd, e = ft.linear_cde
    u, v = delta * x / n, delta * y / n
    pt = torch.stack([c * u + dd * v + K[..., 0, 2] + 0.5, e * u + v + K[..., 1, 2] + 0.5], -1)
    ok = ok & in_image(pt, width, height, margin) & (theta <= ft.max_angle)
    return torch.where(ok[..., None], pt, torch.zeros_like(pt)), ok


def shutter_time(pt: Tensor, rs_type: int, width: int, height: int) -> Tensor:
    """gsplat's relative read-out time of image points [..., 2] (types 0-3)."""
    x, y = pt[..., 0], pt[..., 1]
    return {0: torch.floor(y) / (height - 1), 1: torch.floor(x) / (width - 1),
            2: (height - torch.ceil(y)) / (height - 1), 3: (width - torch.ceil(x)) / (width - 1)}[rs_type]


def shutter_poses(vm0: Tensor, vm1: Tensor):
    """A function of relative times t [B, C, ...] giving the world-to-camera rotations [..., 3, 3]
    and translations [..., 3] between start poses vm0 and end poses vm1 [B, C, 4, 4]: translation
    linear; rotation exp(t log(R1 R0^T)) R0 by scipy's rotation vectors (slerp on the shortest
    arc, extrapolated outside [0, 1] on the same arc)."""
    from scipy.spatial.transform import Rotation

    B, C = vm0.shape[:2]

    def pose(t: Tensor) -> tuple[Tensor, Tensor]:
        R = torch.empty(*t.shape, 3, 3, dtype=torch.float64)
        for b in range(B):
            for c in range(C):
                r0 = Rotation.from_matrix(vm0[b, c, :3, :3].numpy())
                rv = (Rotation.from_matrix(vm1[b, c, :3, :3].numpy()) * r0.inv()).as_rotvec()
                tc = t[b, c].reshape(-1).numpy()
                R[b, c] = torch.from_numpy((Rotation.from_rotvec(np.outer(tc, rv)) * r0).as_matrix()).reshape(
                    *t.shape[2:], 3, 3)
        shape = (B, C) + (1,) * (t.dim() - 2) + (3,)
        tt = (1 - t)[..., None] * vm0[:, :, :3, 3].reshape(shape) + t[..., None] * vm1[:, :, :3, 3].reshape(shape)
        return R, tt

    return pose


def project_ut(means: Tensor, quats: Tensor, scales: Tensor, opacities: Optional[Tensor], viewmats: Tensor, Ks: Tensor,
               width: int, height: int, eps2d: float = 0.3, near_plane: float = 0.01, far_plane: float = 1e10,
               radius_clip: float = 0.0, camera_model: str = "pinhole", radial_coeffs: Optional[Tensor] = None,
               tangential_coeffs: Optional[Tensor] = None, thin_prism_coeffs: Optional[Tensor] = None,
               alpha: float = 0.1, beta: float = 2.0, kappa: float = 0.0, margin: float = 0.1,
               require_all: bool = True, rolling_shutter: int = 4,
               viewmats_rs: Optional[Tensor] = None, ftheta=None) -> dict[str, Tensor]:
    """gsplat's UT projection in float64. Inputs [..., N, *] and [..., C, *] as gsplat's; returns
    radii, means2d, depths, conics, compensations ([..., C, N, *], zeros where culled), valid
    [..., C, N], ut_ok [..., C, N] (the sigma-point rule alone), radius_raw [..., C, N, 2], the
    radii before their ceil (for boundary checks), and the UT's unblurred mean and covariance
    (mean2d_ut, cov2d_ut, computed for every entry)."""
    d = torch.float64
    lead, N, C = means.shape[:-2], means.shape[-2], viewmats.shape[-3]
    B = math.prod(lead)
    m, q, s = (t.to(d).reshape(B, N, -1) for t in (means, quats, scales))
    vm, K = viewmats.to(d).reshape(B, C, 4, 4), Ks.to(d).reshape(B, C, 3, 3)
    fisheye = camera_model == "fisheye"
    nrad = 4 if fisheye else 6
    rad = torch.zeros(B, C, nrad, dtype=d) if radial_coeffs is None else radial_coeffs.to(d).reshape(B, C, nrad)
    tan = torch.zeros(B, C, 2, dtype=d) if tangential_coeffs is None else tangential_coeffs.to(d).reshape(B, C, 2)
    pri = torch.zeros(B, C, 4, dtype=d) if thin_prism_coeffs is None else thin_prism_coeffs.to(d).reshape(B, C, 4)

    pts, wm, wc = sigma_points(m, q, s, alpha, beta, kappa)  # [B, N, 7, 3]
    R, t = vm[..., :3, :3], vm[..., :3, 3]
    pc = torch.einsum("bcij,bnkj->bcnki", R, pts) + t[:, :, None, None, :]  # [B, C, N, 7, 3]
    Kb = K[:, :, None, None]
    if fisheye:
        ma = torch.tensor([[fisheye_max_angle(rad[b, c], K[b, c, 0, 0].item(), K[b, c, 1, 1].item(),
                                              K[b, c, 0, 2].item(), K[b, c, 1, 2].item(), width, height)
                            for c in range(C)] for b in range(B)], dtype=d)

    def image(pc):
        if camera_model == "ftheta":
            return ftheta_point(pc, Kb, ftheta, width, height, margin)
        if fisheye:
            return opencv_fisheye(pc, Kb, rad[:, :, None, None], ma[:, :, None, None], width, height, margin)
        return opencv_pinhole(pc, Kb, rad[:, :, None, None], tan[:, :, None, None], pri[:, :, None, None],
                              width, height, margin)

    img, ok = image(pc)
    depth = pc[..., 0, 2]
    if rolling_shutter != 4:
        vm1 = viewmats_rs.to(d).reshape(B, C, 4, 4)
        pose = shutter_poses(vm, vm1)
        img_e, ok_e = image(torch.einsum("bcij,bnkj->bcnki", vm1[..., :3, :3], pts) + vm1[:, :, None, None, :3, 3])
        prev = torch.where(ok[..., None], img, img_e)
        started = ok | ok_e
        wp_ = pts[:, None].expand(B, C, N, 7, 3)
        for _ in range(10):
            Rt, tt = pose(shutter_time(prev, rolling_shutter, width, height))
            prev, _ = image(torch.einsum("bcnkij,bcnkj->bcnki", Rt, wp_) + tt)
        img, ok = prev, started
        Rh, th_ = pose(torch.full((B, C, N), 0.5, dtype=d))
        depth = (torch.einsum("bcnij,bnj->bcni", Rh, m) + th_)[..., 2]
    ut_ok = ok.all(-1) if require_all else ok.any(-1)
    mean2d = (wm[:, None] * img).sum(-2)  # [B, C, N, 2]
    dv = img - mean2d[..., None, :]
    cov = (wc[:, None, None] * dv[..., :, None] * dv[..., None, :]).sum(-3)  # [B, C, N, 2, 2]

    valid = ut_ok & (depth >= near_plane) & (depth <= far_plane)
    a, b, c = cov[..., 0, 0] + eps2d, cov[..., 0, 1], cov[..., 1, 1] + eps2d
    det = a * c - b * b
    det0 = cov[..., 0, 0] * cov[..., 1, 1] - b * b
    comp = torch.sqrt(torch.clamp_min(det0 / det, 0.0))
    valid &= det > 0
    extend = torch.full_like(det, 3.33)
    if opacities is not None:
        op = opacities.to(d).reshape(B, 1, N) * comp
        valid &= op >= ALPHA_T
        extend = torch.minimum(extend, torch.sqrt(2 * torch.log(torch.clamp_min(op, ALPHA_T) / ALPHA_T)))
    half = 0.5 * (a + c)
    r1 = extend * torch.sqrt(half + torch.sqrt(torch.clamp_min(half * half - det, 0.01)))
    raw = torch.stack([torch.minimum(extend * torch.sqrt(a), r1), torch.minimum(extend * torch.sqrt(c), r1)], -1)
    rad_px = torch.ceil(raw)
    valid &= ~((rad_px[..., 0] <= radius_clip) & (rad_px[..., 1] <= radius_clip))
    valid &= ~((mean2d[..., 0] + rad_px[..., 0] <= 0) | (mean2d[..., 0] - rad_px[..., 0] >= width)
               | (mean2d[..., 1] + rad_px[..., 1] <= 0) | (mean2d[..., 1] - rad_px[..., 1] >= height))
    v = valid[..., None]
    conics = torch.stack([c / det, -b / det, a / det], -1)
    zero = torch.zeros((), dtype=d)
    out = dict(
        radii=torch.where(v, rad_px, zero).to(torch.int32), means2d=torch.where(v, mean2d, zero),
        depths=torch.where(valid, depth, zero), conics=torch.where(v, conics, zero),
        compensations=torch.where(valid, comp, zero), valid=valid, ut_ok=ut_ok, radius_raw=raw, mean2d_ut=mean2d, cov2d_ut=cov,
    )
    shapes = {"radii": (2,), "means2d": (2,), "conics": (3,), "radius_raw": (2,), "mean2d_ut": (2,),
              "cov2d_ut": (2, 2)}
    return {k: t.reshape(*lead, C, N, *shapes.get(k, ())) for k, t in out.items()}


def eval3d_render(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, colors: Tensor, ray_o: Tensor,
                  ray_d: Tensor, ray_ok: Tensor, isect_offsets: Tensor, flatten_ids: Tensor, width: int, height: int,
                  tile_size: int, backgrounds: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
    """gsplat's 3D-evaluated compositing in float64, written from the formulas: for one scene
    (means [N, 3], quats, scales, opacities [C, N], colors [C, N, D], rays [C, H, W, 3], ok
    [C, H, W]) and the tile lists (entries e = c * N + n, in list order). Each Gaussian's
    response on a ray is exp(-|d' x o'|^2 / 2) in its whitened frame (o' = S^-1 R^T (o - mean),
    d' = S^-1 R^T d normalised). Returns (render [C, H, W, D], alphas [C, H, W, 1])."""
    dt = torch.float64
    C, N, D = colors.shape
    Minv = rotmat(quats.to(dt)).transpose(-1, -2) / scales.to(dt)[:, :, None]  # [N, 3, 3]
    th, tw = isect_offsets.shape[-2:]
    offs = isect_offsets.reshape(-1).tolist() + [flatten_ids.numel()]
    renders, alphas = [], []
    for c in range(C):
        img = torch.zeros(height, width, D, dtype=dt)
        alpha_img = torch.zeros(height, width, dtype=dt)
        for t in range(th * tw):
            ty, tx = divmod(t, tw)
            ys = torch.arange(ty * tile_size, min((ty + 1) * tile_size, height))
            xs = torch.arange(tx * tile_size, min((tx + 1) * tile_size, width))
            if len(ys) == 0 or len(xs) == 0:
                continue
            yy, xx = torch.meshgrid(ys, xs, indexing="ij")
            o = ray_o[c, yy, xx].to(dt).reshape(-1, 3)
            d = ray_d[c, yy, xx].to(dt).reshape(-1, 3)
            ok = ray_ok[c, yy, xx].reshape(-1)
            e = flatten_ids[offs[c * th * tw + t]:offs[c * th * tw + t + 1]].long()
            T_final = torch.ones(len(o), dtype=dt)
            feats = torch.zeros(len(o), D, dtype=dt)
            if len(e):
                n = e % N
                M = Minv[n]  # [L, 3, 3]
                gro = torch.einsum("lij,plj->pli", M, o[:, None, :] - means.to(dt)[n][None])
                grd = torch.nn.functional.normalize(torch.einsum("lij,pj->pli", M, d), dim=-1)
                gc = torch.linalg.cross(grd, gro, dim=-1)
                a = torch.clamp(opacities.to(dt).reshape(-1)[e][None] * torch.exp(-0.5 * (gc * gc).sum(-1)), max=0.999)
                a = torch.where((a >= ALPHA_T) & ok[:, None], a, torch.zeros_like(a))
                stop = torch.cumprod(1 - a, dim=1) <= 1e-4
                a = a * (torch.cumsum(stop.to(torch.int64), dim=1) == 0)
                T_before = torch.cumprod(torch.cat([torch.ones_like(a[:, :1]), 1 - a[:, :-1]], dim=1), dim=1)
                feats = (a * T_before) @ colors.to(dt).reshape(-1, D)[e]
                T_final = torch.prod(1 - a, dim=1)
            if backgrounds is not None:
                feats = feats + T_final[:, None] * backgrounds[c].to(dt)[None]
            img[yy, xx] = feats.reshape(len(ys), len(xs), D)
            alpha_img[yy, xx] = (1 - T_final).reshape(len(ys), len(xs))
        renders.append(img)
        alphas.append(alpha_img[..., None])
    return torch.stack(renders), torch.stack(alphas)
