"""Point-wise latent VAE (PL-VAE) in the latent space of the PTv3 encoder (paper Sec. "Point-wise
Latent VAE").

For the M sparse points of P_sparse (features f_i, normalised coordinates p_i):
    g_i        = Psi([p_i, f_i])                      PointNet: a shared per-point MLP
    f_global   = Agg(g)                               attention pooling per batch element
    f_i        = MLP(g_i)                             local descriptor
    h_i        = [f_global, f_i]
    (mu^f, sigma^f), (mu^p, sigma^p) = phi_f(h_i), phi_p(h_i)
    z^f, z^p   = mu + sigma * eps  (training) or mu (eval)
    (p^_i, f^_i) = Psi_dec([z^f_i, z^p_i])            reconstructs P_sparse
With `coord_from_position`, p^_i is decoded from z^p_i alone (f^_i still from both): otherwise L_vae's
coordinate term makes z^f a redundant copy of the position, which the reconstruction averages
against z^p's noise, and z^f keeps nothing else (docs/pretraining.md measures both).
Variances are returned as log-variances. With `coord_residual` (default) phi_p predicts mu^p as an
offset from p_i and Psi_dec predicts p^ as an offset from z^p, so z^p stays a point-like,
Gaussian-smoothed position as the paper describes.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

_LOGVAR_RANGE = (-10.0, 10.0)  # keeps exp(logvar) finite early in training


def _mlp(dims: list[int], final_act: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or final_act:
            layers += [nn.LayerNorm(dims[i + 1]), nn.GELU()]
    return nn.Sequential(*layers)


def segment_softmax(scores: Tensor, batch: Tensor, num_segments: int) -> Tensor:
    """Softmax of scores [M, H] over the points of each batch element, per column."""
    idx = batch[:, None].expand_as(scores)
    peak = scores.new_full((num_segments, scores.shape[1]), float("-inf")).scatter_reduce(
        0, idx, scores, "amax")
    e = torch.exp(scores - peak.index_select(0, batch))
    total = e.new_zeros(num_segments, scores.shape[1]).index_add_(0, batch, e)
    return e / total.index_select(0, batch)


class AttentionPooling(nn.Module):
    """Multi-head attention pooling: per batch element, sum_i softmax_i(w_h . g_i) g_i[head h]."""

    def __init__(self, channels: int, num_heads: int = 4):
        super().__init__()
        if channels % num_heads:
            raise ValueError(f"num_heads: {num_heads} does not divide channels {channels}")
        self.num_heads = num_heads
        self.score = nn.Linear(channels, num_heads)
        self.value = nn.Linear(channels, channels)

    def forward(self, x: Tensor, batch: Tensor, num_segments: int) -> Tensor:
        """x [M, C], batch [M] -> [B, C]."""
        a = segment_softmax(self.score(x), batch, num_segments)  # [M, H]
        v = self.value(x).reshape(x.shape[0], self.num_heads, -1) * a[..., None]
        return x.new_zeros(num_segments, x.shape[1]).index_add_(0, batch, v.reshape(x.shape[0], -1))


class PLVAE(nn.Module):
    """Point-wise latent VAE over P_sparse.

    Args:
        feat_channels: C, channels of P_sparse.
        latent_dim: dimension of z^f per point (z^p has 3).
        hidden: width of Psi, the descriptors and the decoder (default C).
        pool_heads: heads of the attention pooling.
        coord_residual: predict mu^p and p^ as offsets (see module docstring).
        coord_from_position: decode p^ from z^p only (see module docstring).
        color_target: the decoder also predicts each latent point's colour (``color_hat`` [M, 3],
            the mean colour of the input points it pools; a target beyond the paper's L_vae).
    """

    def __init__(self, feat_channels: int, latent_dim: int = 32, hidden: int | None = None,
                 pool_heads: int = 4, coord_residual: bool = True, coord_from_position: bool = False,
                 color_target: bool = False):
        super().__init__()
        h = hidden or feat_channels
        self.feat_channels, self.latent_dim, self.coord_residual = feat_channels, latent_dim, coord_residual
        self.coord_from_position = coord_from_position
        self.psi = _mlp([feat_channels + 3, h, h], final_act=True)
        self.agg = AttentionPooling(h, pool_heads)
        self.local = _mlp([h, h, h])
        self.phi_f = _mlp([2 * h, h, 2 * latent_dim])
        self.phi_p = _mlp([2 * h, h, 6])
        self.psi_dec = _mlp([latent_dim + 3, h, h], final_act=True)
        self.dec_feat = nn.Linear(h, feat_channels)
        self.dec_coord = _mlp([3, h, 3]) if coord_from_position else nn.Linear(h, 3)
        self.dec_color = nn.Linear(h, 3) if color_target else None

    def posterior(self, feat: Tensor, coord: Tensor, batch: Tensor) -> dict[str, Tensor]:
        """feat [M, C], coord [M, 3] (normalised), batch [M] -> mu_f/logvar_f [M, L], mu_p/logvar_p [M, 3]."""
        if feat.dim() != 2 or feat.shape[1] != self.feat_channels:
            raise ValueError(f"feat: expected [M, {self.feat_channels}], got {list(feat.shape)}")
        if coord.shape != (feat.shape[0], 3):
            raise ValueError(f"coord: expected [{feat.shape[0]}, 3], got {list(coord.shape)}")
        g = self.psi(torch.cat([coord, feat], dim=1))
        num_segments = int(batch.max().item()) + 1
        h = torch.cat([self.agg(g, batch, num_segments).index_select(0, batch), self.local(g)], dim=1)
        mu_f, logvar_f = self.phi_f(h).chunk(2, dim=1)
        mu_p, logvar_p = self.phi_p(h).chunk(2, dim=1)
        if self.coord_residual:
            mu_p = coord + mu_p
        return {"mu_f": mu_f, "logvar_f": logvar_f.clamp(*_LOGVAR_RANGE),
                "mu_p": mu_p, "logvar_p": logvar_p.clamp(*_LOGVAR_RANGE)}

    def decode(self, z_f: Tensor, z_p: Tensor) -> tuple[Tensor, Tensor]:
        """Psi_dec: z_f [M, L], z_p [M, 3] -> (coord_hat [M, 3], feat_hat [M, C])."""
        return self._decode(z_f, z_p)[:2]

    def _decode(self, z_f: Tensor, z_p: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        d = self.psi_dec(torch.cat([z_f, z_p], dim=1))
        coord_hat = self.dec_coord(z_p if self.coord_from_position else d) + (z_p if self.coord_residual else 0.0)
        return coord_hat, self.dec_feat(d), None if self.dec_color is None else self.dec_color(d)

    def forward(self, feat: Tensor, coord: Tensor, batch: Tensor, latent: str = "posterior",
                noise: tuple[Tensor, Tensor] | None = None) -> dict[str, Tensor]:
        """Encode, sample (mu in eval mode) and decode.

        ``latent="prior"`` decodes draws from the prior N(0, I) instead of the posterior (torch's
        RNG): what the decoder makes of a latent that carries nothing of the input. ``noise``
        (eps_f [M, L], eps_p [M, 3]) replaces the standard normal draws of either, so that two
        passes can share one sample.

        Returns mu_f, logvar_f, z_f [M, L]; mu_p, logvar_p, z_p [M, 3]; coord_hat [M, 3]; feat_hat [M, C];
        with ``color_target`` color_hat [M, 3].
        """
        if latent not in ("posterior", "prior"):
            raise ValueError(f"latent: expected 'posterior' or 'prior', got {latent!r}")
        out = self.posterior(feat, coord, batch)
        if noise is not None and (noise[0].shape != out["mu_f"].shape or noise[1].shape != out["mu_p"].shape):
            raise ValueError(f"noise: expected [{feat.shape[0]}, {self.latent_dim}] and [{feat.shape[0]}, 3], "
                             f"got {list(noise[0].shape)} and {list(noise[1].shape)}")
        eps_f, eps_p = noise if noise is not None else (None, None)
        if latent == "prior":
            out["z_f"] = torch.randn_like(out["mu_f"]) if eps_f is None else eps_f
            out["z_p"] = torch.randn_like(out["mu_p"]) if eps_p is None else eps_p
        else:
            out["z_f"] = reparameterize(out["mu_f"], out["logvar_f"], self.training, eps_f)
            out["z_p"] = reparameterize(out["mu_p"], out["logvar_p"], self.training, eps_p)
        out["coord_hat"], out["feat_hat"], color_hat = self._decode(out["z_f"], out["z_p"])
        if color_hat is not None:
            out["color_hat"] = color_hat
        return out


def reparameterize(mu: Tensor, logvar: Tensor, sample: bool = True, eps: Tensor | None = None) -> Tensor:
    """mu + exp(logvar / 2) * eps when `sample`, else mu; eps ~ N(0, I) from torch's RNG unless given."""
    if not sample:
        return mu
    return mu + torch.exp(0.5 * logvar) * (torch.randn_like(mu) if eps is None else eps)
