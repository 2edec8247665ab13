"""Projector heads: H_c (RGB) and H_s (semantic) on rendered feature maps, the reconstruction head
on dense point features, and the per-point colour used only by the colour+feature splatting ablation.

Rendered maps follow gsplat's layout [C, H, W, D] (cameras first, channels last), so the
projectors are per-pixel MLPs (1x1 convolutions) over the last dimension.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


def _projector(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))


class RenderHeads(nn.Module):
    """H_c and H_s on a splatted feature map.

    Args:
        feat_dim: D, channels of the splatted point features.
        semantic_dim: channels of the teacher's feature map.
        hidden: projector width.
        splat_color: the colour+feature ablation: the render carries D feature channels followed by
            3 splatted colour channels, RGB is read from those and H_c is not built.
    """

    def __init__(self, feat_dim: int, semantic_dim: int, hidden: int = 64, splat_color: bool = False):
        super().__init__()
        self.feat_dim, self.semantic_dim, self.splat_color = feat_dim, semantic_dim, splat_color
        self.h_s = _projector(feat_dim, hidden, semantic_dim)
        self.h_c = None if splat_color else _projector(feat_dim, hidden, 3)

    @property
    def in_dim(self) -> int:
        """Channels expected in the render: D, or D + 3 with colour splatting."""
        return self.feat_dim + (3 if self.splat_color else 0)

    def forward(self, render: Tensor) -> dict[str, Tensor]:
        """render [C, H, W, in_dim] -> rgb [C, H, W, 3] in [0, 1] and semantic [C, H, W, semantic_dim]."""
        if render.shape[-1] != self.in_dim:
            raise ValueError(f"render: expected {self.in_dim} channels last, got shape {list(render.shape)}")
        feat = render[..., :self.feat_dim]
        rgb = render[..., self.feat_dim:] if self.h_c is None else torch.sigmoid(self.h_c(feat))
        return {"rgb": rgb, "semantic": self.h_s(feat)}


class ReconstructionHead(nn.Module):
    """Rec_theta: dense point features [N, D] -> xyz [N, 3] (normalised coords) and rgb [N, 3] in [0, 1]."""

    def __init__(self, feat_dim: int, hidden: int = 64):
        super().__init__()
        self.mlp = _projector(feat_dim, hidden, 6)

    def forward(self, feat: Tensor) -> tuple[Tensor, Tensor]:
        out = self.mlp(feat)
        return out[:, :3], torch.sigmoid(out[:, 3:])


class ColorHead(nn.Module):
    """Per-point colour [N, 3] in [0, 1] to splat next to the features (colour+feature ablation)."""

    def __init__(self, feat_dim: int):
        super().__init__()
        self.linear = nn.Linear(feat_dim, 3)

    def forward(self, feat: Tensor) -> Tensor:
        return torch.sigmoid(self.linear(feat))
