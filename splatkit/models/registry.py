"""Named model configs (Pointcept-style registry) and `build_model`.

    build_model("tiny")                               CPU-sized, for tests and laptops
    build_model("tiny_fine")                          tiny with one pooling stage fewer: ~4x the latent points
    build_model("small")                              a few minutes per epoch on a GPU
    build_model("base")                               Pointcept's PT-v3m1 base backbone
    build_model("tiny", plvae=False)                  ablation: no PL-VAE
    build_model("tiny", reasoned_geometry=False)      ablation: fixed Gaussians instead of G_theta
    build_model("tiny", splat_color=True)             ablation: colour + feature splatting
    build_model("tiny", grid_size=0.03, latent_dim=16)  any ModelConfig or PTv3Config field
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from .model import ModelConfig, StructuralLatentModel
from .ptv3 import PTv3Config

_CONFIGS: dict[str, Callable[[], ModelConfig]] = {}


def register_config(name: str) -> Callable[[Callable[[], ModelConfig]], Callable[[], ModelConfig]]:
    """Decorator registering a zero-argument factory of a `ModelConfig` under `name`."""
    def wrap(fn: Callable[[], ModelConfig]) -> Callable[[], ModelConfig]:
        if name in _CONFIGS:
            raise ValueError(f"name: config {name!r} is already registered")
        _CONFIGS[name] = fn
        return fn
    return wrap


def available_configs() -> tuple[str, ...]:
    return tuple(_CONFIGS)


def model_config(name: str = "tiny", **overrides) -> ModelConfig:
    """The named config with `overrides` applied (ModelConfig fields, or PTv3Config fields for the backbone)."""
    if name not in _CONFIGS:
        raise ValueError(f"name: expected one of {available_configs()}, got {name!r}")
    cfg = _CONFIGS[name]()
    model_fields = {f.name for f in dataclasses.fields(ModelConfig)}
    backbone_fields = {f.name for f in dataclasses.fields(PTv3Config)}
    top = {k: v for k, v in overrides.items() if k in model_fields}
    back = {k: v for k, v in overrides.items() if k in backbone_fields}
    unknown = set(overrides) - set(top) - set(back)
    if unknown:
        raise ValueError(f"overrides: unknown fields {sorted(unknown)}")
    cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, **back), **top)
    cfg.backbone.validate()
    return cfg


def build_model(name: str = "tiny", **overrides) -> StructuralLatentModel:
    """Build `StructuralLatentModel` from a named config (see the module docstring)."""
    return StructuralLatentModel(model_config(name, **overrides))


def _backbone(width: int, stages: int, enc_depth: int, dec_depth: int, patch: int, **kw) -> PTv3Config:
    """A U-Net PTv3 with channels doubling per stage from ``width``, one head per 16 channels,
    one patch size, and a decoder that mirrors the encoder (its top stage as wide as stage 1)."""
    enc = tuple(width * 2**s for s in range(stages))
    dec = (enc[1],) + enc[1:-1]
    return PTv3Config(
        stride=(2,) * (stages - 1), enc_depths=(enc_depth,) * stages, enc_channels=enc,
        enc_num_head=tuple(c // 16 for c in enc), enc_patch_size=(patch,) * stages,
        dec_depths=(dec_depth,) * (stages - 1), dec_channels=dec, dec_num_head=tuple(c // 16 for c in dec),
        dec_patch_size=(patch,) * (stages - 1), **kw)


@register_config("tiny")
def _tiny() -> ModelConfig:
    backbone = _backbone(16, 4, 1, 1, 128, mlp_ratio=2.0, drop_path=0.0, stem_kernel=3, grid_size=0.02)
    return ModelConfig(backbone=backbone, latent_dim=32, semantic_dim=64, head_hidden=32)


@register_config("tiny_fine")
def _tiny_fine() -> ModelConfig:
    backbone = _backbone(16, 3, 1, 1, 128, mlp_ratio=2.0, drop_path=0.0, stem_kernel=3, grid_size=0.02)
    return ModelConfig(backbone=backbone, latent_dim=32, semantic_dim=64, head_hidden=32)


@register_config("small")
def _small() -> ModelConfig:
    backbone = _backbone(32, 4, 2, 1, 256, mlp_ratio=4.0, drop_path=0.1, stem_kernel=5, grid_size=0.01)
    return ModelConfig(backbone=backbone, latent_dim=64, semantic_dim=64, head_hidden=64)


@register_config("base")
def _base() -> ModelConfig:
    return ModelConfig(backbone=PTv3Config(), latent_dim=64, semantic_dim=64, head_hidden=128)
