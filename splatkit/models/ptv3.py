"""Point Transformer V3 encoder and decoder in plain PyTorch (no spconv, torch_scatter, flash-attn).

The layout follows Pointcept's PT-v3m1: a sparse-conv stem, stages of blocks (xCPE through a
submanifold conv, serialized patch attention, MLP) separated by serialized pooling, and a decoder
of unpooling plus blocks with skip connections. Attention runs per patch of K consecutive points in
a curve order via `F.scaled_dot_product_attention`, with Pointcept's padding: a batch element whose
length is not a multiple of K repeats points of its previous patch to fill the last one. A batch
element shorter than K gets one patch whose empty slots are masked out (flash-attn's varlen case).

Row gathers use `index_select`: the backward of `x[idx]` accumulates with parallel atomics on the
CPU and is not bitwise reproducible; `index_select`'s backward (`index_add_`) is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .point import Point
from .serialization import ORDERS, invert_permutation
from .sparse_conv import SubMConv3d


@dataclass
class PTv3Config:
    """Hyper-parameters of the U-Net; defaults are Pointcept's PT-v3m1 base (ScanNet semseg)."""

    in_channels: int = 6
    order: tuple[str, ...] = ORDERS
    stride: tuple[int, ...] = (2, 2, 2, 2)
    enc_depths: tuple[int, ...] = (2, 2, 2, 6, 2)
    enc_channels: tuple[int, ...] = (32, 64, 128, 256, 512)
    enc_num_head: tuple[int, ...] = (2, 4, 8, 16, 32)
    enc_patch_size: tuple[int, ...] = (1024, 1024, 1024, 1024, 1024)
    dec_depths: tuple[int, ...] = (2, 2, 2, 2)
    dec_channels: tuple[int, ...] = (64, 64, 128, 256)
    dec_num_head: tuple[int, ...] = (4, 4, 8, 16)
    dec_patch_size: tuple[int, ...] = (1024, 1024, 1024, 1024)
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    attn_drop: float = 0.0
    proj_drop: float = 0.0
    drop_path: float = 0.3
    pre_norm: bool = True
    shuffle_orders: bool = True  # permute the orders at serialization and each pooling (training only)
    stem_kernel: int = 5
    cpe_kernel: int = 3
    grid_size: float = 0.01  # voxel edge in normalised coordinates ([-1, 1]^3 scenes)
    # Encoder features the decoder reads beside the latent: the skips of the `skip_levels` finest
    # unpooling levels carry encoder features, the coarser ones only where their points lie
    # (positions). None (or the number of levels or more): every level, Pointcept's U-Net. 0:
    # everything the decoder restores beyond the points' positions comes through P^_sparse (the latent).
    skip_levels: int | None = None
    # The positional skips (the levels without encoder features) carry each parent point's absolute
    # coordinates and its offset from the coarse point it pooled into; False: the offset only, so
    # where a point lies in the scene reaches the decoder through the latent alone.
    skip_coords: bool = True
    # > 0: in training, Gaussian noise of this standard deviation (normalised coordinates) is added
    # to the absolute coordinates of the positional skips, so that the decoder can tell where a
    # point lies only coarsely and must find the finer scene in the latent. Evaluation adds none.
    skip_coord_noise: float = 0.0
    # The normalisation of the stem, the poolings and the unpoolings (the blocks use LayerNorm):
    # "batch" is Pointcept's BatchNorm, whose statistics in training come from the step's points
    # (the clouds of the step's batch); "layer" normalises each point on its own, alike in training and
    # evaluation.
    point_norm: Literal["batch", "layer"] = "batch"

    def validate(self) -> None:
        s = len(self.enc_depths)
        enc = (self.enc_channels, self.enc_num_head, self.enc_patch_size)
        dec = (self.dec_depths, self.dec_channels, self.dec_num_head, self.dec_patch_size)
        if len(self.stride) != s - 1 or any(len(t) != s for t in enc) or any(len(t) != s - 1 for t in dec):
            raise ValueError("PTv3Config: stride and dec_* need one entry fewer than enc_* (stages)")
        if not self.grid_size > 0:
            raise ValueError(f"PTv3Config.grid_size: expected a positive float, got {self.grid_size}")
        if not (math.isfinite(self.skip_coord_noise) and self.skip_coord_noise >= 0):
            raise ValueError(f"PTv3Config.skip_coord_noise: expected a finite float >= 0, got {self.skip_coord_noise}")
        for c, h in zip(tuple(self.enc_channels) + tuple(self.dec_channels),
                        tuple(self.enc_num_head) + tuple(self.dec_num_head)):
            if c % h:
                raise ValueError(f"PTv3Config: channels {c} not divisible by heads {h}")
        if any(st not in (2, 4, 8) for st in self.stride):
            raise ValueError(f"PTv3Config.stride: expected entries in (2, 4, 8), got {self.stride}")
        if self.skip_levels is not None and (isinstance(self.skip_levels, bool) or not isinstance(self.skip_levels, int)
                                             or self.skip_levels < 0):
            raise ValueError(f"PTv3Config.skip_levels: expected None or an int >= 0, got {self.skip_levels!r}")
        if self.point_norm not in POINT_NORMS:
            raise ValueError(f"PTv3Config.point_norm: expected one of {POINT_NORMS}, got {self.point_norm!r}")
        bad = [o for o in self.order if o not in ORDERS]
        if not self.order or bad:
            raise ValueError(f"PTv3Config.order: expected a subset of {ORDERS}, got {self.order}")


#: the values of PTv3Config.point_norm
POINT_NORMS = ("batch", "layer")


def _point_norm(channels: int, kind: str = "batch") -> nn.Module:
    if kind == "layer":
        return nn.LayerNorm(channels)
    return nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01)  # Pointcept's BN settings


class DropPath(nn.Module):
    """Stochastic depth per point row (timm's DropPath applied to [N, C] point features)."""

    def __init__(self, p: float = 0.0):
        super().__init__()
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = x.new_empty(x.shape[0], 1).bernoulli_(1.0 - self.p)
        return x * keep / (1.0 - self.p)


class MLP(nn.Sequential):
    def __init__(self, channels: int, hidden: int, drop: float = 0.0):
        super().__init__(nn.Linear(channels, hidden), nn.GELU(), nn.Dropout(drop),
                         nn.Linear(hidden, channels), nn.Dropout(drop))


def patch_tables(batch: Tensor, patch_size: int) -> tuple[Tensor, Tensor, Tensor | None]:
    """Padding of serialized sequences into patches of `patch_size` (Pointcept's scheme).

    Args:
        batch: [N] int64 batch index (only the counts per batch element matter).
        patch_size: K.
    Returns:
        pad [P*K] int64: for every padded slot, the position in the serialized sequence it reads;
        unpad [N] int64: the padded slot of every sequence position;
        key_valid [P, K] bool (False for masked slots) or None when no slot needs a mask.
    """
    k = patch_size
    counts = torch.bincount(batch)
    counts = counts[counts > 0]
    padded = torch.where(counts > k, (counts + k - 1) // k * k, torch.full_like(counts, k))
    start = torch.cumsum(counts, 0) - counts
    start_pad = torch.cumsum(padded, 0) - padded
    total = int(padded.sum().item())
    slot = torch.arange(total, device=batch.device)
    seg = torch.repeat_interleave(torch.arange(len(counts), device=batch.device), padded)
    local = slot - start_pad[seg]
    n = counts[seg]
    # Slots past the end reuse the slot one patch earlier; short elements (n < K) read their first
    # point and are masked.
    local_src = torch.where(local < n, local, torch.where(n > k, local - k, torch.zeros_like(local)))
    pad = start[seg] + local_src
    seq_seg = torch.repeat_interleave(torch.arange(len(counts), device=batch.device), counts)
    unpad = torch.arange(batch.shape[0], device=batch.device) - start[seq_seg] + start_pad[seq_seg]
    masked = (local >= n) & (n < k)
    key_valid = (~masked).reshape(-1, k) if bool(masked.any()) else None
    return pad, unpad, key_valid


class SerializedAttention(nn.Module):
    """Multi-head self-attention inside patches of K points consecutive along one curve order."""

    def __init__(self, channels: int, num_heads: int, patch_size: int, qkv_bias: bool = True,
                 attn_drop: float = 0.0, proj_drop: float = 0.0, order_index: int = 0):
        super().__init__()
        self.channels, self.num_heads, self.patch_size = channels, num_heads, patch_size
        self.order_index = order_index
        self.attn_drop = attn_drop
        self.qkv = nn.Linear(channels, 3 * channels, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)
        self.proj_drop = nn.Dropout(proj_drop)

    def forward(self, feat: Tensor, point: Point) -> Tensor:
        """feat [N, C] -> [N, C]."""
        if point.serialized_order is None:
            raise ValueError("point: serialize() it before attention")
        key = ("patch", self.patch_size)
        if key not in point.cache:
            point.cache[key] = patch_tables(point.batch, self.patch_size)
        pad, unpad, key_valid = point.cache[key]
        i = self.order_index % point.serialized_order.shape[0]
        order = point.serialized_order[i][pad]
        inverse = unpad[point.serialized_inverse[i]]
        h, k, c = self.num_heads, self.patch_size, self.channels
        q, kk, v = self.qkv(feat).index_select(0, order).reshape(-1, k, 3, h, c // h).permute(2, 0, 3, 1, 4).unbind(0)
        mask = None if key_valid is None else key_valid[:, None, None, :]
        out = F.scaled_dot_product_attention(q, kk, v, attn_mask=mask,
                                             dropout_p=self.attn_drop if self.training else 0.0)
        out = out.transpose(1, 2).reshape(-1, c).index_select(0, inverse)
        return self.proj_drop(self.proj(out))


class Block(nn.Module):
    """xCPE (sparse conv + linear + LN) -> serialized attention -> MLP, each with a residual."""

    def __init__(self, channels: int, num_heads: int, patch_size: int, mlp_ratio: float = 4.0,
                 qkv_bias: bool = True, attn_drop: float = 0.0, proj_drop: float = 0.0,
                 drop_path: float = 0.0, pre_norm: bool = True, order_index: int = 0,
                 cpe_kernel: int = 3):
        super().__init__()
        self.pre_norm = pre_norm
        self.cpe_conv = SubMConv3d(channels, channels, cpe_kernel, bias=True)
        self.cpe_linear = nn.Linear(channels, channels)
        self.cpe_norm = nn.LayerNorm(channels)
        self.norm1 = nn.LayerNorm(channels)
        self.attn = SerializedAttention(channels, num_heads, patch_size, qkv_bias, attn_drop,
                                        proj_drop, order_index)
        self.norm2 = nn.LayerNorm(channels)
        self.mlp = MLP(channels, int(channels * mlp_ratio), proj_drop)
        self.drop_path = DropPath(drop_path)

    def forward(self, point: Point) -> Point:
        x = point.feat
        x = x + self.cpe_norm(self.cpe_linear(self.cpe_conv(x, point)))
        if self.pre_norm:
            x = x + self.drop_path(self.attn(self.norm1(x), point))
            x = x + self.drop_path(self.mlp(self.norm2(x)))
        else:
            x = self.norm1(x + self.drop_path(self.attn(x, point)))
            x = self.norm2(x + self.drop_path(self.mlp(x)))
        return point.with_feat(x)


class SerializedPooling(nn.Module):
    """Merge the points that share a parent voxel (code >> 3 per level) and remember the parent."""

    def __init__(self, in_channels: int, out_channels: int, stride: int = 2, reduce: str = "amax",
                 shuffle_orders: bool = True, norm: str = "batch"):
        super().__init__()
        if reduce not in ("sum", "mean", "amin", "amax"):
            raise ValueError(f"reduce: expected sum, mean, amin or amax, got {reduce!r}")
        self.depth = (stride - 1).bit_length()  # levels merged: stride 2 -> 1, 4 -> 2, 8 -> 3
        self.reduce, self.shuffle_orders = reduce, shuffle_orders
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = _point_norm(out_channels, norm)
        self.act = nn.GELU()

    def forward(self, point: Point) -> Point:
        if point.serialized_code is None:
            raise ValueError("point: serialize() it before pooling")
        depth = self.depth if self.depth <= point.serialized_depth else 0
        code = point.serialized_code >> (3 * depth)
        uniq, cluster, counts = torch.unique(code[0], sorted=True, return_inverse=True, return_counts=True)
        m = uniq.numel()
        rows = torch.arange(point.num_points, device=code.device)
        head = torch.full((m,), point.num_points, dtype=torch.long, device=code.device).scatter_reduce(
            0, cluster, rows, "amin")  # one representative per cluster; all share code and parent voxel
        code = code[:, head]
        order = torch.argsort(code, dim=1, stable=True)
        inverse = invert_permutation(order)
        if self.shuffle_orders and self.training:
            perm = torch.randperm(code.shape[0]).to(code.device)
            code, order, inverse = code[perm], order[perm], inverse[perm]
        x = self.proj(point.feat)
        feat = x.new_zeros(m, x.shape[1]).scatter_reduce(
            0, cluster[:, None].expand_as(x), x, self.reduce, include_self=False)
        coord = point.coord.new_zeros(m, 3).index_add_(0, cluster, point.coord) / counts.to(point.coord.dtype)[:, None]
        feat = self.act(self.norm(feat))
        return Point(coord=coord, feat=feat, batch=point.batch[head], grid_coord=point.grid_coord[head] >> depth,
                     serialized_code=code, serialized_order=order, serialized_inverse=inverse,
                     serialized_depth=point.serialized_depth - depth, pooling_parent=point,
                     pooling_inverse=cluster)


class SerializedUnpooling(nn.Module):
    """Back to the parent points: proj(skip) + proj(coarse)[pooling_inverse].

    The skip is the parent's encoder features, or with ``skip_features=False`` only where the
    parent points lie: their coordinates and their offsets from the coarse point they pooled into
    (with offsets alone the decoder leans on the latent more, but renders the whole view worse:
    docs/pretraining.md).
    """

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int, skip_features: bool = True,
                 skip_coords: bool = True, norm: str = "batch", skip_coord_noise: float = 0.0):
        super().__init__()
        self.skip_features, self.skip_coords, self.skip_coord_noise = skip_features, skip_coords, skip_coord_noise
        self.proj = nn.Sequential(nn.Linear(in_channels, out_channels), _point_norm(out_channels, norm), nn.GELU())
        skip_in = skip_channels if skip_features else (6 if skip_coords else 3)
        self.proj_skip = nn.Sequential(nn.Linear(skip_in, out_channels), _point_norm(out_channels, norm), nn.GELU())

    def forward(self, point: Point) -> Point:
        parent, inverse = point.pooling_parent, point.pooling_inverse
        if parent is None or inverse is None:
            raise ValueError("point: expected a pooled Point (pooling_parent and pooling_inverse set)")
        if self.skip_features:
            skip = parent.feat
        else:
            skip = parent.coord - point.coord.index_select(0, inverse)
            if self.skip_coords:
                coord = parent.coord
                if self.training and self.skip_coord_noise > 0:
                    coord = coord + self.skip_coord_noise * torch.randn_like(coord)
                skip = torch.cat([coord, skip], dim=1)
        return parent.with_feat(self.proj_skip(skip) + self.proj(point.feat).index_select(0, inverse))


class Embedding(nn.Module):
    """Stem: submanifold conv (Pointcept: kernel 5, no bias) + BN + GELU."""

    def __init__(self, in_channels: int, channels: int, kernel_size: int = 5, norm: str = "batch"):
        super().__init__()
        self.conv = SubMConv3d(in_channels, channels, kernel_size, bias=False)
        self.norm = _point_norm(channels, norm)
        self.act = nn.GELU()

    def forward(self, point: Point) -> Point:
        return point.with_feat(self.act(self.norm(self.conv(point.feat, point))))


def _blocks(cfg: PTv3Config, channels: int, heads: int, patch: int, depth: int,
            drop_paths: list[float]) -> nn.ModuleList:
    return nn.ModuleList(
        Block(channels, heads, patch, cfg.mlp_ratio, cfg.qkv_bias, cfg.attn_drop, cfg.proj_drop,
              drop_paths[i], cfg.pre_norm, order_index=i % len(cfg.order), cpe_kernel=cfg.cpe_kernel)
        for i in range(depth))


class PTv3Encoder(nn.Module):
    """Stem + stages; maps a serialized `Point` to the coarsest one (P_sparse), parents chained."""

    def __init__(self, cfg: PTv3Config):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.embedding = Embedding(cfg.in_channels, cfg.enc_channels[0], cfg.stem_kernel, cfg.point_norm)
        dp = torch.linspace(0, cfg.drop_path, sum(cfg.enc_depths)).tolist()
        self.down = nn.ModuleList()
        self.stages = nn.ModuleList()
        for s, depth in enumerate(cfg.enc_depths):
            if s > 0:
                self.down.append(SerializedPooling(cfg.enc_channels[s - 1], cfg.enc_channels[s],
                                                   cfg.stride[s - 1], shuffle_orders=cfg.shuffle_orders,
                                                   norm=cfg.point_norm))
            start = sum(cfg.enc_depths[:s])
            self.stages.append(_blocks(cfg, cfg.enc_channels[s], cfg.enc_num_head[s],
                                       cfg.enc_patch_size[s], depth, dp[start:start + depth]))

    @property
    def out_channels(self) -> int:
        return self.cfg.enc_channels[-1]

    def forward(self, point: Point) -> Point:
        if point.feat.shape[1] != self.cfg.in_channels:
            raise ValueError(f"point.feat: expected {self.cfg.in_channels} channels, got {point.feat.shape[1]}")
        point = self.embedding(point)
        for s, blocks in enumerate(self.stages):
            if s > 0:
                point = self.down[s - 1](point)
            for block in blocks:
                point = block(point)
        return point


class PTv3Decoder(nn.Module):
    """Unpooling + blocks from the coarsest `Point` back to the finest (stage-0 voxels)."""

    def __init__(self, cfg: PTv3Config):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        dec_channels = list(cfg.dec_channels) + [cfg.enc_channels[-1]]
        dp = torch.linspace(0, cfg.drop_path, sum(cfg.dec_depths)).tolist()
        self.up = nn.ModuleList()
        self.stages = nn.ModuleList()
        levels = len(cfg.dec_depths) if cfg.skip_levels is None else cfg.skip_levels
        for s in reversed(range(len(cfg.dec_depths))):
            start, depth = sum(cfg.dec_depths[:s]), cfg.dec_depths[s]
            self.up.append(SerializedUnpooling(dec_channels[s + 1], cfg.enc_channels[s], dec_channels[s],
                                               skip_features=s < levels, skip_coords=cfg.skip_coords,
                                               norm=cfg.point_norm, skip_coord_noise=cfg.skip_coord_noise))
            self.stages.append(_blocks(cfg, dec_channels[s], cfg.dec_num_head[s], cfg.dec_patch_size[s],
                                       depth, dp[start:start + depth][::-1]))

    @property
    def out_channels(self) -> int:
        return self.cfg.dec_channels[0]

    def forward(self, point: Point) -> Point:
        for up, blocks in zip(self.up, self.stages):
            point = up(point)
            for block in blocks:
                point = block(point)
        return point
