"""Model zoo: PTv3 U-Net, PL-VAE, geometric reasoning, heads and losses.

    from splatkit.models import build_model, total_loss
    model = build_model("tiny")                       # or "small", "base"; ablation switches as kwargs
    out = model({"coord": xyz, "color": rgb})         # P_dense in out["feat"], z_vae in out["z_f"/"z_p"]
"""

from .heads import ColorHead, ReconstructionHead, RenderHeads
from .losses import (AnnealSchedule, kl_loss, kl_per_dim, kl_standard_normal, recon_loss, render_loss, total_loss,
                     vae_loss)
from .model import ModelConfig, StructuralLatentModel
from .plvae import PLVAE
from .point import Point, grid_sample, normalize_coords
from .ptv3 import PTv3Config, PTv3Decoder, PTv3Encoder
from .reasoning import Gaussians, GeometricReasoning
from .registry import available_configs, build_model, model_config, register_config
from .serialization import ORDERS, serialize
from .sparse_conv import SubMConv3d, neighbor_table, submanifold_conv
from .teacher import (ClassEmbeddingTeacher, ModuleTeacher, PretrainedCNNTeacher, SegmentationEmbeddingTeacher,
                      SemanticTeacher, load_teacher)

__all__ = [
    "AnnealSchedule", "ClassEmbeddingTeacher", "ColorHead", "Gaussians", "GeometricReasoning", "ModelConfig", "ModuleTeacher", "ORDERS", "PLVAE", "PTv3Config",
    "PTv3Decoder", "PTv3Encoder", "Point", "PretrainedCNNTeacher", "ReconstructionHead", "RenderHeads",
    "SegmentationEmbeddingTeacher", "SemanticTeacher", "StructuralLatentModel", "SubMConv3d",
    "available_configs", "build_model", "grid_sample", "kl_loss",
    "kl_per_dim", "kl_standard_normal", "load_teacher", "model_config", "neighbor_table", "normalize_coords",
    "recon_loss", "register_config", "render_loss", "serialize", "submanifold_conv", "total_loss",
    "vae_loss",
]
