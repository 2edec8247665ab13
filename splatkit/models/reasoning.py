"""Geometric reasoning module G_theta: dense point features + kNN geometry -> Gaussian properties.

The paper's G_theta predicts per-point Gaussian properties from the decoded dense points. Here a
per-point MLP reads the point's feature and a descriptor of its kNN neighbourhood (PCA shape,
normal, local spacing, offset from the neighbourhood centroid) and predicts residuals around a
geometric prior: means at the points, isotropic scales equal to the local spacing (3DGS init),
rotations equal to the PCA frame. All outputs are bounded, and the last layer starts at zero, so
an untrained module returns exactly that prior. The outputs follow gsplat's conventions and feed
``splatkit.rasterization`` directly.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn

from splatkit.geometry import LocalGeometry, local_geometry, offsets_to_batch

__all__ = ["Gaussians", "GeometricReasoning", "quat_multiply", "geometry_descriptor", "GEOMETRY_CHANNELS"]

GEOMETRY_CHANNELS = 13


class Gaussians(NamedTuple):
    """Per-point Gaussian properties in gsplat conventions.

    Attributes:
        means: [N, 3] centres (world units).
        quats: [N, 4] unit wxyz quaternions.
        scales: [N, 3] standard deviations along the rotated axes (world units, not log).
        opacities: [N] in (0, 1].
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor


def quat_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product ``a * b`` of wxyz quaternions [..., 4]: the rotation R(a) R(b) (b first)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def geometry_descriptor(points: Tensor, geo: LocalGeometry, min_spacing: float = 1e-6,
                        offsets: Tensor | None = None) -> Tensor:
    """[N, 13] sign- and scale-robust descriptor of each point's neighbourhood.

    Channels: normalised eigenvalues (3, sum 1), the upper triangle of n n^T (6, invariant to the
    normal's sign), log spacing relative to the mean log spacing of the point's own cloud (1;
    clouds given by ``offsets``, else all points are one cloud), and the offset of the point from
    its neighbourhood centroid in units of its spacing (3).
    """
    ev = geo.eigenvalues
    shape = ev / ev.sum(1, keepdim=True).clamp_min(1e-20)
    n = geo.normals
    nn_t = torch.stack(
        [n[:, 0] ** 2, n[:, 1] ** 2, n[:, 2] ** 2, n[:, 0] * n[:, 1], n[:, 0] * n[:, 2], n[:, 1] * n[:, 2]], 1
    )
    sp = geo.spacing.clamp_min(min_spacing)
    log_sp = sp.log()
    if offsets is None:
        mean_log_sp = log_sp.mean()
    else:  # per cloud: a cloud's descriptor must not depend on the others in the batch
        batch = offsets_to_batch(offsets, log_sp.shape[0])
        counts = torch.bincount(batch, minlength=offsets.numel()).clamp_min(1).to(log_sp.dtype)
        mean_log_sp = (torch.zeros_like(counts).index_add_(0, batch, log_sp) / counts)[batch]
    rel_sp = (log_sp - mean_log_sp).unsqueeze(1)
    off = (points.detach().to(sp.dtype) - geo.centroid) / sp.unsqueeze(1)
    return torch.cat([shape, nn_t, rel_sp, off], 1)


class GeometricReasoning(nn.Module):
    """G_theta: per-point Gaussian properties from dense point features and kNN geometry.

    Args:
        in_channels: channels C of the dense point features.
        hidden_channels: width of the MLP.
        num_layers: hidden layers of the MLP (>= 1).
        k: kNN neighbourhood size (self included) for the local geometry.
        offset_scale: position offsets are ``tanh(.) * offset_scale * spacing`` per axis, so a
            Gaussian moves at most ``offset_scale`` local point spacings.
        scale_range: scales are ``spacing * scale_range ** tanh(.)``: within a factor
            ``scale_range`` of the local spacing, equal to it at initialisation.
        min_scale, max_scale: absolute clamp of the scales (world units); ``min_scale`` also
            floors the spacing of isolated points.
        init_opacity: opacity of an untrained module (3DGS starts at 0.1).
        use_pca_frame: compose the predicted rotation with the PCA frame of the neighbourhood
            (else predict it directly from identity).
        reasoned_geometry: ``False`` gives the paper's "no reasoned geometry" ablation: means at
            the points, opacity 1, scale ``ablation_scale`` on every axis, identity rotation.
        ablation_scale: the constant scale of that ablation (paper: 0.001).
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int = 64,
        num_layers: int = 2,
        k: int = 16,
        offset_scale: float = 1.0,
        scale_range: float = 10.0,
        min_scale: float = 1e-6,
        max_scale: float | None = None,
        init_opacity: float = 0.1,
        use_pca_frame: bool = True,
        reasoned_geometry: bool = True,
        ablation_scale: float = 1e-3,
    ) -> None:
        super().__init__()
        if in_channels < 0 or hidden_channels < 1 or num_layers < 1:
            raise ValueError("in_channels must be >= 0, hidden_channels and num_layers >= 1")
        if not 0.0 < init_opacity < 1.0:
            raise ValueError(f"init_opacity must lie in (0, 1), got {init_opacity}")
        if scale_range <= 1.0:
            raise ValueError(f"scale_range must be > 1, got {scale_range}")
        if min_scale <= 0.0 or (max_scale is not None and max_scale <= min_scale):
            raise ValueError("scales need 0 < min_scale < max_scale")
        if offset_scale < 0.0:
            raise ValueError(f"offset_scale must be >= 0, got {offset_scale}")
        self.in_channels = in_channels
        self.k = k
        self.offset_scale = offset_scale
        self.log_scale_range = math.log(scale_range)
        self.min_scale = min_scale
        self.max_scale = max_scale
        self.use_pca_frame = use_pca_frame
        self.reasoned_geometry = reasoned_geometry
        self.ablation_scale = ablation_scale
        self.opacity_bias = math.log(init_opacity / (1.0 - init_opacity))
        self.mlp: nn.Sequential | None = None
        if reasoned_geometry:
            layers: list[nn.Module] = []
            c = in_channels + GEOMETRY_CHANNELS
            for _ in range(num_layers):
                layers += [nn.Linear(c, hidden_channels), nn.GELU()]
                c = hidden_channels
            head = nn.Linear(c, 11)  # 3 offset, 1 opacity, 3 log-scale, 4 rotation residual
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
            layers.append(head)
            self.mlp = nn.Sequential(*layers)

    def forward(
        self,
        points: Tensor,
        features: Tensor,
        offsets: Tensor | None = None,
        geometry: LocalGeometry | None = None,
    ) -> Gaussians:
        """Predict Gaussians for the dense points.

        Args:
            points: [N, 3] dense point coordinates (world units); treated as data (the kNN
                geometry is computed without gradient; ``means`` do carry gradient to ``points``).
            features: [N, C] dense point features.
            offsets: optional [B] cumulative end indices of batched clouds (kNN stays per cloud).
            geometry: precomputed :func:`splatkit.geometry.local_geometry` of ``points`` (with
                this module's ``k``); computed here when omitted.

        Returns:
            :class:`Gaussians` with means [N, 3], quats [N, 4] wxyz, scales [N, 3], opacities [N].
        """
        if not isinstance(points, Tensor) or points.dim() != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be an [N, 3] tensor, got {getattr(points, 'shape', points)}")
        n = points.shape[0]
        if not isinstance(features, Tensor) or features.shape != (n, self.in_channels):
            raise ValueError(
                f"features must be an [N, C] tensor with N={n}, C={self.in_channels}, "
                f"got {getattr(features, 'shape', features)}"
            )
        if not self.reasoned_geometry:
            dtype = features.dtype if features.is_floating_point() else points.dtype
            quats = torch.zeros(n, 4, dtype=dtype, device=points.device)
            quats[:, 0] = 1.0
            scales = torch.full((n, 3), self.ablation_scale, dtype=dtype, device=points.device)
            opacities = torch.ones(n, dtype=dtype, device=points.device)
            return Gaussians(points, quats, scales, opacities)

        geo = geometry if geometry is not None else local_geometry(points, self.k, offsets)
        if geo.spacing.shape != (n,):
            raise ValueError(f"geometry must describe the N={n} points, got spacing {tuple(geo.spacing.shape)}")
        dtype = features.dtype
        desc = geometry_descriptor(points, geo, self.min_scale, offsets).to(dtype)
        h = self.mlp(torch.cat([features, desc], 1))
        h_off, h_op, h_sc, h_rot = h[:, :3], h[:, 3], h[:, 4:7], h[:, 7:11]

        spacing = geo.spacing.to(dtype).clamp_min(self.min_scale).unsqueeze(1)
        means = points.to(dtype) + torch.tanh(h_off) * (self.offset_scale * spacing)
        opacities = torch.sigmoid(h_op + self.opacity_bias)
        scales = spacing * torch.exp(self.log_scale_range * torch.tanh(h_sc))
        scales = scales.clamp(self.min_scale, self.max_scale)
        identity = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype, device=h.device)
        quats = h_rot + identity
        quats = quats / quats.norm(dim=1, keepdim=True).clamp_min(1e-12)
        if self.use_pca_frame:
            quats = quat_multiply(geo.frames.to(dtype), quats)
            quats = quats / quats.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return Gaussians(means, quats, scales, opacities)
