"""Named model configs (Pointcept-style registry) and `build_model`.

    build_model("tiny")                               CPU-sized, for tests and laptops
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


@register_config("tiny")
def _tiny() -> ModelConfig:
    backbone = PTv3Config(
        stride=(2, 2, 2), enc_depths=(1, 1, 1, 1), enc_channels=(16, 32, 64, 128),
        enc_num_head=(1, 2, 4, 8), enc_patch_size=(128, 128, 128, 128),
        dec_depths=(1, 1, 1), dec_channels=(32, 32, 64), dec_num_head=(2, 2, 4),
        dec_patch_size=(128, 128, 128), mlp_ratio=2.0, drop_path=0.0, stem_kernel=3, grid_size=0.02)
    return ModelConfig(backbone=backbone, latent_dim=32, semantic_dim=64, head_hidden=32)


@register_config("small")
def _small() -> ModelConfig:
    backbone = PTv3Config(
        stride=(2, 2, 2), enc_depths=(2, 2, 2, 2), enc_channels=(32, 64, 128, 256),
        enc_num_head=(2, 4, 8, 16), enc_patch_size=(256, 256, 256, 256),
        dec_depths=(1, 1, 1), dec_channels=(64, 64, 128), dec_num_head=(4, 4, 8),
        dec_patch_size=(256, 256, 256), mlp_ratio=4.0, drop_path=0.1, stem_kernel=5, grid_size=0.01)
    return ModelConfig(backbone=backbone, latent_dim=64, semantic_dim=64, head_hidden=64)


@register_config("base")
def _base() -> ModelConfig:
    return ModelConfig(backbone=PTv3Config(), latent_dim=64, semantic_dim=64, head_hidden=128)
