"""Semantic teachers: callables from rendered-view images to per-pixel feature maps F^s_v.

The paper distils E-RADIO features. Its weights cannot be downloaded here, so the offline default,
`SegmentationEmbeddingTeacher`, is *not* a learned image model: it looks up a fixed random unit
vector per simulator object id in the segmentation image. It gives the H_s head a semantic,
instance-separable target with no image understanding at all. A real teacher (RADIO, DINOv2, ...)
plugs in through `ModuleTeacher` / `load_teacher` from a local checkpoint.

Interface (`SemanticTeacher`): teacher(images [V, H, W, 3] float in [0, 1], segmentation=None
[V, H, W] int) -> features [V, H, W, dim] float, under torch.no_grad by the caller's choice.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

# Newton's SensorCamera writes this shape index for background pixels.
BACKGROUND_ID = 0xFFFFFFFF


@runtime_checkable
class SemanticTeacher(Protocol):
    dim: int

    def __call__(self, images: Tensor, segmentation: Tensor | None = None) -> Tensor: ...


def _check_images(images: Tensor) -> None:
    if images.dim() != 4 or images.shape[-1] != 3 or not images.is_floating_point():
        raise ValueError(f"images: expected float [V, H, W, 3], got {images.dtype} {list(images.shape)}")


class SegmentationEmbeddingTeacher:
    """Offline stand-in teacher: a fixed random unit embedding per segmentation id.

    Not RADIO and not learned: two pixels get the same target iff they show the same object id.
    Embeddings are a pure function of (seed, id), so they agree across scenes, runs and devices.

    Args:
        dim: feature dimension.
        seed: base seed of the embeddings.
        background_ids: ids mapped to the zero vector (default: Newton's 0xFFFFFFFF and -1).
    """

    def __init__(self, dim: int = 64, seed: int = 0, background_ids: tuple[int, ...] = (BACKGROUND_ID, -1)):
        if dim < 1:
            raise ValueError(f"dim: expected a positive int, got {dim}")
        self.dim, self.seed, self.background_ids = dim, seed, tuple(background_ids)
        self._table: dict[int, Tensor] = {}

    def embedding(self, object_id: int) -> Tensor:
        """[dim] float32 unit vector of one id (zeros for background ids)."""
        if object_id in self.background_ids:
            return torch.zeros(self.dim)
        if object_id not in self._table:
            gen = torch.Generator().manual_seed((self.seed * 1_000_003 + object_id) % (2 ** 63))
            v = torch.randn(self.dim, generator=gen)
            self._table[object_id] = v / v.norm()
        return self._table[object_id]

    def __call__(self, images: Tensor | None, segmentation: Tensor | None = None) -> Tensor:
        """segmentation [V, H, W] integer ids -> [V, H, W, dim] float (images are ignored, may be None)."""
        if segmentation is None:
            raise ValueError("segmentation: SegmentationEmbeddingTeacher needs the simulator's [V, H, W] ids")
        if segmentation.dim() != 3 or segmentation.dtype.is_floating_point:
            raise ValueError(f"segmentation: expected integer [V, H, W], got {segmentation.dtype} "
                             f"{list(segmentation.shape)}")
        ids, inverse = torch.unique(segmentation.long(), return_inverse=True)
        table = torch.stack([self.embedding(int(i)) for i in ids.tolist()])
        dtype = images.dtype if images is not None and images.is_floating_point() else torch.float32
        return table.to(device=segmentation.device, dtype=dtype)[inverse]


class ModuleTeacher(nn.Module):
    """Wrap any image network as a teacher: normalise, resize, run, upsample to the view size.

    Args:
        net: maps [V, 3, h, w] to [V, dim, h', w'] (a dense feature map, e.g. RADIO's spatial features).
        dim: its output channels.
        input_size: (h, w) the network expects, or None to feed the views at their size.
        mean, std: per-channel input normalisation (ImageNet by default).
    """

    def __init__(self, net: nn.Module, dim: int, input_size: tuple[int, int] | None = None,
                 mean: tuple[float, float, float] = (0.485, 0.456, 0.406),
                 std: tuple[float, float, float] = (0.229, 0.224, 0.225)):
        super().__init__()
        self.net, self.dim, self.input_size = net, dim, input_size
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1))
        self.train(False)

    def train(self, mode: bool = True) -> "ModuleTeacher":
        """The wrapped network stays in eval mode: a teacher is frozen."""
        self.training = mode
        try:
            self.net.eval()
        except NotImplementedError:  # torch.export programs fix their mode at export time
            pass
        return self

    @torch.no_grad()
    def forward(self, images: Tensor, segmentation: Tensor | None = None) -> Tensor:
        """images [V, H, W, 3] in [0, 1] -> [V, H, W, dim]."""
        _check_images(images)
        h, w = images.shape[1:3]
        x = (images.permute(0, 3, 1, 2) - self.mean) / self.std
        if self.input_size is not None:
            x = F.interpolate(x, size=self.input_size, mode="bilinear", align_corners=False)
        feat = self.net(x)
        if feat.dim() != 4 or feat.shape[1] != self.dim:
            raise ValueError(f"net: expected output [V, {self.dim}, h, w], got {list(feat.shape)}")
        feat = F.interpolate(feat, size=(h, w), mode="bilinear", align_corners=False)
        return feat.permute(0, 2, 3, 1).contiguous()


def load_teacher(spec: str, dim: int = 64, net: nn.Module | None = None, **kwargs) -> SemanticTeacher:
    """Build a teacher from a spec string.

    - "segmentation": `SegmentationEmbeddingTeacher(dim, **kwargs)`, the offline default.
    - a local checkpoint of a network mapping [V, 3, h, w] to [V, dim, h', w'], wrapped in
      `ModuleTeacher(net, dim, **kwargs)`:
        * with `net` (the architecture, e.g. RADIO or DINOv2 built from its own package): a
          state dict in ``.safetensors`` or ``.pt`` / ``.pth`` (loaded with weights_only=True);
        * without `net`: a ``.pt2`` program saved by `torch.export.save`, or a TorchScript file
          (``.pt`` / ``.ts`` / ``.pth``, `torch.jit.save`).
    """
    if spec == "segmentation":
        return SegmentationEmbeddingTeacher(dim, **kwargs)
    path = Path(spec)
    if not path.is_file():
        raise ValueError(f"spec: expected 'segmentation' or a local checkpoint file, got {spec!r}")
    if net is not None:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file
            state = load_file(str(path))
        else:
            state = torch.load(str(path), map_location="cpu", weights_only=True)
        net.load_state_dict(state)
    elif path.suffix == ".pt2":
        net = torch.export.load(str(path)).module()
    else:
        net = torch.jit.load(str(path), map_location="cpu")
    return ModuleTeacher(net, dim, **kwargs)
