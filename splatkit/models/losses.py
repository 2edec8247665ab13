"""The paper's losses (Sec. "Optimization Strategies").

    L_render = 1/V sum_v ( b1 |I_v - I^_v|_1 + b2 |D_v - D^_v|_1 + b3 |F^s_v - F^^s_v|_1 ),  b = (1, 0.2, 0.1)
    L_recon  = 1/N sum_i ( |p_i - p^_i|_1 + |c_i - c^_i|_1 )
    L_vae    = 1/M sum_m ( w1 |p_m - p^_m|_1 + w2 |f_m - f^_m|_1 ),                            w = (1, 0.1)
    L_KL     = KL(N(mu^f, sigma^f) || N(0, I)) + KL(N(mu^p, sigma^p) || N(0, I))
    L_total  = (1 - w(t)) L_render + w(t) L_recon + L_vae + L_KL,   w(t): 1 -> 0.1

Reductions: image terms are mean absolute errors per view (over pixels and channels; depth over
the valid pixels only), averaged over views. Point terms take the L1 norm of each point's error
(summed over its channels) and average over points, as the formulas write them. The KL is summed
over latent dimensions and averaged over points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

RENDER_BETA = (1.0, 0.2, 0.1)  # rgb, depth, semantic
VAE_OMEGA = (1.0, 0.1)  # coordinates, features


def _check_pair(name: str, pred: Tensor, target: Tensor) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"{name}: prediction {list(pred.shape)} and target {list(target.shape)} differ")


def _per_view_mae(pred: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """[V, ...] -> [V] mean |pred - target| per view, over `valid` elements only when given."""
    err = (pred - target).abs().reshape(pred.shape[0], -1)
    if valid is None:
        return err.mean(dim=1)
    w = valid.reshape(pred.shape[0], -1).to(err.dtype)
    return (err * w).sum(dim=1) / w.sum(dim=1).clamp_min(1.0)


def depth_valid_mask(depth: Tensor) -> Tensor:
    """Pixels with a measured depth: finite and > 0 (the simulator writes 0 for background)."""
    return torch.isfinite(depth) & (depth > 0)


def render_loss(pred_rgb: Tensor, gt_rgb: Tensor, pred_depth: Tensor, gt_depth: Tensor,
                pred_semantic: Tensor | None = None, gt_semantic: Tensor | None = None,
                beta: tuple[float, float, float] = RENDER_BETA, depth_valid: Tensor | None = None,
                ) -> dict[str, Tensor]:
    """L_render over V views.

    Args:
        pred_rgb, gt_rgb: [V, H, W, 3].
        pred_depth, gt_depth: [V, H, W] or [V, H, W, 1] (same shape).
        pred_semantic, gt_semantic: [V, H, W, Ds] or both None (term dropped).
        beta: weights (rgb, depth, semantic).
        depth_valid: bool mask shaped like gt_depth; default `depth_valid_mask(gt_depth)`.
    Returns:
        dict with "render" (weighted sum) and the unweighted "rgb", "depth", "semantic" terms.
    """
    _check_pair("rgb", pred_rgb, gt_rgb)
    _check_pair("depth", pred_depth, gt_depth)
    if (pred_semantic is None) != (gt_semantic is None):
        raise ValueError("pred_semantic/gt_semantic: give both or neither")
    if len(beta) != 3:
        raise ValueError(f"beta: expected 3 weights (rgb, depth, semantic), got {beta}")
    valid = depth_valid_mask(gt_depth) if depth_valid is None else depth_valid
    if valid.shape != gt_depth.shape:
        raise ValueError(f"depth_valid: expected shape {list(gt_depth.shape)}, got {list(valid.shape)}")
    # where() keeps NaN / inf ground truth on invalid pixels out of the gradient.
    gt_depth = torch.where(valid, gt_depth, pred_depth.detach())
    out = {"rgb": _per_view_mae(pred_rgb, gt_rgb).mean(),
           "depth": _per_view_mae(pred_depth, gt_depth, valid).mean()}
    out["semantic"] = (_per_view_mae(pred_semantic, gt_semantic).mean() if pred_semantic is not None
                       else pred_rgb.new_zeros(()))
    out["render"] = beta[0] * out["rgb"] + beta[1] * out["depth"] + beta[2] * out["semantic"]
    return out


def recon_loss(pred_xyz: Tensor, gt_xyz: Tensor, pred_rgb: Tensor, gt_rgb: Tensor) -> Tensor:
    """L_recon: pred/gt xyz [N, 3] (normalised coordinates) and rgb [N, 3] -> scalar."""
    _check_pair("xyz", pred_xyz, gt_xyz)
    _check_pair("rgb", pred_rgb, gt_rgb)
    return ((pred_xyz - gt_xyz).abs().sum(1) + (pred_rgb - gt_rgb).abs().sum(1)).mean()


def vae_loss(coord: Tensor, coord_hat: Tensor, feat: Tensor, feat_hat: Tensor,
             omega: tuple[float, float] = VAE_OMEGA) -> Tensor:
    """L_vae: P_sparse coord [M, 3], feat [M, C] against the PL-VAE reconstruction -> scalar."""
    _check_pair("coord", coord_hat, coord)
    _check_pair("feat", feat_hat, feat)
    if len(omega) != 2:
        raise ValueError(f"omega: expected 2 weights (coords, features), got {omega}")
    return (omega[0] * (coord - coord_hat).abs().sum(1) + omega[1] * (feat - feat_hat).abs().sum(1)).mean()


def kl_standard_normal(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)) per point: mu, logvar [M, L] -> [M] (summed over L)."""
    _check_pair("logvar", logvar, mu)
    return 0.5 * (mu.square() + logvar.exp() - 1.0 - logvar).sum(dim=-1)


def kl_per_dim(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(mu, exp(logvar)) || N(0, 1)) of each latent dimension, averaged over points: [M, L] -> [L] nats."""
    _check_pair("logvar", logvar, mu)
    return (0.5 * (mu.square() + logvar.exp() - 1.0 - logvar)).mean(dim=0)


def kl_loss(mu_f: Tensor, logvar_f: Tensor, mu_p: Tensor, logvar_p: Tensor, free_bits: float = 0.0) -> Tensor:
    """L_KL: feature and coordinate posteriors, each summed over dimensions and averaged over points.

    ``free_bits`` > 0 (nats per dimension): a dimension whose mean KL is below it costs ``free_bits``
    and passes no gradient, so the prior cannot pull it to zero information (Kingma et al. 2016).
    """
    if free_bits < 0:
        raise ValueError(f"free_bits: expected >= 0 nats, got {free_bits}")
    if free_bits == 0:
        return kl_standard_normal(mu_f, logvar_f).mean() + kl_standard_normal(mu_p, logvar_p).mean()
    return (kl_per_dim(mu_f, logvar_f).clamp_min(free_bits).sum()
            + kl_per_dim(mu_p, logvar_p).clamp_min(free_bits).sum())


@dataclass
class AnnealSchedule:
    """w(t): `start` at step 0 to `end` at `steps` (held after), shaped by `kind`.

    kind: "linear", "cosine" (half cosine), "exp" (geometric), or "constant" (always `start`).
    """

    start: float = 1.0
    end: float = 0.1
    steps: int = 10_000
    kind: str = "cosine"

    def __post_init__(self) -> None:
        if self.kind not in ("linear", "cosine", "exp", "constant"):
            raise ValueError(f"kind: expected linear, cosine, exp or constant, got {self.kind!r}")
        if self.steps < 1:
            raise ValueError(f"steps: expected >= 1, got {self.steps}")
        if self.kind == "exp" and (self.start <= 0 or self.end <= 0):
            raise ValueError("start/end: the exp schedule needs positive values")

    def __call__(self, step: int) -> float:
        if self.kind == "constant":
            return self.start
        t = min(max(step / self.steps, 0.0), 1.0)
        if self.kind == "linear":
            return self.start + (self.end - self.start) * t
        if self.kind == "cosine":
            return self.end + (self.start - self.end) * 0.5 * (1.0 + math.cos(math.pi * t))
        return self.start * (self.end / self.start) ** t


def total_loss(outputs: dict[str, Tensor], renders: dict[str, Tensor] | None, targets: dict[str, Tensor],
               w: float, beta: tuple[float, float, float] = RENDER_BETA,
               omega: tuple[float, float] = VAE_OMEGA, kl_weight: float = 1.0, kl_free_bits: float = 0.0,
               detach_vae_target: bool = True, vae_color_weight: float = 0.0) -> dict[str, Tensor]:
    """L_total = (1 - w) L_render + w L_recon + L_vae + kl_weight * L_KL (paper: kl_weight = 1).

    Args:
        outputs: the model's output dict (`StructuralLatentModel.forward`): recon_xyz, recon_rgb,
            coord_norm, color and, with the PL-VAE, sparse_coord(_hat), vae_feat, sparse_feat_hat,
            mu/logvar_f/p.
        renders: {"rgb" [V,H,W,3], "depth" [V,H,W(,1)], "semantic" [V,H,W,Ds] (optional)} from the
            rasterizer and `RenderHeads`, or None to skip L_render (e.g. reconstruction warm-up).
        targets: {"rgb", "depth", "semantic" (optional), "depth_valid" (optional)} matching renders.
        w: the annealing weight w(t) in [0, 1].
        beta, omega: the paper's weights of L_render and L_vae.
        kl_weight: 1 is the paper's sum; smaller values (beta-VAE style) keep more information in
            z_vae if the posteriors collapse onto the prior.
        kl_free_bits: nats per latent dimension that the KL leaves free (see ``kl_loss``).
        detach_vae_target: L_vae reconstructs P_sparse as a fixed target (the paper's reading:
            the VAE learns P_sparse); False lets L_vae also move the encoder, which can then shrink
            the target towards a constant instead.
        vae_color_weight: weight of L_vae's colour term, |c - c^| summed over RGB and averaged
            over the latent points (with a model whose PL-VAE predicts colours, ``vae_color``).
    Returns:
        dict with "total" and every term ("render", "rgb", "depth", "semantic", "recon", "vae", "kl").
    """
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"w: expected a weight in [0, 1], got {w}")
    zero = outputs["recon_xyz"].new_zeros(())
    out: dict[str, Tensor] = {}
    if renders is not None:
        out.update(render_loss(renders["rgb"], targets["rgb"], renders["depth"], targets["depth"],
                               renders.get("semantic"), targets.get("semantic"), beta,
                               targets.get("depth_valid")))
    else:
        out.update(render=zero, rgb=zero, depth=zero, semantic=zero)
    out["recon"] = recon_loss(outputs["recon_xyz"], outputs["coord_norm"], outputs["recon_rgb"], outputs["color"])
    if "mu_f" in outputs:  # absent in the no-PL-VAE ablation
        coord, feat = outputs["sparse_coord"], outputs["vae_feat"]
        if detach_vae_target:
            coord, feat = coord.detach(), feat.detach()
        out["vae"] = vae_loss(coord, outputs["sparse_coord_hat"], feat, outputs["sparse_feat_hat"], omega)
        if "sparse_color_hat" in outputs:
            out["vae"] = out["vae"] + vae_color_weight * (outputs["sparse_color"] - outputs["sparse_color_hat"]).abs().sum(1).mean()
        out["kl"] = kl_loss(outputs["mu_f"], outputs["logvar_f"], outputs["mu_p"], outputs["logvar_p"], kl_free_bits)
    else:
        out["vae"], out["kl"] = zero, zero
    out["total"] = (1.0 - w) * out["render"] + w * out["recon"] + out["vae"] + kl_weight * out["kl"]
    return out
