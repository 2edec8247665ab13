"""End-to-end pretraining: dataset -> PTv3 + PL-VAE -> G_theta -> rasterizer -> heads -> losses.

One step takes a batch of multi-view samples (``splatkit.data.TabletopDataset``), encodes and
decodes the fused input cloud ``P_raw``, turns the dense points into Gaussians with G_theta,
splats the dense features (and depth) into the held-out target views with
``splatkit.rasterization`` and scores the projected RGB / semantic maps and the depth against the
views, plus the reconstruction, VAE and KL terms (``splatkit.models.total_loss``).

Determinism and exact resume: the sample order is a pure function of (seed, step), every random
draw comes from torch's global generator, and checkpoints hold the model, optimiser, scheduler and
RNG states and the loss history. Under ``torchrun`` each rank takes its own samples and draws
from its own random streams (``rank_seed``; rank 0's are a single process's), DDP averages the
gradients with one all-reduce per step, and checkpoints hold every rank's RNG states, so that a
resumed run with the same world size continues exactly.

Resuming (``train(cfg, resume=True)`` with a checkpoint in ``cfg.out_dir``): the settings in
``MODEL_DATA_FIELDS`` must equal the checkpoint's (else ``ValueError`` listing them); the schedule
settings in ``SCHEDULE_FIELDS`` may differ and take effect from the checkpoint's step on (recorded
in ``config.json`` under ``schedule_changes``); ``steps`` below the checkpoint's step is an error.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal, Optional, Sequence

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import save_file
from torch import Tensor, nn

from splatkit.cameras import backproject
from splatkit.models import AnnealSchedule, StructuralLatentModel, build_model, kl_per_dim, total_loss
from splatkit.models.losses import VAE_OMEGA
from splatkit.models.ptv3 import POINT_NORMS
from splatkit.models.teacher import load_teacher
from splatkit.rendering import rasterization


@dataclass
class PretrainConfig:
    """Command-line configurable settings of a pretraining run (see ``examples/pretrain.py``)."""

    data_dir: str = "data/pretrain"
    # the dataset a run builds at data_dir when none is there: frames per bundled scene, views per
    # frame (the first half are inputs, the rest held-out targets) and their size [px]
    scenes: int = 0  # 0: the three bundled scenes; N: N scenes drawn by the scene generator
    frames: int = 4
    views: int = 6
    width: int = 96
    height: int = 72
    out_dir: str = "runs/pretrain"
    model: str = "tiny"
    steps: int = 800
    batch_size: int = 1
    lr: float = 3e-3
    weight_decay: float = 0.01
    warmup_steps: int = 20
    w_start: float = 1.0  # w(t): reconstruction weight, annealed to w_end (paper: 1 -> 0.1)
    w_end: float = 0.1
    w_steps: int = 0  # 0: anneal over the whole run
    w_kind: str = "cosine"
    semantic_dim: int = 64
    # the semantic target F^s: "efficientnet-lite0" (ImageNet features, the default), "class" or
    # "segmentation" (embeddings per object class / instance: ablations), or a local checkpoint
    teacher: str = "efficientnet-lite0"
    voxel_size: float = 0.01  # P_raw downsampling (metres)
    max_points: int = 6000  # random subset of P_raw per sample (0: all)
    render_scale: float = 1.0  # render the target views at this fraction of the dataset resolution
    # appearance augmentation: each step recolours its sample (input cloud and views alike) by
    # random rotations about the grey axis of up to this fraction of a half turn and per-channel
    # gains in [1 - x / 2, 1 + x / 2]: one for the whole sample (light_jitter) and one per object
    # (color_jitter); the semantic target sees the original views. 0: off
    light_jitter: float = 0.0
    color_jitter: float = 0.0
    # pose augmentation: each step turns its sample's world (cloud and cameras together) about the
    # vertical axis through the workspace centre by a random angle of up to this fraction of a half
    # turn, so that where a point lies no longer tells which object it is. 0: off
    yaw_jitter: float = 0.0
    plvae: bool = True  # ablation: False removes the PL-VAE
    # decoder levels whose skips carry encoder features (finest first; see PTv3Config.skip_levels):
    # 0 routes everything but the points' positions through the latent
    skip_levels: int = 0
    vae_standardize: bool = True  # the PL-VAE sees P_sparse standardised per channel (ModelConfig)
    vae_grad_to_encoder: bool = True  # L_vae and L_KL train the encoder too (ModelConfig)
    vae_coord_from_position: bool = False  # the PL-VAE decodes P_sparse's coordinates from z^p alone
    detach_vae_target: bool = True  # L_vae reconstructs P_sparse as a fixed target
    kl_weight: float = 1.0  # the paper's L_KL weight
    vae_feat_weight: float = 0.1  # omega_2, the paper's weight of L_vae's feature term (omega_1 = 1)
    # > 0: the PL-VAE also reconstructs each latent point's mean input colour, with this weight
    # (ModelConfig.vae_color; beyond the paper)
    vae_color_weight: float = 1.0
    skip_coords: bool = True  # the positional skips carry absolute coordinates (PTv3Config.skip_coords)
    # > 0: training noise on those absolute coordinates, std in normalised units (PTv3Config.skip_coord_noise)
    skip_coord_noise: float = 0.0
    point_norm: Literal["batch", "layer"] = "layer"  # the U-Net's stem / pooling / unpooling normalisation (PTv3Config.point_norm)
    kl_warmup_steps: int = 0  # the KL weight ramps linearly from 0 over these steps
    kl_free_bits: float = 0.5  # nats per latent dimension the KL leaves free (0: none)
    reasoned_geometry: bool = True  # ablation: False uses opacity 1, scale 0.001, identity rotation
    splat_color: bool = False  # ablation: splat colour beside the features
    seed: int = 0  # the model's initialisation, the sample order and every training draw
    # the simulated data (scene drops, generated scenes): one dataset serves every training seed
    data_seed: int = 0
    device: str = "cpu"
    # "bfloat16": the networks run under bf16 autocast; the rasterizer and the losses stay float32
    precision: str = "float32"
    # torch intra-op threads on CPU. Warp's kernels already use the cores (SPLATKIT_CPU_THREADS);
    # a second OpenMP pool spinning beside them made steps several times slower on 2 cores.
    torch_threads: int = 1
    log_every: int = 10
    image_every: int = 100
    ckpt_every: int = 100
    progress: bool = True

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    def check(self) -> None:
        """Raise ``ValueError`` naming the first setting out of its range."""
        ints = dict(scenes=0, frames=1, views=2, width=1, height=1, steps=1, batch_size=1, semantic_dim=1, warmup_steps=0, w_steps=0, max_points=0, log_every=1,
                    image_every=0, ckpt_every=1, skip_levels=0, kl_warmup_steps=0, seed=0, data_seed=0)
        for name, lo in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")
        for name in ("lr", "weight_decay", "render_scale", "w_start", "w_end", "kl_weight", "kl_free_bits",
                     "vae_feat_weight", "vae_color_weight", "light_jitter", "color_jitter", "yaw_jitter", "skip_coord_noise"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        for name, ok in (("lr", self.lr > 0), ("render_scale", self.render_scale > 0)):
            if not ok:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        for name in ("light_jitter", "color_jitter", "yaw_jitter"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: expected a value in [0, 1], got {getattr(self, name)!r}")
        for name in ("weight_decay", "kl_weight", "kl_free_bits", "vae_feat_weight", "vae_color_weight", "skip_coord_noise"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)!r}")
        if self.point_norm not in POINT_NORMS:
            raise ValueError(f"point_norm: expected one of {POINT_NORMS}, got {self.point_norm!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision: expected one of {PRECISIONS}, got {self.precision!r}")

    def kl_at(self, step: int) -> float:
        """The KL weight at ``step`` (the warm-up ramp, then ``kl_weight``)."""
        if self.kl_warmup_steps <= 0:
            return self.kl_weight
        return self.kl_weight * min(1.0, step / self.kl_warmup_steps)


PRECISIONS = ("float32", "bfloat16")

#: settings that define the network or the samples it trains on: a resume must use the checkpoint's
MODEL_DATA_FIELDS = ("scenes", "frames", "views", "width", "height", "model", "semantic_dim", "teacher", "plvae", "reasoned_geometry", "splat_color", "seed", "data_seed", "batch_size",
                     "voxel_size", "max_points", "render_scale", "light_jitter", "color_jitter", "yaw_jitter", "skip_levels", "vae_standardize", "vae_grad_to_encoder", "vae_coord_from_position", "detach_vae_target", "kl_free_bits", "vae_color_weight", "skip_coords", "skip_coord_noise", "point_norm")
#: settings of the lr and loss-weight schedules: a resume that changes them follows the new values
#: from the checkpoint's step on
SCHEDULE_FIELDS = ("steps", "lr", "weight_decay", "warmup_steps", "w_start", "w_end", "w_steps", "w_kind",
                   "kl_weight", "kl_warmup_steps", "vae_feat_weight")


def _float(d: dict) -> dict:
    """The floating tensors of ``d`` in float32 (what bf16 autocast made bf16), the rest as is."""
    return {k: (v.float() if isinstance(v, Tensor) and v.is_floating_point() else v) for k, v in d.items()}


def model_from_config(cfg: PretrainConfig) -> StructuralLatentModel:
    """The network a pretraining run with ``cfg`` trains, at its random initialisation (torch's
    global generator). Downstream arms without pretraining build theirs here too, so that they share
    the pretrained arms' architecture (normalisation, skips, PL-VAE options)."""
    return build_model(cfg.model, plvae=cfg.plvae, splat_color=cfg.splat_color,
                       reasoned_geometry=cfg.reasoned_geometry, semantic_dim=cfg.semantic_dim,
                       skip_levels=cfg.skip_levels, vae_standardize=cfg.vae_standardize,
                       vae_grad_to_encoder=cfg.vae_grad_to_encoder,
                       vae_coord_from_position=cfg.vae_coord_from_position,
                       vae_color=cfg.vae_color_weight > 0, skip_coords=cfg.skip_coords,
                       skip_coord_noise=cfg.skip_coord_noise, point_norm=cfg.point_norm)


class Pretrainer(nn.Module):
    """The trainable parts of the pipeline in one module (so DDP sees every parameter)."""

    def __init__(self, cfg: PretrainConfig):
        super().__init__()
        self.cfg = cfg
        self.model = model_from_config(cfg)
        self.reasoning = self.model.build_reasoning()
        self.teacher = make_teacher(cfg.teacher, cfg.semantic_dim, cfg.seed)

    def forward(self, samples: dict[str, Tensor] | Sequence[dict[str, Tensor]], w: float,
                kl_weight: Optional[float] = None, latent: str = "posterior") -> tuple[dict[str, Tensor], Any]:
        """Losses and renders of one sample (a ``TabletopDataset`` item, tensors on the device) or
        of a list of samples.

        A list runs the networks (encoder, PL-VAE, decoder, G_theta) once over all its clouds as
        one batch, then renders each sample's held-out views in one call and scores each sample
        alone; the losses are the mean of the samples' losses, the renders a list with one dict
        per sample (for a sample dict: its dict). A batch holds every cloud's activations at once,
        so its memory grows with its size. ``kl_weight`` defaults to the config's;
        ``latent="prior"`` decodes z ~ N(0, I) instead of the posterior (see
        ``StructuralLatentModel.forward``)."""
        batch = [samples] if isinstance(samples, dict) else list(samples)
        if not batch or not all(isinstance(s, dict) for s in batch):
            raise ValueError("samples: expected a sample dict or a non-empty list of them")
        counts = [int(s["points"].shape[0]) for s in batch]
        if min(counts) < 1:
            raise ValueError(f"samples: sample {counts.index(min(counts))} has no points")
        points, colors = torch.cat([s["points"] for s in batch]), torch.cat([s["colors"] for s in batch])
        inputs, offsets = {"coord": points, "color": colors}, None
        if len(batch) > 1:  # (one cloud: G_theta's one-cloud path)
            offsets = torch.tensor(counts, device=points.device).cumsum(0)
            inputs["offset"] = offsets
        dev = points.device.type
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=self.cfg.precision == "bfloat16"):
            out = self.model(inputs, latent=latent)
            g = self.reasoning(points, out["feat"].float(), offsets)
        gaussians = [dict(zip(g._fields, part)) for part in zip(*(v.float().split(counts) for v in g))]
        results = [self._render_and_score(s, o, gs, w, kl_weight, dev)
                   for s, o, gs in zip(batch, self.model.split(_float(out), counts), gaussians, strict=True)]
        losses = {k: torch.stack([r[0][k] for r in results]).mean() for k in results[0][0]}
        renders = [r[1] for r in results]
        return losses, renders[0] if isinstance(samples, dict) else renders

    def _render_and_score(self, sample: dict[str, Tensor], out: dict[str, Tensor], gaussians: dict[str, Tensor],
                          w: float, kl_weight: Optional[float], dev: str) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """One sample's held-out views rendered from its Gaussians (means, quats, scales,
        opacities), and its losses."""
        views = sample["target_views"]
        Ks, viewmats = sample["Ks"][views], sample["viewmats"][views]
        H, W = sample["depths"].shape[-2:]
        h, w_px = max(1, round(H * self.cfg.render_scale)), max(1, round(W * self.cfg.render_scale))
        Ks = Ks_at(Ks, (H, W), (h, w_px))
        feats, alphas, _ = rasterization(**gaussians, colors=out["splat_feat"], viewmats=viewmats, Ks=Ks, width=w_px,
                                         height=h, render_mode="RGB+ED", packed=False)
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=self.cfg.precision == "bfloat16"):
            heads = self.model.render_heads(feats[..., :-1])
        renders = _float({"rgb": heads["rgb"], "semantic": heads["semantic"], "depth": feats[..., -1],
                          "feat": feats[..., :-1], "alpha": alphas[..., 0]})
        targets = self.targets(sample, views, (h, w_px), Ks, viewmats)
        losses = total_loss(out, renders, targets, w, kl_weight=self.cfg.kl_weight if kl_weight is None else kl_weight,
                            kl_free_bits=self.cfg.kl_free_bits, detach_vae_target=self.cfg.detach_vae_target,
                            omega=(VAE_OMEGA[0], self.cfg.vae_feat_weight), vae_color_weight=self.cfg.vae_color_weight)
        return losses, {**renders, **{f"gt_{k}": v for k, v in targets.items()}, "latent": out}

    def targets(self, sample: dict[str, Tensor], views: Tensor, size: tuple[int, int], Ks: Tensor,
                viewmats: Tensor) -> dict[str, Tensor]:
        """GT rgb / depth / teacher semantics of the target views at ``size`` (H, W); ``Ks`` are
        the intrinsics at that size."""
        rgb = sample["images"][views]
        teacher_rgb = sample.get("teacher_images", sample["images"])[views]
        depth = sample["depths"][views]
        seg = sample["segmentation"][views]
        if tuple(depth.shape[-2:]) != size:
            # Nearest for depth and ids (no mixing across edges), area for colour.
            rgb = torch.nn.functional.interpolate(rgb.permute(0, 3, 1, 2), size=size, mode="area").permute(0, 2, 3, 1)
            teacher_rgb = torch.nn.functional.interpolate(teacher_rgb.permute(0, 3, 1, 2), size=size,
                                                          mode="area").permute(0, 2, 3, 1)
            depth = torch.nn.functional.interpolate(depth[:, None], size=size, mode="nearest")[:, 0]
            seg = torch.nn.functional.interpolate(seg[:, None].float(), size=size, mode="nearest")[:, 0].long()
        semantic = self.teacher(teacher_rgb, seg, instance_classes=sample.get("instance_classes"))
        if "world_motion" in sample:  # (the workspace box is in the frame before jitter_pose)
            viewmats = viewmats @ sample["world_motion"]
        return {"rgb": rgb, "depth": depth, "semantic": semantic,
                "depth_valid": in_workspace(depth, Ks, viewmats, sample["workspace"])}


#: views whose teacher features a CNN teacher keeps (the target views of a dataset repeat every epoch)
TEACHER_CACHE_VIEWS = 1024


def make_teacher(spec: str, dim: int, seed: int):
    """The semantic teacher of a run (see ``PretrainConfig.teacher`` and ``models.load_teacher``)."""
    if spec == "efficientnet-lite0":
        return load_teacher(spec, dim=dim, cache_size=TEACHER_CACHE_VIEWS)
    if spec in ("class", "segmentation"):
        return load_teacher(spec, dim=dim, seed=seed)
    return load_teacher(spec, dim=dim)


def Ks_at(Ks: Tensor, size: tuple[int, int], new_size: tuple[int, int]) -> Tensor:
    """Intrinsics [..., 3, 3] of images resized from ``size`` to ``new_size`` (both (H, W))."""
    if tuple(size) == tuple(new_size):
        return Ks
    Ks = Ks.clone()
    Ks[..., 0, :] *= new_size[1] / size[1]
    Ks[..., 1, :] *= new_size[0] / size[0]
    return Ks


def in_workspace(depth: Tensor, Ks: Tensor, viewmats: Tensor, workspace: Tensor) -> Tensor:
    """[V, H, W] bool: pixels with depth whose surface point lies in the workspace box [2, 3].

    ``P_raw`` is cropped to the workspace, so nothing can be rendered outside it; depth is supervised
    and scored only inside.
    """
    pts = backproject(depth, Ks, viewmats)  # [V, H*W, 3]
    inside = ((pts >= workspace[0]) & (pts <= workspace[1])).all(-1).reshape(depth.shape)
    return inside & (depth > 0)


# ------------------------------------------------------------------------------------------------
# data order, RNG, checkpoints
# ------------------------------------------------------------------------------------------------


def sample_indices(step: int, batch_size: int, n: int, seed: int, rank: int = 0, world: int = 1) -> list[int]:
    """Dataset indices of one rank's batch at ``step``: epochs are seeded permutations, so the
    order depends only on (seed, step) and a resumed run sees exactly the same samples."""
    per_step = batch_size * world
    first = step * per_step + rank * batch_size
    out = []
    for pos in range(first, first + batch_size):
        epoch, i = divmod(pos, n)
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 100_003 + epoch))
        out.append(int(perm[i]))
    return out


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rank_seed(seed: int, rank: int) -> int:
    """The seed of rank ``rank``'s random streams (VAE noise, shuffles): rank 0 keeps ``seed``
    itself, so a single process draws what it always drew; other ranks get independent streams."""
    if rank == 0:
        return seed
    return int(np.random.SeedSequence([seed, rank]).generate_state(1, dtype=np.uint64)[0] % 2**63)


def _rng_keys(rank: int) -> tuple[str, str, str, str]:
    """Checkpoint keys of one rank's RNG states (torch, CUDA prefix, python, numpy); rank 0's are
    the single-process keys."""
    suffix = "" if rank == 0 else f".rank{rank}"
    return f"rng.torch{suffix}", f"rng.cuda{suffix}", f"rng.python{suffix}", f"rng.numpy{suffix}"


def _rng_state() -> dict[str, Any]:
    """This process's RNG states: torch, CUDA (every initialised device), python, numpy."""
    st: dict[str, Any] = {"torch": torch.get_rng_state(), "python": random.getstate(), "numpy": np.random.get_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # device draws (VAE noise, shuffles)
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _flatten_optimizer(state: dict) -> tuple[dict[str, Tensor], dict]:
    tensors, meta = {}, {"param_groups": state["param_groups"], "state": {}}
    for pid, st in state["state"].items():
        meta["state"][str(pid)] = {}
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                meta["state"][str(pid)][k] = v
    return tensors, meta


def _unflatten_optimizer(tensors: dict[str, Tensor], meta: dict) -> dict:
    state: dict[int, dict[str, Any]] = {int(pid): dict(st) for pid, st in meta["state"].items()}
    for name, t in tensors.items():
        if name.startswith("optim."):
            _, pid, k = name.split(".", 2)
            state.setdefault(int(pid), {})[k] = t
    return {"state": state, "param_groups": meta["param_groups"]}


def _history_tensor(history: list[dict[str, float]]) -> tuple[Tensor, list[str]]:
    keys = sorted({k for h in history for k in h})
    rows = [[float(h.get(k, math.nan)) for k in keys] for h in history]
    return torch.tensor(rows, dtype=torch.float64).reshape(len(history), len(keys)), keys


def save_checkpoint(path: str | os.PathLike, module: Pretrainer, optimizer: torch.optim.Optimizer,
                    scheduler: torch.optim.lr_scheduler.LRScheduler, step: int,
                    history: Optional[list[dict[str, float]]] = None, train_seconds: float = 0.0,
                    schedule_changes: Optional[list[dict]] = None, rng_states: Optional[list[dict]] = None) -> None:
    """safetensors file: weights, optimiser tensors, RNG states, the per-step log ``history`` of
    steps 0..step-1; JSON metadata for the rest.

    ``rng_states`` are every rank's (``_rng_state()``, in rank order; default: this process's
    alone), so that each rank of a resumed run continues its own streams.
    Written to a temporary file and renamed, so a crash never leaves a half-written checkpoint.
    """
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    opt_tensors, opt_meta = _flatten_optimizer(optimizer.state_dict())
    tensors.update(opt_tensors)
    meta = {
        "step": str(step),
        "config": module.cfg.to_json(),
        "optimizer": json.dumps(opt_meta),
        "scheduler": json.dumps(scheduler.state_dict()),
        "train_seconds": repr(float(train_seconds)),
        "schedule_changes": json.dumps(schedule_changes or []),
    }
    for rank, st in enumerate(rng_states if rng_states is not None else [_rng_state()]):
        k_torch, k_cuda, k_py, k_np = _rng_keys(rank)
        tensors[k_torch] = st["torch"]
        for i, c in enumerate(st.get("cuda", [])):
            tensors[f"{k_cuda}.{i}"] = c
        np_state = st["numpy"]
        meta[k_py] = json.dumps(st["python"])
        meta[k_np] = json.dumps([np_state[0], np_state[1].tolist(), *np_state[2:]])
    if history is not None:
        # a tensor, not metadata: the header of a long run's JSON history would outgrow safetensors' limit
        tensors["history"], keys = _history_tensor(history)
        meta["history_keys"] = json.dumps(keys)
    path = Path(path)
    tmp = path.with_suffix(".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, path)


def _read_checkpoint(path: str | os.PathLike, hint: str = "",
                     tensors: bool = True) -> tuple[dict[str, str], dict[str, Tensor]]:
    """(metadata, tensors) of a checkpoint; any unreadable file raises an error naming ``path``."""
    from safetensors import safe_open

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder, expected a checkpoint file (checkpoint.safetensors)")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata()
            data = {k: f.get_tensor(k) for k in f.keys()} if tensors else {}
    except Exception as e:  # safetensors raises its own SafetensorError, or OSError
        raise ValueError(f"{path}: not a readable safetensors checkpoint ({type(e).__name__}: {e}); it may be "
                         f"truncated or corrupt{hint}") from None
    missing = [k for k in ("step", "config", "optimizer", "scheduler") if k not in (meta or {})]
    if missing:
        raise ValueError(f"{path}: not a splatkit pretraining checkpoint (metadata lacks {missing}){hint}")
    return meta, data


def _config_of(meta: dict[str, str], path: Path, hint: str = "") -> PretrainConfig:
    try:
        saved = json.loads(meta["config"])
        names = {f.name for f in dataclasses.fields(PretrainConfig)}
        unknown = sorted(set(saved) - names)
        if unknown:
            raise ValueError(f"unknown settings {unknown}")
        return PretrainConfig(**saved)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: the checkpoint's config is not a PretrainConfig ({e}){hint}") from None


_FRESH_HINT = "; pass --fresh (train(..., resume=False)) to start over, which replaces it"


def load_checkpoint(path: str | os.PathLike, module: Pretrainer, optimizer: Optional[torch.optim.Optimizer] = None,
                    scheduler: Optional[torch.optim.lr_scheduler.LRScheduler] = None, restore_rng: bool = True,
                    rank: int = 0) -> int:
    """Restores what ``save_checkpoint`` wrote; returns the step to continue from. With
    ``restore_rng`` the RNG states are rank ``rank``'s (a checkpoint of a run with fewer ranks
    has none for it: that rank's streams are then seeded from (seed, rank, step)).

    Raises:
        FileNotFoundError, ValueError: naming ``path``, for a missing, truncated or foreign file, or
            weights that do not fit ``module``.
    """
    path = Path(path)
    meta, tensors = _read_checkpoint(path)
    try:
        module.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise ValueError(f"{path}: the checkpoint's weights do not fit this model ({first}); it was written with "
                         f"config {meta['config']}") from None
    if optimizer is not None:
        optimizer.load_state_dict(_unflatten_optimizer(tensors, json.loads(meta["optimizer"])))
    if scheduler is not None:
        scheduler.load_state_dict(json.loads(meta["scheduler"]))
    step = int(meta["step"])
    if restore_rng:
        k_torch, k_cuda, k_py, k_np = _rng_keys(rank)
        if k_torch not in tensors:
            seed_everything(rank_seed(module.cfg.seed * 1_000_003 + step, rank))
            return step
        torch.set_rng_state(tensors[k_torch])
        cuda = [tensors[f"{k_cuda}.{i}"] for i in range(torch.cuda.device_count()) if f"{k_cuda}.{i}" in tensors]
        if cuda and len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)
        py = json.loads(meta[k_py])
        random.setstate((py[0], tuple(py[1]), py[2]))
        npst = json.loads(meta[k_np])
        np.random.set_state((npst[0], np.array(npst[1], dtype=np.uint32), *npst[2:]))
    return step


def config_from_checkpoint(path: str | os.PathLike) -> PretrainConfig:
    """The ``PretrainConfig`` a checkpoint was written with."""
    meta, _ = _read_checkpoint(path, tensors=False)
    return _config_of(meta, Path(path))


@dataclass
class ResumePoint:
    """Where ``train`` continues a run: the checkpoint's step, config, history and the schedule
    settings that change (name -> (checkpoint's value, new value))."""

    step: int = 0
    config: Optional[PretrainConfig] = None
    history: list[dict[str, float]] = field(default_factory=list)
    train_seconds: float = 0.0
    schedule_changes: list[dict] = field(default_factory=list)
    changed: dict[str, tuple[Any, Any]] = field(default_factory=dict)


def resume_point(cfg: PretrainConfig, resume: bool = True) -> ResumePoint:
    """What ``train(cfg, resume=resume)`` would continue from (step 0 without a checkpoint).

    Raises:
        ValueError: the checkpoint in ``cfg.out_dir`` is unreadable, was trained with other
            ``MODEL_DATA_FIELDS`` settings (all differing ones are listed), or has passed ``cfg.steps``.
    """
    ckpt = Path(cfg.out_dir) / "checkpoint.safetensors"
    if not resume or not ckpt.exists():
        return ResumePoint()
    meta, _ = _read_checkpoint(ckpt, _FRESH_HINT, tensors=False)
    saved = _config_of(meta, ckpt, _FRESH_HINT)
    step = int(meta["step"])
    diff = {f.name: (getattr(saved, f.name), getattr(cfg, f.name)) for f in dataclasses.fields(PretrainConfig)
            if getattr(saved, f.name) != getattr(cfg, f.name)}
    bad = [f"{k}: checkpoint {a!r}, asked {b!r}" for k, (a, b) in diff.items() if k in MODEL_DATA_FIELDS]
    if bad:
        raise ValueError(f"{ckpt}: cannot resume a run trained with other model/data settings ({'; '.join(bad)}); "
                         f"use the checkpoint's values, another --out-dir, or --fresh (train(..., resume=False)) "
                         f"to start over in this one")
    if cfg.steps < step:
        raise ValueError(f"steps: {cfg.steps} is below the step {step} of the checkpoint {ckpt}; ask for at least "
                         f"{step} steps to continue the run, or pass --fresh (train(..., resume=False)) to start over")
    point = ResumePoint(step=step, config=saved, changed={k: v for k, v in diff.items() if k in SCHEDULE_FIELDS})
    point.train_seconds = float(meta.get("train_seconds", 0.0))
    point.schedule_changes = json.loads(meta.get("schedule_changes", "[]"))
    if "history_keys" in meta:
        from safetensors import safe_open

        with safe_open(str(ckpt), framework="pt") as f:
            hist = f.get_tensor("history")
        keys = json.loads(meta["history_keys"])
        point.history = [{k: (int(v) if k == "step" else v) for k, v in zip(keys, row) if not math.isnan(v)}
                         for row in hist.tolist()]
    return point


def _apply_schedule(opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LambdaLR, cfg: PretrainConfig) -> None:
    """Make a restored optimiser and scheduler follow ``cfg``'s lr and weight decay (the restored
    state holds the checkpoint's); the lr lambda already reads ``cfg``'s steps and warm-up."""
    for g in opt.param_groups:
        g["initial_lr"] = cfg.lr
        g["weight_decay"] = cfg.weight_decay
    sched.base_lrs = [cfg.lr] * len(opt.param_groups)
    for g, lam in zip(opt.param_groups, sched.lr_lambdas):
        g["lr"] = cfg.lr * lam(sched.last_epoch)
    sched._last_lr = [g["lr"] for g in opt.param_groups]


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".tmp-{path.name}.{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# ------------------------------------------------------------------------------------------------
# the loop
# ------------------------------------------------------------------------------------------------


def to_device(sample: dict, device: torch.device) -> dict:
    """The sample with its tensors moved to ``device``."""
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in sample.items()}


def subsample(sample: dict, max_points: int, generator: torch.Generator) -> dict:
    """A random subset of P_raw (the cloud sizes vary; this bounds the cost of a step)."""
    n = sample["points"].shape[0]
    if max_points <= 0 or n <= max_points:
        return sample
    keep = torch.randperm(n, generator=generator)[:max_points].sort().values
    out = {**sample, "points": sample["points"][keep], "colors": sample["colors"][keep]}
    if "point_instances" in sample:
        out["point_instances"] = sample["point_instances"][keep]
    return out


def _color_transforms(n: int, strength: float, generator: torch.Generator) -> Tensor:
    """[n, 3, 3] random colour transforms: a rotation about the grey axis by an angle in
    [-strength pi, strength pi] times per-channel gains in [1 - strength / 2, 1 + strength / 2]."""
    angle = (torch.rand(n, generator=generator) * 2 - 1) * strength * math.pi
    gains = 1 + (torch.rand(n, 3, generator=generator) - 0.5) * strength
    a = torch.full((3,), 3 ** -0.5)
    cross = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    c, s = torch.cos(angle)[:, None, None], torch.sin(angle)[:, None, None]
    rot = c * torch.eye(3) + s * cross + (1 - c) * torch.outer(a, a)  # Rodrigues
    return gains[:, :, None] * rot


def jitter_colors(sample: dict, light: float, albedo: float, generator: torch.Generator) -> dict:
    """The sample recoloured (``PretrainConfig.light_jitter`` and ``color_jitter``): one random
    colour transform of strength ``light`` for the whole sample composed with one of strength
    ``albedo`` per instance and one for the background, each from :func:`_color_transforms`; the
    same in ``colors`` of P_raw (by ``point_instances``) and in every view's ``images`` (by
    ``segmentation``); values clamped to [0, 1]. The originals are kept as ``teacher_images``.
    Colours therefore cannot be recalled from a scene's geometry: they reach the renders only
    through the latent."""
    if light <= 0 and albedo <= 0:
        return sample
    n_inst = sample["instance_classes"].numel()
    m = _color_transforms(1, light, generator)[0]
    m = m @ _color_transforms(n_inst + 1, albedo, generator) if albedo > 0 else m.expand(n_inst + 1, 3, 3)
    m = m.to(sample["colors"])  # [instances + 1, 3, 3], row 0: background
    out = dict(sample)
    pm = m[sample["point_instances"].clamp_min(-1) + 1]  # [N, 3, 3]
    out["colors"] = torch.einsum("nij,nj->ni", pm, sample["colors"]).clamp(0.0, 1.0)
    vm = m[sample["segmentation"].clamp_min(-1) + 1]  # [V, H, W, 3, 3]
    out["images"] = torch.einsum("...ij,...j->...i", vm, sample["images"]).clamp(0.0, 1.0)
    out["teacher_images"] = sample["images"]
    return out


def jitter_pose(sample: dict, yaw: float, generator: torch.Generator) -> dict:
    """The sample in a world turned about the vertical (z) axis through the workspace centre by an
    angle drawn from [-yaw pi, yaw pi] (``PretrainConfig.yaw_jitter``): P_raw's points and every
    camera move together, so the views, depths and segmentation stay as they are. The motion
    [4, 4] (old world -> new) is kept as ``world_motion``."""
    if yaw <= 0:
        return sample
    angle = float((torch.rand((), generator=generator) * 2 - 1) * yaw * math.pi)
    pts = sample["points"]
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=pts.dtype)
    center = sample["workspace"].to(pts.dtype).mean(0)
    center[2] = 0.0
    motion = torch.eye(4, dtype=sample["viewmats"].dtype)
    motion[:3, :3] = rot.to(motion.dtype)
    motion[:3, 3] = (center - rot @ center).to(motion.dtype)
    out = dict(sample)
    out["points"] = pts @ rot.T + (center - rot @ center)
    out["viewmats"] = sample["viewmats"] @ torch.linalg.inv(motion)
    out["world_motion"] = motion
    return out


def make_optimizer(module: nn.Module, cfg: PretrainConfig):
    opt = torch.optim.AdamW(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def lr_lambda(step: int) -> float:  # linear warm-up, then cosine to 5%
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        t = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps))
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t))

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda)


@dataclass
class TrainResult:
    """What ``train`` did.

    Attributes:
        history: per-step logs of the steps this call trained.
        checkpoint: the checkpoint written, None if no step was trained.
        seconds: wall time of this call's loop.
        start_step: the step this call continued from (0 for a new run).
        run_history: per-step logs of the whole run so far (the checkpoint's and this call's), from
            step 0, or from the first resume of a checkpoint written before checkpoints kept them.
        run_seconds: training wall time of the whole run so far.
        schedule_changes: every resume that changed schedule settings: ``{"step", name: [old, new]}``.
    """

    history: list[dict[str, float]] = field(default_factory=list)
    checkpoint: Optional[str] = None
    seconds: float = 0.0
    start_step: int = 0
    run_history: list[dict[str, float]] = field(default_factory=list)
    run_seconds: float = 0.0
    schedule_changes: list[dict] = field(default_factory=list)


def train(cfg: PretrainConfig, dataset, resume: bool = True, stop_at: Optional[int] = None,
          writer: Any = None) -> TrainResult:
    """Runs (or resumes) pretraining; returns the per-step loss history of this process.

    With ``resume`` and a checkpoint in ``cfg.out_dir`` the run continues from it (see the module
    docstring and ``resume_point`` for what may differ from the checkpoint's config); ``config.json``
    records ``cfg`` and the schedule changes of every resume. A call with nothing left to train
    writes nothing. ``stop_at`` ends the run early at that step (tests use it to simulate an
    interruption).
    """
    cfg.check()
    if len(dataset) < 1:
        raise ValueError("dataset: expected at least one sample")
    point = resume_point(cfg, resume)  # before anything is built or written
    distributed = dist.is_available() and dist.is_initialized()
    rank, world = (dist.get_rank(), dist.get_world_size()) if distributed else (0, 1)
    device = torch.device(cfg.device)
    if distributed and device.type == "cuda":
        torch.cuda.set_device(device)  # (NCCL's object collectives use the current device)
    if device.type == "cpu" and cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    seed_everything(cfg.seed)
    module = Pretrainer(cfg).to(device)  # the same initial weights on every rank (DDP checks them)
    if rank > 0:
        seed_everything(rank_seed(cfg.seed, rank))  # the rank's own VAE noise and shuffles
    opt, sched = make_optimizer(module, cfg)
    out_dir = Path(cfg.out_dir)
    ckpt = out_dir / "checkpoint.safetensors"
    start = 0
    if point.config is not None:
        start = load_checkpoint(ckpt, module, opt, sched, rank=rank)
    end = cfg.steps if stop_at is None else min(cfg.steps, stop_at)
    result = TrainResult(start_step=start, run_history=list(point.history[:start]), run_seconds=point.train_seconds,
                         schedule_changes=list(point.schedule_changes))
    if start >= end:  # nothing to train: leave config.json, checkpoint and logs as they are
        return result
    if point.changed:
        _apply_schedule(opt, sched, cfg)
        result.schedule_changes.append({"step": start, **{k: list(v) for k, v in point.changed.items()}})
        if rank == 0:
            changes = ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in point.changed.items())
            print(f"resuming {ckpt} at step {start} with changed schedule settings: {changes}", flush=True)
    net: nn.Module = module
    if distributed:
        net = nn.parallel.DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)
    schedule = AnnealSchedule(cfg.w_start, cfg.w_end, cfg.w_steps or cfg.steps, cfg.w_kind)
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
        if start == 0:  # a new run: an earlier run's logs and grids in this folder would mix with its own
            import shutil

            for sub in ("tb", "images"):
                shutil.rmtree(out_dir / sub, ignore_errors=True)
        record = {**dataclasses.asdict(cfg), "schedule_changes": result.schedule_changes}
        _write_text_atomic(out_dir / "config.json", json.dumps(record, sort_keys=True))
        if writer is None:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out_dir / "tb"))
    from tqdm import tqdm

    t0 = time.perf_counter()
    bar = tqdm(range(start, end), desc="pretrain", initial=start, total=cfg.steps,
               disable=not (cfg.progress and rank == 0))
    for step in bar:
        tic = time.perf_counter()
        w = schedule(step)
        idx = sample_indices(step, cfg.batch_size, len(dataset), cfg.seed, rank, world)
        gen = torch.Generator().manual_seed(cfg.seed * 7919 + step * 131 + rank)
        opt.zero_grad(set_to_none=True)
        samples = []
        for i in idx:
            sample = subsample(dataset[i], cfg.max_points, gen)
            sample = jitter_pose(jitter_colors(sample, cfg.light_jitter, cfg.color_jitter, gen), cfg.yaw_jitter, gen)
            samples.append(to_device(sample, device))
        # the rank's samples in one batch: one backward, so DDP all-reduces once per step
        losses, renders = net(samples, w, cfg.kl_at(step))
        losses["total"].backward()
        renders = renders[0]
        logs: dict[str, float] = {k: float(v.detach()) for k, v in losses.items()}
        opt.step()
        sched.step()
        logs.update(step=step, w=w, kl_weight=cfg.kl_at(step), lr=sched.get_last_lr()[0],
                    seconds=time.perf_counter() - tic)
        result.history.append(logs)
        result.run_history.append(logs)
        if rank == 0:
            bar.set_postfix(total=f"{logs['total']:.4f}", render=f"{logs['render']:.4f}")
            if step % cfg.log_every == 0 or step == end - 1:
                for k, v in logs.items():
                    if k != "step":
                        writer.add_scalar(f"train/{k}", v, step)
                writer.add_scalar("train/steps_per_s", 1.0 / max(logs["seconds"], 1e-9), step)
            if cfg.image_every and (step % cfg.image_every == 0 or step == end - 1):
                from splatkit.visualize import render_grid

                render_grid(renders, out_dir / "images" / f"step_{step:06d}.png")
                diag = latent_diagnostics(module, dataset, range(min(len(dataset), DIAGNOSTIC_SAMPLES)),
                                          cfg.max_points, seed=cfg.seed)
                for k, v in diag.items():
                    if isinstance(v, (int, float)):
                        writer.add_scalar(f"latent/{k}", v, step)
                if diag:
                    writer.add_histogram("latent/kl_f_per_dim", torch.tensor(diag["latent_kl_f_per_dim"]), step)
        if (step + 1) % cfg.ckpt_every == 0 or step == end - 1:
            states = [_rng_state()]
            if distributed:  # every rank's streams go into rank 0's checkpoint
                states = [None] * world
                dist.all_gather_object(states, _rng_state())
            if rank == 0:
                save_checkpoint(ckpt, module, opt, sched, step + 1, history=result.run_history,
                                train_seconds=point.train_seconds + time.perf_counter() - t0,
                                schedule_changes=result.schedule_changes, rng_states=states)
                result.checkpoint = str(ckpt)
            if distributed:  # no rank goes on (or resumes) before the checkpoint is on disk
                dist.barrier()
    if rank == 0 and writer is not None:
        writer.flush()
    result.seconds = time.perf_counter() - t0
    result.run_seconds = point.train_seconds + result.seconds
    return result


# ------------------------------------------------------------------------------------------------
# evaluation and the representation
# ------------------------------------------------------------------------------------------------


@torch.no_grad()
def evaluate(module: Pretrainer, dataset, indices: Optional[Iterable[int]] = None, max_points: int = 0) -> dict[str, float]:
    """Metrics on the held-out target views, over the pixels whose surface lies in the workspace
    (what the input cloud covers): depth L1 (m), RGB L1, and the RGB L1 of predicting each view's
    mean colour there (the baseline). ``*_all`` variants score every pixel with depth / every pixel."""
    module.eval()
    sums = dict(depth=0.0, rgb=0.0, base=0.0, rgb_all=0.0, base_all=0.0)
    n_valid = n_all = 0
    gen = torch.Generator().manual_seed(0)
    device = next(module.parameters()).device
    for i in (range(len(dataset)) if indices is None else indices):
        sample = to_device(subsample(dataset[i], max_points or module.cfg.max_points, gen), device)
        _, r = module(sample, 0.0)
        valid = r["gt_depth_valid"]
        gt, pred = r["gt_rgb"], r["rgb"]
        sums["depth"] += float((r["depth"] - r["gt_depth"]).abs()[valid].sum())
        sums["rgb"] += float((pred - gt).abs()[valid].sum())
        for v in range(gt.shape[0]):
            m = valid[v]
            if m.any():
                sums["base"] += float((gt[v][m] - gt[v][m].mean(0)).abs().sum())
        sums["rgb_all"] += float((pred - gt).abs().sum())
        sums["base_all"] += float((gt - gt.mean(dim=(1, 2), keepdim=True)).abs().sum())
        n_valid += int(valid.sum())
        n_all += gt.shape[0] * gt.shape[1] * gt.shape[2]
    module.train()
    nv, na = max(n_valid, 1), max(n_all, 1)
    return {"depth_l1_m": sums["depth"] / nv, "rgb_l1": sums["rgb"] / (3 * nv),
            "rgb_l1_mean_color": sums["base"] / (3 * nv), "rgb_l1_all": sums["rgb_all"] / (3 * na),
            "rgb_l1_mean_color_all": sums["base_all"] / (3 * na), "valid_fraction": n_valid / na}


#: samples the periodic latent diagnostics of a run look at (the end of the run looks at all)
DIAGNOSTIC_SAMPLES = 4
#: a latent dimension is active when its posterior mean varies across latent points by more than
#: this (Burda et al. 2016: Var_x E_q[z_d] > 0.01)
ACTIVE_UNIT_VARIANCE = 0.01


@torch.no_grad()
def latent_diagnostics(module: Pretrainer, dataset, indices: Optional[Iterable[int]] = None, max_points: int = 0,
                       seed: int = 0) -> dict[str, Any]:
    """Whether the PL-VAE latent carries the scene, on the held-out target views (eval mode).

    Returns (``{}`` without a PL-VAE):
        latent_active_units_f / _p: dimensions of mu_f [L] / mu_p [3] whose variance across the
            latent points of all samples exceeds :data:`ACTIVE_UNIT_VARIANCE`;
        latent_kl_f / _p: KL(q || N(0, I)) per latent point [nats], summed over dimensions;
        latent_kl_f_per_dim: [L] the same per dimension;
        latent_points: mean latent points M per sample;
        latent_reliance: relative increase of the held-out render loss when z is drawn from the
            prior instead of taken as the posterior mean ((L_prior - L_mu) / L_mu);
        latent_dense_change: how much P_dense moves then (mean |P_dense(prior) - P_dense(mu)| over
            mean |P_dense(mu)|);
        render_loss_mu / render_loss_prior: the two render losses.
    """
    model = module.model
    if model.plvae is None:
        return {}
    module.eval()
    device = next(module.parameters()).device
    gen = torch.Generator().manual_seed(seed)
    mu_f, mu_p, kl_f, kl_p, counts = [], [], [], [], []
    loss_mu = loss_prior = dense_diff = dense_norm = 0.0
    fork_devices = [device] if device.type == "cuda" else []
    idx = list(range(len(dataset)) if indices is None else indices)
    for i in idx:
        sample = to_device(subsample(dataset[i], max_points or module.cfg.max_points, gen), device)
        losses, r = module(sample, 0.0)
        z = r["latent"]
        mu_f.append(z["mu_f"].float().cpu())
        mu_p.append(z["mu_p"].float().cpu())
        kl_f.append(kl_per_dim(z["mu_f"], z["logvar_f"]).float().cpu() * z["mu_f"].shape[0])
        kl_p.append(kl_per_dim(z["mu_p"], z["logvar_p"]).float().cpu() * z["mu_p"].shape[0])
        counts.append(z["mu_f"].shape[0])
        loss_mu += float(losses["render"])
        with torch.random.fork_rng(devices=fork_devices):  # the prior draws leave the caller's RNG as it was
            torch.manual_seed(seed * 1_000_003 + i)
            prior_losses, pr = module(sample, 0.0, latent="prior")
        loss_prior += float(prior_losses["render"])
        dense_diff += float((pr["latent"]["feat"] - z["feat"]).abs().mean())
        dense_norm += float(z["feat"].abs().mean())
    module.train()
    mf, mp = torch.cat(mu_f), torch.cat(mu_p)
    n = max(sum(counts), 1)
    kf, kp = torch.stack(kl_f).sum(0) / n, torch.stack(kl_p).sum(0) / n
    loss_mu, loss_prior = loss_mu / len(idx), loss_prior / len(idx)
    return {
        "latent_active_units_f": int((mf.var(0, unbiased=False) > ACTIVE_UNIT_VARIANCE).sum()),
        "latent_active_units_p": int((mp.var(0, unbiased=False) > ACTIVE_UNIT_VARIANCE).sum()),
        "latent_dim": int(mf.shape[1]),
        "latent_kl_f": float(kf.sum()),
        "latent_kl_p": float(kp.sum()),
        "latent_kl_f_per_dim": [round(float(v), 6) for v in kf],
        "latent_points": sum(counts) / len(idx),
        "latent_reliance": (loss_prior - loss_mu) / max(loss_mu, 1e-12),
        "latent_dense_change": dense_diff / max(dense_norm, 1e-12),
        "render_loss_mu": loss_mu,
        "render_loss_prior": loss_prior,
    }


def load_pretrained(path: str | os.PathLike, device: str = "cpu") -> Pretrainer:
    """The pretrained pipeline from a checkpoint, in eval mode.

    Raises:
        FileNotFoundError, IsADirectoryError, ValueError: naming ``path``, if it is missing, a folder,
            unreadable, or not a checkpoint written by ``train``.
    """
    cfg = config_from_checkpoint(path)
    cfg = dataclasses.replace(cfg, device=device)
    module = Pretrainer(cfg).to(device)
    load_checkpoint(path, module, restore_rng=False)
    return module.eval()


def _check_cloud(points: Tensor, colors: Tensor) -> None:
    """Raise ``ValueError``/``TypeError`` naming ``points`` or ``colors`` unless they are a non-empty,
    finite [N, 3] cloud with colours in [0, 1]."""
    for name, t in (("points", points), ("colors", colors)):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name}: expected a torch.Tensor [N, 3], got {type(t).__name__}")
        if t.dim() != 2 or t.shape[1] != 3 or not t.is_floating_point():
            raise ValueError(f"{name}: expected a float tensor [N, 3], got {t.dtype} {list(t.shape)}")
    n = points.shape[0]
    if n == 0:
        raise ValueError("points: the cloud is empty (N = 0); expected at least one point")
    if colors.shape[0] != n:
        raise ValueError(f"colors: expected [{n}, 3] like points, got {list(colors.shape)}")
    for name, t in (("points", points), ("colors", colors)):
        bad = ~torch.isfinite(t).all(1)
        if bool(bad.any()):
            raise ValueError(f"{name}: {int(bad.sum())} of {n} rows are not finite (NaN or inf), the first is row "
                             f"{int(bad.nonzero()[0, 0])}")
    extent = points.float().amax(0) - points.float().amin(0)  # the model normalises in float32
    if not bool(torch.isfinite(extent).all()):
        raise ValueError(f"points: the cloud's extent overflows float32 (coordinates up to "
                         f"{float(points.abs().max()):g}); expected coordinates in metres")
    lo, hi = float(colors.min()), float(colors.max())
    if lo < -1e-4 or hi > 1.0 + 1e-4:  # a little slack for colours that went through float arithmetic
        hint = " (8-bit colours? divide by 255)" if 1.0 < hi <= 255.0 and lo >= 0.0 else ""
        raise ValueError(f"colors: expected values in [0, 1], got [{lo:g}, {hi:g}]{hint}")


@torch.no_grad()
def encode(module: Pretrainer | nn.Module, points: Tensor, colors: Tensor) -> dict[str, Tensor]:
    """z_vae of a point cloud: z_f [M, L] and z_p [M, 3] (mu in eval mode), with batch/center/scale.

    Args:
        module: a ``Pretrainer`` (``load_pretrained``) or its ``.model``.
        points: [N, 3] world xyz (metres), N >= 1, finite. colors: [N, 3] in [0, 1].

    Raises:
        ValueError: naming ``points`` or ``colors`` for an empty, non-finite or out-of-range cloud,
            or if the encoding is not finite.
    """
    _check_cloud(points, colors)
    model = module.model if isinstance(module, Pretrainer) else module
    z = model.encode({"coord": points, "color": colors})
    for k in ("z_f", "z_p"):
        if not bool(torch.isfinite(z[k]).all()):
            raise ValueError(f"encode: {k} is not finite for this cloud of {points.shape[0]} points "
                             f"(the checkpoint's weights may be diverged)")
    return z
