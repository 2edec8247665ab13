"""The representation model: PTv3 encoder -> PL-VAE -> PTv3 decoder, plus its heads.

    P_raw (xyz, rgb) [N] --normalise, grid-sample--> voxels [M0] --serialize--> PTv3 encoder
      --> P_sparse [M, C] --PL-VAE--> z_vae = (z_f, z_p) --Psi_dec--> P^_sparse
      --> PTv3 decoder --> voxels [M0, D] --gather--> P_dense [N, D] --> Rec head (xyz^, rgb^)

Coordinates: each batch element is normalised into [-1, 1]^3 (bounding-box centre, half the largest
extent; see `point.normalize_coords`). `grid_size`, the PL-VAE coordinates, `recon_xyz` and
`sparse_coord` are in those units; world = coord_norm * scale[batch] + center[batch]. Colours are
expected in [0, 1]. Points that share a voxel share their dense features.

G_theta (`reasoning.GeometricReasoning`), rasterization and the teacher live outside this module:
the pipeline builds G_theta (`model.build_reasoning()` applies the config's ablation switch),
renders `splat_feat` with its Gaussians and applies `render_heads` to the rendered maps.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from splatkit.geometry import offsets_to_batch

from .heads import ColorHead, ReconstructionHead, RenderHeads
from .plvae import PLVAE
from .point import Point, check_batch, grid_sample, normalize_coords
from .ptv3 import PTv3Config, PTv3Decoder, PTv3Encoder
from .reasoning import GeometricReasoning
from .serialization import serialize


@dataclass
class ModelConfig:
    """Everything `StructuralLatentModel` needs; the registry fills it by name.

    Ablation switches: `plvae` (False: the decoder reads P_sparse directly), `reasoned_geometry`
    (False: G_theta from `build_reasoning` returns fixed Gaussians, opacity 1, scale `fixed_scale`,
    identity rotation), `splat_color` (True: the colour+feature splatting baseline, colours splatted
    beside the features).
    """

    backbone: PTv3Config = field(default_factory=PTv3Config)
    plvae: bool = True
    latent_dim: int = 64
    vae_hidden: int | None = None
    vae_pool_heads: int = 4
    coord_residual: bool = True
    vae_coord_from_position: bool = False  # PLVAE(coord_from_position=...): p^ from z^p alone
    # The PL-VAE encodes and reconstructs P_sparse standardised per channel over its points
    # (BatchNorm without affine): the encoder's features can carry a common offset much larger
    # than their variation across points, which the VAE's MLP then flattens into a constant mu
    # (seen on generated scenes; docs/pretraining.md has both settings measured).
    vae_standardize: bool = False
    # L_vae and L_KL train the encoder too (the paper's end-to-end sum). False: they train the
    # PL-VAE only, and the encoder learns from what the decoder restores through z: the PL-VAE runs
    # once on detached P_sparse for those losses and once, with the same noise, for the decoder.
    vae_grad_to_encoder: bool = True
    # The PL-VAE also reconstructs each latent point's colour (the mean colour of the input points
    # it pools): a target beyond the paper's L_vae that asks z^f for the colours the render needs.
    vae_color: bool = False
    semantic_dim: int = 64
    head_hidden: int = 64
    splat_color: bool = False
    reasoned_geometry: bool = True
    fixed_scale: float = 0.001  # world units, for the no-reasoned-geometry ablation


def _points_from_input(points: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    if not isinstance(points, dict) or "coord" not in points:
        raise ValueError("points: expected a dict with 'coord' [N, 3] and 'color' [N, 3]")
    coord = points["coord"]
    if coord.dim() != 2 or coord.shape[1] != 3 or not coord.is_floating_point():
        raise ValueError(f"points['coord']: expected float [N, 3], got {coord.dtype} {list(coord.shape)}")
    n = coord.shape[0]
    color = points.get("color")
    if color is None or color.shape != (n, 3) or not color.is_floating_point():
        raise ValueError(f"points['color']: expected float [{n}, 3] in [0, 1]")
    if "batch" in points:
        batch = check_batch(points["batch"], n, coord.device)
    elif "offset" in points:
        batch = check_batch(offsets_to_batch(points["offset"].long(), n), n, coord.device)
    else:
        batch = check_batch(None, n, coord.device)
    feat = points.get("feat")
    if feat is not None and (feat.dim() != 2 or feat.shape[0] != n):
        raise ValueError(f"points['feat']: expected [{n}, C_in], got {list(feat.shape)}")
    return coord, color, batch, feat


def _latent_cell(sparse: Point, inverse: Tensor) -> Tensor:
    """For every input point, the index of the P_sparse point its voxel pooled into (int64 [N])."""
    chain = []
    p = sparse
    while p.pooling_parent is not None:
        chain.append(p.pooling_inverse)
        p = p.pooling_parent
    cell = inverse
    for inv in reversed(chain):  # finest pooling first
        cell = inv.index_select(0, cell)
    return cell


def latent_point_colors(sparse: Point, inverse: Tensor, color: Tensor) -> Tensor:
    """[M, 3] mean colour of the input points (``color`` [N, 3]) that pooled into each P_sparse point."""
    cell = _latent_cell(sparse, inverse)
    m = sparse.coord.shape[0]
    total = color.new_zeros(m, 3).index_add_(0, cell, color)
    return total / torch.bincount(cell, minlength=m).clamp_min(1)[:, None].to(color.dtype)


#: the outputs of ``StructuralLatentModel.forward`` with a row per latent point (beside ``sparse_*``)
LATENT_POINT_KEYS = ("vae_feat", "mu_f", "logvar_f", "mu_p", "logvar_p", "z_f", "z_p", "decoder_feat")


class StructuralLatentModel(nn.Module):
    """PTv3 U-Net with the PL-VAE in its latent space, the reconstruction head and the render heads."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.backbone.validate()
        self.cfg = cfg
        self.encoder = PTv3Encoder(cfg.backbone)
        c = self.encoder.out_channels
        self.plvae = (PLVAE(c, cfg.latent_dim, cfg.vae_hidden, cfg.vae_pool_heads, cfg.coord_residual,
                            cfg.vae_coord_from_position, cfg.vae_color)
                      if cfg.plvae else None)
        self.vae_norm = nn.BatchNorm1d(c, affine=False) if cfg.plvae and cfg.vae_standardize else None
        self.decoder = PTv3Decoder(cfg.backbone)
        d = self.decoder.out_channels
        self.recon_head = ReconstructionHead(d, cfg.head_hidden)
        self.color_head = ColorHead(d) if cfg.splat_color else None
        self.render_heads = RenderHeads(d, cfg.semantic_dim, cfg.head_hidden, cfg.splat_color)

    @property
    def feat_dim(self) -> int:
        """D, channels of P_dense."""
        return self.decoder.out_channels

    @property
    def splat_dim(self) -> int:
        """Channels of `splat_feat` (what the rasterizer renders): D, or D + 3 with colour splatting."""
        return self.render_heads.in_dim

    def _encode(self, points: dict[str, Tensor], latent: str = "posterior") -> tuple[dict[str, Tensor], Point, Tensor]:
        coord, color, batch, feat = _points_from_input(points)
        dtype = self.encoder.embedding.conv.weight.dtype
        coord, color = coord.to(dtype), color.to(dtype)
        feat = None if feat is None else feat.to(dtype)
        coord_norm, center, scale = normalize_coords(coord, batch)
        if feat is None:
            feat = torch.cat([coord_norm, color * 2.0 - 1.0], dim=1)  # Pointcept: colour in [-1, 1]
        bb = self.cfg.backbone
        voxels, inverse = grid_sample(coord_norm, feat, batch, bb.grid_size)
        voxels = serialize(voxels, bb.order, shuffle=bb.shuffle_orders and self.training)
        sparse = self.encoder(voxels)
        out = {"coord": coord, "color": color, "batch": batch, "coord_norm": coord_norm,
               "center": center, "scale": scale, "voxel_inverse": inverse,
               "sparse_coord": sparse.coord, "sparse_feat": sparse.feat, "sparse_batch": sparse.batch}
        if self.plvae is not None:
            out["vae_feat"] = sparse.feat if self.vae_norm is None else self.vae_norm(sparse.feat)
            routed = not self.cfg.vae_grad_to_encoder and torch.is_grad_enabled() and out["vae_feat"].requires_grad
            noise = None
            if routed and (self.plvae.training or latent == "prior"):  # (no draws where z = mu)
                m = out["vae_feat"].shape[0]
                noise = (torch.randn(m, self.plvae.latent_dim, device=sparse.feat.device, dtype=sparse.feat.dtype),
                         torch.randn(m, 3, device=sparse.feat.device, dtype=sparse.feat.dtype))
            vae_in = out["vae_feat"].detach() if routed else out["vae_feat"]
            vae = self.plvae(vae_in, sparse.coord, sparse.batch, latent, noise)
            out.update({k: vae[k] for k in ("mu_f", "logvar_f", "mu_p", "logvar_p", "z_f", "z_p")})
            out["sparse_coord_hat"], out["sparse_feat_hat"] = vae["coord_hat"], vae["feat_hat"]
            if "color_hat" in vae:
                out["sparse_color"] = latent_point_colors(sparse, inverse, color)
                out["sparse_color_hat"] = vae["color_hat"]
            # what the decoder reads: the same values, with the gradient path into the encoder
            out["decoder_feat"] = (self.plvae(out["vae_feat"], sparse.coord, sparse.batch, latent, noise)["feat_hat"]
                                   if routed else vae["feat_hat"])
        return out, sparse, inverse

    def forward(self, points: dict[str, Tensor], latent: str = "posterior") -> dict[str, Tensor]:
        """Run the whole U-Net.

        Args:
            points: {"coord": [N, 3] float world xyz, "color": [N, 3] float in [0, 1],
                "batch": [N] int64 or "offset": [B] int64 (optional, default one cloud),
                "feat": [N, C_in] (optional input features replacing [coord_norm, 2 color - 1])}.
            latent: "posterior" (z sampled in training, mu in eval mode) or "prior" (z ~ N(0, I):
                the decoder then sees nothing of the input through the latent; for diagnostics).
        Returns:
            feat [N, D] (P_dense), splat_feat [N, splat_dim], recon_xyz [N, 3] (normalised),
            recon_rgb [N, 3]; inputs coord, color, batch, coord_norm [N, 3], center [B, 3], scale [B],
            voxel_inverse [N]; P_sparse as sparse_coord [M, 3], sparse_feat [M, C], sparse_batch [M];
            with the PL-VAE also vae_feat [M, C] (what it encodes and reconstructs: P_sparse's
            features, standardised per channel with ``vae_standardize``), mu_f, logvar_f, z_f [M, L],
            mu_p, logvar_p, z_p [M, 3], sparse_coord_hat [M, 3], sparse_feat_hat [M, C], decoder_feat [M, C]
            (P^_sparse as the decoder reads it: sparse_feat_hat's values); with ``vae_color``
            sparse_color (the mean input colour per P_sparse point) and sparse_color_hat [M, 3];
            with colour splatting color_splat [N, 3].
        """
        out, sparse, inverse = self._encode(points, latent)
        if self.plvae is not None:
            sparse = sparse.with_feat(out["decoder_feat"])
        dense = self.decoder(sparse).feat.index_select(0, inverse)
        out["feat"] = dense
        out["recon_xyz"], out["recon_rgb"] = self.recon_head(dense)
        if self.color_head is not None:
            out["color_splat"] = self.color_head(dense)
            out["splat_feat"] = torch.cat([dense, out["color_splat"]], dim=1)
        else:
            out["splat_feat"] = dense
        return out

    @staticmethod
    def split(out: dict[str, Tensor], points: Sequence[int]) -> list[dict[str, Tensor]]:
        """A batched ``forward`` output as one output dict per batch element, each what ``forward``
        gives for that element alone (batch indices 0, ``voxel_inverse`` into the element's own
        voxels). ``points``: the input points of each element, which lie one element after another
        in the input (as ``offset`` gives them). The values are equal up to BatchNorm's batch
        statistics in training and the random draws (serialisation shuffle, VAE noise), which a
        batch takes once for all its elements. The parts are views (no copies)."""
        points = [int(n) for n in points]
        if not points or min(points) < 1 or sum(points) != out["batch"].shape[0]:
            raise ValueError(f"points: expected positive counts summing to the {out['batch'].shape[0]} input points, "
                             f"got {points}")
        # latent points lie element after element too (the batch index leads their curve codes)
        cells = (torch.bincount(out["sparse_batch"], minlength=len(points)).tolist() if len(points) > 1
                 else [out["sparse_batch"].shape[0]])
        parts: list[dict[str, Tensor]] = [{} for _ in points]
        for k, v in out.items():
            if k in ("center", "scale"):
                pieces = v.split(1)
            elif k.startswith("sparse_") or k in LATENT_POINT_KEYS:
                pieces = v.split(cells)
            else:  # a row per input point
                pieces = v.split(points)
            for part, piece in zip(parts, pieces, strict=True):
                if k in ("batch", "sparse_batch"):
                    piece = torch.zeros_like(piece)
                elif k == "voxel_inverse":
                    piece = piece - piece.min()
                part[k] = piece
        return parts

    def encode(self, points: dict[str, Tensor]) -> dict[str, Tensor]:
        """The representation z_vae for downstream use (encoder + PL-VAE only).

        z_f/z_p are mu in eval mode (call `.eval()`), samples in training mode. Returns z_f [M, L],
        z_p [M, 3] (normalised coordinates), batch [M], center [B, 3], scale [B]. Without the
        PL-VAE (ablation) z_f is P_sparse's features and z_p its coordinates.
        """
        out, sparse, _ = self._encode(points)
        z_f = out.get("z_f", sparse.feat)
        z_p = out.get("z_p", sparse.coord)
        return {"z_f": z_f, "z_p": z_p, "batch": sparse.batch, "center": out["center"], "scale": out["scale"]}

    def build_reasoning(self, **kwargs) -> GeometricReasoning:
        """A G_theta for this model's P_dense (`GeometricReasoning(feat_dim, ...)`) honouring the
        config's `reasoned_geometry` / `fixed_scale`; `kwargs` go to `GeometricReasoning`. It is
        not a submodule: the caller owns (and optimises) it."""
        kwargs.setdefault("reasoned_geometry", self.cfg.reasoned_geometry)
        kwargs.setdefault("ablation_scale", self.cfg.fixed_scale)
        return GeometricReasoning(self.feat_dim, **kwargs)
