"""Downstream evaluation of point-cloud encoders: a frozen-encoder probe and a behaviour-cloned policy.

Encoders share one interface, :class:`PointEncoder`: a list of coloured clouds in, padded tokens
out (:class:`Tokens`: features [B, T, C], world positions [B, T, 3] in metres, a validity mask).

    ``z_vae``          the pretrained structural-latent model, frozen: tokens are (mu_f, mu_p)
                       of the PL-VAE (eval mode), mu_p mapped back to world coordinates;
    ``no_plvae``       the no-PL-VAE ablation checkpoint, frozen: P_sparse features and coordinates;
    ``no_geometry``    a checkpoint pretrained with ``--no-reasoned-geometry`` (PL-VAE kept), frozen,
                       tokens as ``z_vae``;
    ``ptv3_scratch``   the same PTv3 encoder randomly initialised and trained with the policy;
    ``pointnet``       a PointNet (shared MLP + max pool) trained with the policy: one global token.
    Controls:
    ``blind``          no observation tokens at all: the policy sees only proprioception;
    ``positions_only`` ``z_vae``'s tokens with every feature set to zero (positions mu_p only);
    ``random_frozen``  the tiny PTv3 + PL-VAE model at its random initialisation, frozen, tokens as
                       ``z_vae`` (what the architecture gives without pretraining).

Probe (:class:`AttentionProbe`): a learned query attends over the frozen tokens and regresses the
active object's position [m], its yaw (as cos/sin of 4 yaw: a box is symmetric under 90 degree
turns; cylinders carry no yaw target) and its class. :func:`probe_baselines` gives the errors of
the predictors that see no tokens (training-mean position, majority class).

Policy (:class:`ACTPolicy`): an ACT-style action-chunking transformer in a small configuration,
without ACT's CVAE latent (deterministic). Encoder input: one low-dimensional token
(proprioception: the paddle pose; the goal is seen only as the marker painted into P_raw) and the
observation tokens (feature projected + a sine embedding of the world position; there may be none);
a decoder of ``chunk`` learned queries predicts the next ``chunk`` actions, normalised by the task's
``max_step``. Training minimises the L1 error of the chunk (ACT's loss) on expert demonstrations;
rollouts execute a temporal ensemble of the overlapping chunks (ACT's exponential weighting).

Statistics for paired comparisons of success bits (every arm rolled out on the same episodes):
:func:`wilson_interval`, :func:`mcnemar_exact`, :func:`majority_mcnemar`, :func:`bootstrap_success`,
:func:`compare_arms` (hierarchical paired bootstrap) and :func:`holm`.

Protocol jobs (:func:`policy_job`, :func:`probe_job`, :func:`expert_job`) and :func:`run_jobs`, which
runs them in this process or in ``spawn``-ed worker processes with identical results.

Everything is seeded and deterministic on CPU (one torch thread is recommended beside Warp).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist
from typing import Callable, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

ENCODER_KINDS: tuple[str, ...] = ("z_vae", "no_plvae", "ptv3_scratch", "pointnet", "blind", "positions_only",
                                  "random_frozen", "no_geometry")
#: kinds read from a pretraining checkpoint -> (the checkpoint's arm, needs a PL-VAE, needs reasoned geometry);
#: ``positions_only`` reads ``z_vae``'s checkpoints
CHECKPOINT_KINDS: dict[str, tuple[str, bool, bool]] = {
    "z_vae": ("z_vae", True, True), "positions_only": ("z_vae", True, True),
    "no_plvae": ("no_plvae", False, True), "no_geometry": ("no_geometry", True, False)}
#: Every arm's runs form a units x policy-seeds grid. A *unit* is what is drawn before the policy:
#: a pretraining checkpoint (pretraining seed) for :data:`CHECKPOINT_KINDS`; for the other kinds an
#: int seed: the encoder's initialisation (``random_frozen``, ``ptv3_scratch``, ``pointnet``) or, for
#: ``blind``, an offset of the policy's training seed (``policy_seed + BLIND_UNIT_STRIDE * unit``) so
#: that its runs are distinct and every arm can have the same number of runs.
BLIND_UNIT_STRIDE = 1000
LOW_DIM = 4  # paddle x, y, cos yaw, sin yaw (the goal is only seen, as the marker in P_raw)
_POS_SCALE = 5.0  # metres -> about unit scale for the low-dimensional input


# ------------------------------------------------------------------------------------------------
# tokens and encoders
# ------------------------------------------------------------------------------------------------


@dataclass
class Tokens:
    """A padded batch of tokens.

    Attributes:
        feat: [B, T, C] float features.
        pos: [B, T, 3] float world positions [m].
        mask: [B, T] bool, True where a token is real.
    """

    feat: Tensor
    pos: Tensor
    mask: Tensor

    def __post_init__(self) -> None:
        B, T = self.mask.shape
        if self.feat.shape[:2] != (B, T) or self.pos.shape != (B, T, 3):
            raise ValueError(f"tokens: feat {tuple(self.feat.shape)}, pos {tuple(self.pos.shape)} and mask {(B, T)} disagree")


def pad_tokens(items: Sequence[tuple[Tensor, Tensor]]) -> Tokens:
    """Pad per-sample ``(feat [T_i, C], pos [T_i, 3])`` into :class:`Tokens` [B, max T_i].

    ``T_i = 0`` is allowed (a sample without tokens, as :class:`BlindEncoder` makes)."""
    if len(items) == 0:
        raise ValueError("items: expected at least one (feat, pos) pair")
    T = max(int(f.shape[0]) for f, _ in items)
    C = int(items[0][0].shape[1])
    B = len(items)
    feat = items[0][0].new_zeros(B, T, C)
    pos = items[0][1].new_zeros(B, T, 3)
    mask = torch.zeros(B, T, dtype=torch.bool, device=feat.device)
    for b, (f, p) in enumerate(items):
        n = int(f.shape[0])
        if f.ndim != 2 or f.shape[1] != C or p.shape != (n, 3):
            raise ValueError(f"items[{b}]: expected feat [T, {C}] and pos [T, 3], got {tuple(f.shape)}, {tuple(p.shape)}")
        feat[b, :n], pos[b, :n], mask[b, :n] = f, p, True
    return Tokens(feat, pos, mask)


def split_tokens(tokens: Tokens) -> list[tuple[Tensor, Tensor]]:
    """Inverse of :func:`pad_tokens`: the real ``(feat [T_i, C], pos [T_i, 3])`` of every sample."""
    n = tokens.mask.sum(1).tolist()
    return [(tokens.feat[b, : n[b]], tokens.pos[b, : n[b]]) for b in range(tokens.mask.shape[0])]


def _check_clouds(clouds: Sequence[tuple[Tensor, Tensor]]) -> None:
    if len(clouds) == 0:
        raise ValueError("clouds: expected at least one (points, colors) pair")
    for i, (p, c) in enumerate(clouds):
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0 or c.shape != p.shape:
            raise ValueError(f"clouds[{i}]: expected points [N>0, 3] and colors [N, 3], got {tuple(p.shape)}, {tuple(c.shape)}")


class PointEncoder(nn.Module):
    """Interface: ``forward(clouds) -> Tokens`` for a list of ``(points [N_i, 3] m, colors [N_i, 3] in [0, 1])``.

    Attributes:
        out_dim: C, the token feature size.
        trainable: whether the policy trains it (False: frozen, tokens can be cached).
    """

    out_dim: int
    trainable: bool


class LatentPointEncoder(PointEncoder):
    """Tokens from a :class:`splatkit.models.StructuralLatentModel`'s ``encode``.

    With the PL-VAE the tokens are (mu_f, mu_p) in eval mode (z samples while training a trainable
    one); without it (ablation, or PTv3 from scratch) they are P_sparse's features and coordinates.
    Positions are mapped back to world metres: ``z_p * scale + center`` of each cloud.

    Args:
        model: the model (its encoder and PL-VAE are used).
        trainable: False freezes it (eval mode, no gradients).
    """

    def __init__(self, model: nn.Module, trainable: bool = False):
        super().__init__()
        self.model = model
        self.trainable = bool(trainable)
        cfg = model.cfg
        self.out_dim = cfg.latent_dim if model.plvae is not None else model.encoder.out_channels
        if not self.trainable:
            self.model.eval()
            for p in self.model.parameters():
                p.requires_grad_(False)

    def train(self, mode: bool = True) -> "LatentPointEncoder":
        super().train(mode)
        if not self.trainable:
            self.model.eval()
        return self

    def forward(self, clouds: Sequence[tuple[Tensor, Tensor]]) -> Tokens:
        _check_clouds(clouds)
        pts = torch.cat([p for p, _ in clouds]).float()
        cols = torch.cat([c for _, c in clouds]).float()
        batch = torch.cat([torch.full((p.shape[0],), i, dtype=torch.long) for i, (p, _) in enumerate(clouds)])
        with torch.set_grad_enabled(self.trainable and torch.is_grad_enabled()):
            z = self.model.encode({"coord": pts, "color": cols, "batch": batch})
            pos = z["z_p"] * z["scale"][z["batch"], None] + z["center"][z["batch"]]
            feat = z["z_f"]
        b = z["batch"]
        order = torch.argsort(b, stable=True)
        counts = torch.bincount(b, minlength=len(clouds)).tolist()
        return pad_tokens(list(zip(feat[order].split(counts), pos[order].split(counts))))


class PointNetEncoder(PointEncoder):
    """PointNet baseline: shared MLP on (xyz - centroid, rgb) and a max pool: one global token.

    Args:
        hidden: MLP widths; the last is ``out_dim``.
    """

    def __init__(self, hidden: Sequence[int] = (64, 128, 128)):
        super().__init__()
        layers: list[nn.Module] = []
        d = 6
        for i, h in enumerate(hidden):
            layers.append(nn.Linear(d, h))
            if i < len(hidden) - 1:
                layers += [nn.LayerNorm(h), nn.GELU()]
            d = h
        self.mlp = nn.Sequential(*layers)
        self.out_dim = d
        self.trainable = True

    def forward(self, clouds: Sequence[tuple[Tensor, Tensor]]) -> Tokens:
        _check_clouds(clouds)
        B = len(clouds)
        pts = torch.cat([p for p, _ in clouds]).float()
        cols = torch.cat([c for _, c in clouds]).float()
        counts = torch.tensor([p.shape[0] for p, _ in clouds])
        batch = torch.repeat_interleave(torch.arange(B), counts)
        centroid = torch.zeros(B, 3).index_add_(0, batch, pts) / counts[:, None].float()
        f = self.mlp(torch.cat([(pts - centroid[batch]) * _POS_SCALE, cols * 2.0 - 1.0], dim=1))
        idx = batch[:, None].expand_as(f)
        g = f.new_full((B, f.shape[1]), float("-inf")).scatter_reduce(0, idx, f, "amax", include_self=True)
        return Tokens(g[:, None], centroid[:, None], torch.ones(B, 1, dtype=torch.bool))


class BlindEncoder(PointEncoder):
    """The proprioception-only control: no observation tokens (``T = 0``; ``out_dim`` 1 is nominal).

    :class:`ACTPolicy` then attends over its low-dimensional token alone; the cloud is only
    checked, never read."""

    def __init__(self):
        super().__init__()
        self.out_dim = 1
        self.trainable = False

    def forward(self, clouds: Sequence[tuple[Tensor, Tensor]]) -> Tokens:
        _check_clouds(clouds)
        B = len(clouds)
        return Tokens(torch.zeros(B, 0, 1), torch.zeros(B, 0, 3), torch.zeros(B, 0, dtype=torch.bool))


class PositionsOnlyEncoder(PointEncoder):
    """Another frozen encoder's tokens with every feature set to zero: the positions alone.

    Args:
        inner: a frozen encoder (``z_vae``'s :class:`LatentPointEncoder`).
    """

    def __init__(self, inner: PointEncoder):
        super().__init__()
        if inner.trainable:
            raise ValueError("inner: expected a frozen encoder")
        self.inner = inner
        self.out_dim = inner.out_dim
        self.trainable = False

    def forward(self, clouds: Sequence[tuple[Tensor, Tensor]]) -> Tokens:
        t = self.inner(clouds)
        return Tokens(torch.zeros_like(t.feat), t.pos, t.mask)


def checkpoint_flags(checkpoint: str | Path) -> dict:
    """What a pretraining checkpoint is: ``{"plvae", "reasoned_geometry", "seed", "steps"}`` from its
    config, and ``step``, the step it was saved at (None if its metadata lacks it)."""
    from safetensors import safe_open

    from splatkit.pretrain import config_from_checkpoint

    cfg = config_from_checkpoint(checkpoint)
    with safe_open(str(checkpoint), "pt") as f:
        step = (f.metadata() or {}).get("step")
    return {"plvae": bool(cfg.plvae), "reasoned_geometry": bool(cfg.reasoned_geometry), "seed": int(cfg.seed),
            "steps": int(cfg.steps), "step": None if step is None else int(step)}


def weights_sha1(checkpoint: str | Path) -> str:
    """SHA-1 of what a frozen encoder reads from a pretraining checkpoint: the settings that define
    the network (``splatkit.pretrain.MODEL_DATA_FIELDS``) and the ``model.*`` tensors (name, dtype,
    shape, bytes). The file also holds the wall-clock training time, the optimiser, the RNG states
    and run-only settings (output folder, progress bars), so two identical CPU runs give different
    files but the same weights hash. An unreadable file raises an error naming ``checkpoint``."""
    from safetensors import safe_open

    from splatkit.pretrain import MODEL_DATA_FIELDS, config_from_checkpoint

    cfg = config_from_checkpoint(checkpoint)  # validates the file and its config, naming the path
    h = hashlib.sha1(json.dumps({k: getattr(cfg, k) for k in MODEL_DATA_FIELDS}, sort_keys=True).encode())
    with safe_open(str(checkpoint), "pt") as f:
        for key in sorted(k for k in f.keys() if k.startswith("model.")):
            t = f.get_tensor(key).contiguous()
            h.update(f"{key}|{t.dtype}|{tuple(t.shape)}|".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def make_encoder(kind: str, checkpoint: str | Path | None = None, model: str = "tiny", seed: int = 0) -> PointEncoder:
    """Build an encoder of :data:`ENCODER_KINDS`.

    Args:
        kind: ``z_vae`` / ``positions_only`` / ``no_plvae`` / ``no_geometry`` (need ``checkpoint``: a
            pretraining checkpoint with the PL-VAE and reasoned geometry / the same / without the
            PL-VAE / with the PL-VAE but without reasoned geometry; see :data:`CHECKPOINT_KINDS`),
            ``random_frozen`` (the network a default pretraining run of ``model`` trains, with its
            PL-VAE, random init from ``seed``, frozen), ``ptv3_scratch`` (the same without PL-VAE,
            random init, trainable),
            ``pointnet`` or ``blind``.
        checkpoint: safetensors checkpoint written by :func:`splatkit.pretrain.train`.
        model: model config name for ``ptv3_scratch`` and ``random_frozen``.
        seed: initialisation seed of ``ptv3_scratch``, ``pointnet`` and ``random_frozen``
            (re-seeds torch's global generator).
    """
    if kind not in ENCODER_KINDS:
        raise ValueError(f"kind: expected one of {ENCODER_KINDS}, got {kind!r}")
    if kind in CHECKPOINT_KINDS:
        from splatkit.pretrain import load_pretrained

        if checkpoint is None or not Path(checkpoint).is_file():
            raise ValueError(f"checkpoint: {kind} needs an existing pretraining checkpoint, got {checkpoint!r}")
        module = load_pretrained(checkpoint)
        _, want_vae, want_geo = CHECKPOINT_KINDS[kind]
        has_vae = module.model.plvae is not None
        has_geo = bool(module.model.cfg.reasoned_geometry)
        if has_vae != want_vae:
            raise ValueError(f"checkpoint: {checkpoint} {'has' if has_vae else 'lacks'} a PL-VAE, which {kind} "
                             f"{'must not' if has_vae else 'needs'}")
        if has_geo != want_geo:
            raise ValueError(f"checkpoint: {checkpoint} was pretrained {'with' if has_geo else 'without'} reasoned "
                             f"geometry; {kind} needs one {'without' if has_geo else 'with'} it")
        enc = LatentPointEncoder(module.model, trainable=False)
        return PositionsOnlyEncoder(enc) if kind == "positions_only" else enc
    if kind == "blind":
        return BlindEncoder()
    torch.manual_seed(seed)
    if kind in ("ptv3_scratch", "random_frozen"):
        from splatkit.pretrain import PretrainConfig, model_from_config

        # the architecture a default pretraining run of `model` trains (normalisation, PL-VAE options)
        net = model_from_config(PretrainConfig(model=model, plvae=kind == "random_frozen"))
        return LatentPointEncoder(net, trainable=kind == "ptv3_scratch")
    return PointNetEncoder()


@torch.no_grad()
def encode_all(encoder: PointEncoder, clouds: Sequence[tuple[Tensor, Tensor]], batch_size: int = 16,
               progress: bool = False) -> list[tuple[Tensor, Tensor]]:
    """Tokens of every cloud with the encoder in eval mode: a list of ``(feat [T_i, C], pos [T_i, 3])``."""
    was = encoder.training
    encoder.eval()
    out: list[tuple[Tensor, Tensor]] = []
    for i in tqdm(range(0, len(clouds), batch_size), desc="encode", disable=not progress, leave=False):
        out += [(f.clone(), p.clone()) for f, p in split_tokens(encoder(clouds[i:i + batch_size]))]
    encoder.train(was)
    return out


# ------------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------------


def sine_embedding(pos: Tensor, num_freqs: int = 8, max_wavelength: float = 1.0) -> Tensor:
    """Sine/cosine embedding of positions [..., 3] [m] -> [..., 6 * num_freqs].

    Wavelengths halve from ``max_wavelength`` [m] over ``num_freqs`` octaves.
    """
    if pos.shape[-1] != 3:
        raise ValueError(f"pos: expected [..., 3], got {tuple(pos.shape)}")
    if num_freqs < 1:
        raise ValueError(f"num_freqs: expected >= 1, got {num_freqs}")
    freqs = (2.0 * math.pi / max_wavelength) * (2.0 ** torch.arange(num_freqs, dtype=pos.dtype, device=pos.device))
    x = pos[..., None] * freqs  # [..., 3, F]
    return torch.cat([x.sin(), x.cos()], dim=-1).flatten(-2)


class TokenProjection(nn.Module):
    """feat [B, T, C] and pos [B, T, 3] -> [B, T, d]: LayerNorm + Linear(feat) + Linear(sine(pos))."""

    def __init__(self, in_dim: int, d_model: int, num_freqs: int = 8):
        super().__init__()
        self.num_freqs = num_freqs
        self.norm = nn.LayerNorm(in_dim)
        self.feat = nn.Linear(in_dim, d_model)
        self.pos = nn.Linear(6 * num_freqs, d_model)

    def forward(self, tokens: Tokens) -> Tensor:
        return self.feat(self.norm(tokens.feat)) + self.pos(sine_embedding(tokens.pos, self.num_freqs))


def low_dim_input(proprio: Tensor) -> Tensor:
    """[..., 4] paddle (x [m], y [m], cos yaw, sin yaw) -> [..., 4] scaled policy input.

    The goal is deliberately absent: the policy has to find the goal marker in P_raw.
    """
    if proprio.shape[-1] != 4:
        raise ValueError(f"proprio: expected [..., 4], got {tuple(proprio.shape)}")
    return torch.cat([proprio[..., :2] * _POS_SCALE, proprio[..., 2:]], dim=-1)


# ------------------------------------------------------------------------------------------------
# probe
# ------------------------------------------------------------------------------------------------


class AttentionProbe(nn.Module):
    """Attention-pooled probe: one learned query attends over projected tokens; an MLP reads out
    position [3] (metres), orientation [2] (cos 4 yaw, sin 4 yaw) and class logits [num_classes]."""

    def __init__(self, in_dim: int, num_classes: int = 2, d_model: int = 64, heads: int = 4, num_freqs: int = 8):
        super().__init__()
        self.proj = TokenProjection(in_dim, d_model, num_freqs)
        self.query = nn.Parameter(torch.randn(1, 1, d_model) * 0.02)
        self.attn = nn.MultiheadAttention(d_model, heads, batch_first=True)
        self.mlp = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, d_model), nn.GELU(), nn.Linear(d_model, 5 + num_classes))

    def forward(self, tokens: Tokens) -> dict[str, Tensor]:
        if not bool(tokens.mask.any(1).all()):
            raise ValueError("tokens: every sample needs at least one token (probe_baselines covers the blind case)")
        x = self.proj(tokens)
        pooled, _ = self.attn(self.query.expand(x.shape[0], -1, -1), x, x, key_padding_mask=~tokens.mask)
        out = self.mlp(pooled[:, 0])
        return {"position": out[:, :3] / _POS_SCALE, "orientation": out[:, 3:5], "logits": out[:, 5:]}


def probe_targets(states: Sequence[dict], box_class: int = 0) -> dict[str, Tensor]:
    """Stack object states (``{"position" [3], "yaw", "class"}``) into probe targets.

    Returns: position [B, 3] m, orientation [B, 2] (cos 4 yaw, sin 4 yaw), class [B] int64,
    has_yaw [B] bool (only boxes of class ``box_class`` carry a yaw target).
    """
    pos = torch.tensor(np.array([s["position"] for s in states]), dtype=torch.float32)
    yaw = torch.tensor([float(s["yaw"]) for s in states])
    cls = torch.tensor([int(s["class"]) for s in states], dtype=torch.long)
    return {"position": pos, "orientation": torch.stack([torch.cos(4 * yaw), torch.sin(4 * yaw)], 1),
            "class": cls, "has_yaw": cls == box_class}


def probe_loss(out: dict[str, Tensor], tgt: dict[str, Tensor]) -> Tensor:
    """MSE on position (in scaled units), MSE on orientation (boxes only), cross-entropy on class."""
    l_pos = F.mse_loss(out["position"] * _POS_SCALE, tgt["position"] * _POS_SCALE)
    m = tgt["has_yaw"].float()
    l_ori = (((out["orientation"] - tgt["orientation"]) ** 2).sum(1) * m).sum() / m.sum().clamp_min(1.0)
    return l_pos + l_ori + F.cross_entropy(out["logits"], tgt["class"])


def _subset(t: dict[str, Tensor], idx: Tensor) -> dict[str, Tensor]:
    return {k: v[idx] for k, v in t.items()}


def train_probe(tokens: Sequence[tuple[Tensor, Tensor]], targets: dict[str, Tensor], steps: int = 300,
                batch_size: int = 32, lr: float = 2e-3, seed: int = 0, num_classes: int = 2,
                progress: bool = False) -> tuple[AttentionProbe, list[float]]:
    """Train an :class:`AttentionProbe` on cached frozen-encoder tokens.

    Returns:
        ``(probe in eval mode, per-step losses)``.
    """
    if len(tokens) != targets["class"].shape[0] or len(tokens) == 0:
        raise ValueError(f"targets: expected {len(tokens)} entries, got {targets['class'].shape[0]}")
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps, batch_size: expected >= 1, got {steps}, {batch_size}")
    torch.manual_seed(seed)
    probe = AttentionProbe(int(tokens[0][0].shape[1]), num_classes)
    opt = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=1e-4)
    gen = torch.Generator().manual_seed(seed)
    losses = []
    for _ in tqdm(range(steps), desc="probe", disable=not progress, leave=False):
        idx = torch.randint(len(tokens), (min(batch_size, len(tokens)),), generator=gen)
        loss = probe_loss(probe(pad_tokens([tokens[i] for i in idx.tolist()])), _subset(targets, idx))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    return probe.eval(), losses


@torch.no_grad()
def evaluate_probe(probe: AttentionProbe, tokens: Sequence[tuple[Tensor, Tensor]], targets: dict[str, Tensor]) -> dict[str, float]:
    """Errors of a probe (:func:`probe_errors` of its outputs on ``tokens``)."""
    return probe_errors(probe(pad_tokens(list(tokens))), targets)


def probe_errors(out: dict[str, Tensor], targets: dict[str, Tensor]) -> dict[str, float]:
    """Errors of probe outputs: ``position_mae_m`` (mean Euclidean error [m]), ``xy_mae_m``,
    ``yaw_mae_deg`` (boxes, modulo 90 degrees), ``class_acc``."""
    err = (out["position"] - targets["position"]).norm(dim=1)
    xy = (out["position"][:, :2] - targets["position"][:, :2]).norm(dim=1)
    m = targets["has_yaw"]
    ang_p = torch.atan2(out["orientation"][:, 1], out["orientation"][:, 0])
    ang_t = torch.atan2(targets["orientation"][:, 1], targets["orientation"][:, 0])
    d = torch.remainder(ang_p - ang_t + math.pi, 2 * math.pi) - math.pi
    yaw = (d.abs() / 4.0 * 180.0 / math.pi)[m]
    acc = (out["logits"].argmax(1) == targets["class"]).float().mean()
    return {"position_mae_m": float(err.mean()), "xy_mae_m": float(xy.mean()),
            "yaw_mae_deg": float(yaw.mean()) if yaw.numel() else float("nan"), "class_acc": float(acc)}


def probe_baselines(train: dict[str, Tensor], test: dict[str, Tensor], num_classes: int = 2) -> dict[str, float]:
    """:func:`probe_errors` on ``test`` of the constant predictor fitted on ``train`` (a probe that sees
    no tokens): the training-mean position, the training boxes' mean (cos 4 yaw, sin 4 yaw) direction
    and the training majority class (ties: the lowest class index). Adds ``majority_class``."""
    n = test["class"].shape[0]
    pos = train["position"].mean(0)
    m = train["has_yaw"]
    ori = train["orientation"][m].mean(0) if bool(m.any()) else torch.tensor([1.0, 0.0])
    majority = int(torch.bincount(train["class"], minlength=num_classes).argmax())
    logits = torch.zeros(n, num_classes)
    logits[:, majority] = 1.0
    out = {"position": pos.expand(n, 3), "orientation": ori.expand(n, 2), "logits": logits}
    return {**probe_errors(out, test), "majority_class": majority}


# ------------------------------------------------------------------------------------------------
# policy
# ------------------------------------------------------------------------------------------------


@dataclass
class PolicyConfig:
    """ACT-style policy settings (small).

    Attributes:
        d_model, heads, enc_layers, dec_layers, ffn: transformer sizes.
        chunk: actions predicted per query (ACT's k).
        num_freqs: octaves of the token position embedding.
        ensemble_m: temporal-ensemble weight decay, w_i = exp(-m i) with i = 0 the oldest prediction.
        dropout: transformer dropout.
    """

    d_model: int = 64
    heads: int = 4
    enc_layers: int = 2
    dec_layers: int = 2
    ffn: int = 128
    chunk: int = 4
    num_freqs: int = 8
    ensemble_m: float = 0.1
    dropout: float = 0.0


class ACTPolicy(nn.Module):
    """Action-chunking transformer: [low-dim token, observation tokens] -> encoder -> ``chunk``
    learned queries -> decoder -> actions [B, chunk, 2] (normalised: displacement / max_step).

    Args:
        token_dim: C of the observation tokens.
        cfg: sizes.
    """

    def __init__(self, token_dim: int, cfg: PolicyConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or PolicyConfig()
        d = cfg.d_model
        self.proj = TokenProjection(token_dim, d, cfg.num_freqs)
        self.low = nn.Sequential(nn.Linear(LOW_DIM, d), nn.GELU(), nn.Linear(d, d))
        self.type_embed = nn.Parameter(torch.randn(2, d) * 0.02)  # low-dim token, observation token
        self.encoder = nn.TransformerEncoder(
            nn.TransformerEncoderLayer(d, cfg.heads, cfg.ffn, cfg.dropout, batch_first=True, norm_first=True),
            cfg.enc_layers, enable_nested_tensor=False)
        self.queries = nn.Parameter(torch.randn(cfg.chunk, d) * 0.02)
        self.decoder = nn.TransformerDecoder(
            nn.TransformerDecoderLayer(d, cfg.heads, cfg.ffn, cfg.dropout, batch_first=True, norm_first=True),
            cfg.dec_layers)
        self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 2))

    def forward(self, tokens: Tokens, low: Tensor) -> Tensor:
        """tokens [B, T, C], low [B, 4] (:func:`low_dim_input`) -> actions [B, chunk, 2]."""
        B = tokens.mask.shape[0]
        if low.shape != (B, LOW_DIM):
            raise ValueError(f"low: expected [{B}, {LOW_DIM}], got {tuple(low.shape)}")
        x = torch.cat([(self.low(low) + self.type_embed[0])[:, None], self.proj(tokens) + self.type_embed[1]], 1)
        pad = torch.cat([torch.zeros(B, 1, dtype=torch.bool), ~tokens.mask], 1)
        mem = self.encoder(x, src_key_padding_mask=pad)
        q = self.queries[None].expand(B, -1, -1)
        return self.head(self.decoder(q, mem, memory_key_padding_mask=pad))


# ------------------------------------------------------------------------------------------------
# demonstrations and behaviour cloning
# ------------------------------------------------------------------------------------------------


@dataclass
class DemoSet:
    """Flattened demonstrations: one entry per policy step.

    Attributes:
        clouds: list of (points [N, 3] m, colors [N, 3]).
        low: [S, 4] policy low-dimensional input (:func:`low_dim_input`).
        actions: [S, chunk, 2] normalised future actions (displacement / max_step), zero-padded.
        action_mask: [S, chunk] bool, False past the episode end.
        states: object states per step (probe targets, see :func:`probe_targets`).
        episode: [S] int64 episode index.
    """

    clouds: list[tuple[Tensor, Tensor]]
    low: Tensor
    actions: Tensor
    action_mask: Tensor
    states: list[dict] = field(default_factory=list)
    episode: Tensor | None = None

    def __len__(self) -> int:
        return len(self.clouds)


def collect_demos(task, seeds: Sequence[int], chunk: int, progress: bool = False,
                  obj_classes: Sequence[int | None] | None = None) -> tuple[DemoSet, list[dict]]:
    """Roll out the scripted expert on ``seeds`` and flatten the episodes into a :class:`DemoSet`.

    ``obj_classes`` (one per seed, None: drawn by the seed) forces the active object of each episode.

    Returns:
        ``(demos, per-episode results)`` (results as :func:`splatkit.scenes.push_task.run_episode`,
        without the recorded lists).
    """
    from splatkit.scenes.push_task import run_episode

    if chunk < 1:
        raise ValueError(f"chunk: expected >= 1, got {chunk}")
    seeds = list(seeds)
    classes = [None] * len(seeds) if obj_classes is None else list(obj_classes)
    if len(classes) != len(seeds):
        raise ValueError(f"obj_classes: expected one per seed ({len(seeds)}), got {len(classes)}")
    clouds, low, acts, masks, states, ep, results = [], [], [], [], [], [], []
    scale = 1.0 / task.cfg.max_step
    for e, s in enumerate(tqdm(seeds, desc="demos", disable=not progress, leave=False)):
        r = run_episode(task, int(s), record=True, obj_class=classes[e])
        a = torch.stack(r["actions"]) * scale  # [L, 2]
        L = a.shape[0]
        a_pad = torch.cat([a, a.new_zeros(chunk, 2)])
        for t, obs in enumerate(r["observations"]):
            clouds.append((obs.points, obs.colors))
            low.append(low_dim_input(obs.proprio))
            acts.append(a_pad[t:t + chunk])
            masks.append(torch.arange(t, t + chunk) < L)
            states.append(r["object_states"][t])
            ep.append(e)
        results.append({k: v for k, v in r.items() if k not in ("observations", "actions", "object_states")})
    demos = DemoSet(clouds, torch.stack(low), torch.stack(acts), torch.stack(masks), states, torch.tensor(ep))
    return demos, results


def bc_loss(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Masked L1 over action chunks: pred, target [B, K, 2], mask [B, K]."""
    m = mask.float()[..., None]
    return ((pred - target).abs() * m).sum() / (m.sum() * pred.shape[-1]).clamp_min(1.0)


def train_policy(encoder: PointEncoder, demos: DemoSet, steps: int = 300, batch_size: int = 32, lr: float = 1e-3,
                 encoder_lr: float = 3e-4, seed: int = 0, cfg: PolicyConfig | None = None,
                 cache: list[tuple[Tensor, Tensor]] | None = None, progress: bool = False) -> tuple[ACTPolicy, list[float]]:
    """Behaviour cloning: train an :class:`ACTPolicy` (and a trainable encoder) on ``demos``.

    Frozen encoders are run once (or ``cache`` gives their tokens, as :func:`encode_all`); trainable
    ones are run on every batch and optimised at ``encoder_lr``.

    Returns:
        ``(policy in eval mode, per-step losses)``; the encoder is left in eval mode.
    """
    if len(demos) == 0:
        raise ValueError("demos: expected at least one sample")
    if steps < 1 or batch_size < 1:
        raise ValueError(f"steps, batch_size: expected >= 1, got {steps}, {batch_size}")
    cfg = cfg or PolicyConfig()
    if demos.actions.shape[1] != cfg.chunk:
        raise ValueError(f"demos: chunk {demos.actions.shape[1]} differs from cfg.chunk {cfg.chunk}")
    if not encoder.trainable and cache is None:
        cache = encode_all(encoder, demos.clouds, progress=progress)
    torch.manual_seed(seed)
    policy = ACTPolicy(encoder.out_dim, cfg)
    groups = [{"params": list(policy.parameters()), "lr": lr}]
    if encoder.trainable:
        groups.append({"params": [p for p in encoder.parameters() if p.requires_grad], "lr": encoder_lr})
        encoder.train()
    opt = torch.optim.AdamW(groups, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1.0 + math.cos(math.pi * min(s, steps) / steps)) * 0.95 + 0.05)
    gen = torch.Generator().manual_seed(seed)
    losses = []
    policy.train()
    for _ in tqdm(range(steps), desc="bc", disable=not progress, leave=False):
        idx = torch.randint(len(demos), (min(batch_size, len(demos)),), generator=gen).tolist()
        tokens = encoder([demos.clouds[i] for i in idx]) if encoder.trainable else pad_tokens([cache[i] for i in idx])
        loss = bc_loss(policy(tokens, demos.low[idx]), demos.actions[idx], demos.action_mask[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    encoder.eval()
    return policy.eval(), losses


class PolicyRunner:
    """Closed-loop controller for rollouts: ``runner(obs, task) -> action [2]`` [m].

    Queries the policy every step and executes ACT's temporal ensemble of every chunk that covers the
    current step (weights exp(-m i), i = 0 the oldest). Call ``reset()`` at episode start.
    """

    def __init__(self, encoder: PointEncoder, policy: ACTPolicy, max_step: float):
        self.encoder, self.policy, self.max_step = encoder.eval(), policy.eval(), float(max_step)
        self.reset()

    def reset(self) -> None:
        self.t = 0
        self.history: list[tuple[int, Tensor]] = []  # (step it was predicted at, chunk [K, 2])

    @torch.no_grad()
    def __call__(self, obs, task=None) -> np.ndarray:
        tokens = self.encoder([(obs.points, obs.colors)])
        chunk = self.policy(tokens, low_dim_input(obs.proprio)[None])[0]
        K = chunk.shape[0]
        self.history = [(s, c) for s, c in self.history if self.t - s < K] + [(self.t, chunk)]
        preds = torch.stack([c[self.t - s] for s, c in self.history])  # oldest first
        w = torch.exp(-self.policy.cfg.ensemble_m * torch.arange(len(preds), dtype=preds.dtype))
        a = (preds * w[:, None]).sum(0) / w.sum()
        self.t += 1
        return (a * self.max_step).double().numpy()


def evaluate_policy(task, runner: Callable, seeds: Sequence[int], obj_class: int | None = None,
                    progress: bool = False) -> list[dict]:
    """Seeded rollouts; returns :func:`splatkit.scenes.push_task.run_episode` results per seed."""
    from splatkit.scenes.push_task import run_episode

    return [run_episode(task, int(s), policy=runner, obj_class=obj_class)
            for s in tqdm(list(seeds), desc="rollouts", disable=not progress, leave=False)]


# ------------------------------------------------------------------------------------------------
# aggregate metrics (paper: Mean S.R. and Mean Rank, following VC-1 / PCM)
# ------------------------------------------------------------------------------------------------


def rank_methods(success: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per-task ranks (1 = best, ties share the mean rank) from ``success[method][task]`` rates."""
    methods = list(success)
    tasks = list(next(iter(success.values())))
    if any(set(success[m]) != set(tasks) for m in methods):
        raise ValueError("success: every method needs a rate for every task")
    ranks: dict[str, dict[str, float]] = {m: {} for m in methods}
    for t in tasks:
        for m in methods:
            better = sum(success[o][t] > success[m][t] for o in methods)
            equal = sum(success[o][t] == success[m][t] for o in methods)
            ranks[m][t] = better + (equal + 1) / 2.0
    return ranks


def mean_sr_and_rank(success: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """``{method: {"mean_sr", "mean_rank"}}``: the success rate averaged over tasks, and the rank of
    the method on each task (by success rate) averaged over tasks."""
    ranks = rank_methods(success)
    return {m: {"mean_sr": float(np.mean(list(success[m].values()))), "mean_rank": float(np.mean(list(ranks[m].values())))}
            for m in success}


# ------------------------------------------------------------------------------------------------
# statistics of success bits (paired: every arm is rolled out on the same episodes)
# ------------------------------------------------------------------------------------------------


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion.

    With p = k / n and z the (1 + confidence) / 2 standard-normal quantile (1.959964 at 95 %):
    ``(p + z^2 / 2n -+ z sqrt(p (1 - p) / n + z^2 / 4n^2)) / (1 + z^2 / n)``, i.e. the p0 that the
    score test ``|p - p0| <= z sqrt(p0 (1 - p0) / n)`` accepts; clamped to [0, 1]. It treats the n
    trials as independent: pooled over seeds it is the interval of the trained runs' rate on the
    episode distribution and ignores the variation between seeds (see :func:`bootstrap_success`).
    """
    k, n = int(successes), int(n)
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"successes, n: expected 0 <= successes <= n and n >= 1, got {successes}, {n}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected in (0, 1), got {confidence}")
    z = NormalDist().inv_cdf(0.5 + 0.5 * confidence)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    # the bounds are exactly 0 at k = 0 and 1 at k = n (the float arithmetic leaves ~1e-17)
    return (0.0 if k == 0 else max(0.0, centre - half)), (1.0 if k == n else min(1.0, centre + half))


def mcnemar_exact(a, b) -> dict:
    """Exact two-sided McNemar test of paired binary outcomes ``a`` and ``b`` (same shape, same units).

    n10 = #(a = 1, b = 0), n01 = #(a = 0, b = 1), n = n10 + n01 discordant pairs. Under H0 both
    discordant orders are equally likely, n10 ~ Binomial(n, 1/2), and
    ``p = min(1, 2 P(X <= min(n10, n01)))`` (1 when n = 0), which equals
    ``scipy.stats.binomtest(n10, n, 0.5).pvalue``. Valid for independent pairs only.

    Returns:
        ``{"n10", "n01", "n_pairs", "p_value"}``.
    """
    a = np.asarray(a).astype(bool).ravel()
    b = np.asarray(b).astype(bool).ravel()
    if a.shape != b.shape:
        raise ValueError(f"a, b: expected the same number of pairs, got {a.size} and {b.size}")
    n10, n01 = int((a & ~b).sum()), int((~a & b).sum())
    n = n10 + n01
    tail = sum(math.comb(n, i) for i in range(min(n10, n01) + 1))
    p = 1.0 if n == 0 else min(1.0, 2.0 * tail / 2 ** n)
    return {"n10": n10, "n01": n01, "n_pairs": int(a.size), "p_value": p}


def majority_mcnemar(bits_a: np.ndarray, bits_b: np.ndarray) -> dict:
    """McNemar's exact test (:func:`mcnemar_exact`) on episode-level majority outcomes.

    ``bits_*``: [P, S, T, E] success bits of two arms on the same T x E episodes, with the same
    number of runs P x S (else ``p_value`` is None: a majority of 9 runs and one of 3 differ in
    distribution even when every run has the same success rate). The pairs are the E episode seeds:
    (t, e) and (t', e) are one seed's start, goal and paddle under two tasks, so their outcomes are
    not independent. For every seed an arm's outcome is 1 if more than half of its P x S x T votes
    (runs x tasks) succeed and 0 if fewer than half do; seeds where either arm ties (exactly half)
    are left out (``n_tied``). Call it on ``bits[:, :, t:t + 1]`` for one task. Conditional on the
    trained runs the seeds are independent draws, so the test is exact for "the two arms'
    majority-vote ensembles succeed equally often on the episode distribution". It is conditional on
    the trained runs: when runs vary with their seeds it rejects more often than its level even if
    the two training procedures are equivalent (a different set of seeds gives different
    ensembles), so it is no test of the arms; the bootstrap of :func:`compare_arms` is. Pooling the
    runs' bits as independent pairs would be invalid too (runs of one arm share episodes and seeds),
    hence the majority.
    """
    a, b = _check_bits([bits_a, bits_b])
    if a.shape[0] * a.shape[1] != b.shape[0] * b.shape[1]:
        return {"n10": None, "n01": None, "n_pairs": None, "p_value": None, "n_tied": None,
                "note": f"different numbers of runs ({a.shape[0] * a.shape[1]} vs {b.shape[0] * b.shape[1]})"}
    ma = a.reshape(-1, a.shape[-1]).mean(0)
    mb = b.reshape(-1, b.shape[-1]).mean(0)
    keep = (ma != 0.5) & (mb != 0.5)
    out = mcnemar_exact(ma[keep] > 0.5, mb[keep] > 0.5)
    out["n_tied"] = int((~keep).sum())
    return out


def _check_bits(bits: Sequence[np.ndarray]) -> list[np.ndarray]:
    arrs = [np.asarray(x, dtype=np.float64) for x in bits]
    if not arrs:
        raise ValueError("bits: expected at least one arm")
    for i, x in enumerate(arrs):
        if x.ndim != 4 or min(x.shape) < 1:
            raise ValueError(f"bits[{i}]: expected [P, S, T, E] with every size >= 1, got {x.shape}")
        if not np.isin(x, (0.0, 1.0)).all():
            raise ValueError(f"bits[{i}]: expected 0/1 success bits")
        if x.shape[2:] != arrs[0].shape[2:]:
            raise ValueError(f"bits[{i}]: tasks x episodes {x.shape[2:]} differ from bits[0]'s {arrs[0].shape[2:]}: "
                             "a paired comparison needs the same episodes")
    return arrs


def bootstrap_success(bits: Sequence[np.ndarray], n_boot: int = 10000, seed: int = 0, paired: bool = True,
                      block: int = 500) -> dict[str, np.ndarray]:
    """Hierarchical bootstrap replicates of several arms' success rates.

    Args:
        bits: per arm an array [P, S, T, E] of success bits: P pretraining-level units (pretraining
            seeds, or ``random_frozen``'s init seeds; 1 for an arm without pretraining), S policy
            seeds per unit, T tasks, E episodes per task. All arms share T and E, and (t, e) is the
            same episode for every arm.
        n_boot: replicates.
        seed: numpy generator seed (same seed and inputs, same replicates).
        paired: True: per replicate the episodes are resampled once and shared by all arms (the
            paired design). False: independently per arm (only to show what pairing buys).
        block: replicates drawn at a time (memory); part of the random stream, keep it fixed.

    Each replicate resamples, independently per arm, P units with replacement and, within each drawn
    unit, S policy seeds with replacement (a two-stage nested bootstrap: the same policy seed is a
    different run under every unit), and E episode indices with replacement, the same for every task
    ((t, e) and (t', e) are one episode seed under two tasks: its start, goal and paddle, so their
    outcomes go together). An arm's
    replicate rate on task t is the mean of its bits over the drawn runs x drawn episodes (with
    multiplicity); its overall rate is the mean over tasks. Runs and episodes are crossed (every run
    sees every episode), so this is a pigeonhole bootstrap (Owen 2007): conservative when the seeds
    matter little, and only as good as the few units allow when they matter (see :func:`compare_arms`).

    Returns:
        ``{"task": [n_boot, A, T], "overall": [n_boot, A], "observed_task": [A, T], "observed": [A]}``:
        replicate rates and the plain means of the data.
    """
    arrs = _check_bits(bits)
    if n_boot < 1 or block < 1:
        raise ValueError(f"n_boot, block: expected >= 1, got {n_boot}, {block}")
    T, E = arrs[0].shape[2:]
    rng = np.random.default_rng(seed)
    uniform = np.full(E, 1.0 / E)
    out = np.empty((n_boot, len(arrs), T))
    for b0 in range(0, n_boot, block):
        nb = min(block, n_boot - b0)
        shared = _episode_draws(rng, nb, T, uniform) if paired else None
        for a, x in enumerate(arrs):
            P, S = x.shape[:2]
            c = shared if paired else _episode_draws(rng, nb, T, uniform)
            units = rng.integers(P, size=(nb, P))
            pols = rng.integers(S, size=(nb, P, S))
            runs = (units[:, :, None] * S + pols).reshape(nb, P * S) + (np.arange(nb) * P * S)[:, None]
            w = np.bincount(runs.ravel(), minlength=nb * P * S).reshape(nb, P * S).astype(np.float64)
            succ = np.einsum("rte,bte->brt", x.reshape(P * S, T, E), c)  # successes of each run, drawn episodes
            out[b0:b0 + nb, a] = np.einsum("br,brt->bt", w, succ) / (P * S * E)
    observed_task = np.stack([x.mean(axis=(0, 1, 3)) for x in arrs])
    return {"task": out, "overall": out.mean(2), "observed_task": observed_task, "observed": observed_task.mean(1)}


def _episode_draws(rng: np.random.Generator, nb: int, T: int, uniform: np.ndarray) -> np.ndarray:
    """[nb, T, E] multiplicities of nb episode resamples, one per replicate shared by the T tasks."""
    c = rng.multinomial(uniform.size, uniform, size=nb).astype(np.float64)
    return np.broadcast_to(c[:, None, :], (nb, T, uniform.size))


def _bootstrap_p(d: np.ndarray) -> float:
    n = d.shape[0]
    return float(min(1.0, 2.0 * min(int((d <= 0).sum()) + 1, int((d >= 0).sum()) + 1) / (n + 1)))


def _percentile_ci(d: np.ndarray, confidence: float) -> list[float]:
    lo, hi = np.quantile(d, [0.5 - 0.5 * confidence, 0.5 + 0.5 * confidence])
    return [float(lo), float(hi)]


def compare_arms(bits_a: np.ndarray, bits_b: np.ndarray, n_boot: int = 10000, seed: int = 0,
                 confidence: float = 0.95) -> dict:
    """Paired comparison of arm A with arm B rolled out on the same episodes.

    From the paired replicates d* = rate*(A) - rate*(B) of :func:`bootstrap_success` (pretraining
    units, policy seeds and episodes resampled; the episodes shared by both arms):

    - ``diff``: the observed overall rate of A minus B's (rates: mean over tasks of the mean bit);
    - ``ci``: the percentile interval of d* at ``confidence`` (95 %);
    - ``p_value``: the two-sided bootstrap p of H0 "no difference",
      ``min(1, 2 min(#(d* <= 0) + 1, #(d* >= 0) + 1) / (n_boot + 1))`` (the smallest attainable is
      2 / (n_boot + 1); p < 1 - confidence roughly when 0 lies outside ``ci``);
    - ``task``: the same per task, with that task's :func:`majority_mcnemar`; ``mcnemar``: over
      the episode seeds, each seed's majority over runs and tasks;
    - ``rate_a``, ``rate_b``, ``n_boot``, ``seed``.

    How the bootstrap behaves (simulated: 3 units x 3 policy seeds per arm, 2 x 200 shared episodes
    with logit-normal difficulty, 100-200 studies per row): with no seed effects it is conservative
    (95 % intervals covered the true difference in 100 % of studies; no false positive at p < 0.05,
    where the majority McNemar gave 4 %); with unit and policy-seed effects of 0.3 (logit sd) it
    covered 87-91 % and gave 6 % false positives (McNemar 50 %); with a unit effect of 0.6, 14 %.
    Three units are few for the unit level: its resampling has 10 distinct outcomes, and a
    permutation test over pretraining seeds (20 relabellings of 3 + 3 units) cannot go below a
    two-sided p of 0.1. Read the per-run rates (:func:`summarize_arm`) beside the p-values.
    """
    bits_a, bits_b = _check_bits([bits_a, bits_b])  # arrays: the per-task McNemar slices them
    rep = bootstrap_success([bits_a, bits_b], n_boot=n_boot, seed=seed, paired=True)
    d = rep["overall"][:, 0] - rep["overall"][:, 1]
    dt = rep["task"][:, 0] - rep["task"][:, 1]
    obs, obs_t = rep["observed"], rep["observed_task"]
    return {
        "rate_a": float(obs[0]), "rate_b": float(obs[1]), "diff": float(obs[0] - obs[1]),
        "ci": _percentile_ci(d, confidence), "p_value": _bootstrap_p(d),
        "task": [{"diff": float(obs_t[0, t] - obs_t[1, t]), "ci": _percentile_ci(dt[:, t], confidence),
                  "p_value": _bootstrap_p(dt[:, t]),
                  "mcnemar": majority_mcnemar(bits_a[:, :, t:t + 1], bits_b[:, :, t:t + 1])}
                 for t in range(dt.shape[1])],
        "mcnemar": majority_mcnemar(bits_a, bits_b), "n_boot": int(n_boot), "seed": int(seed),
        "confidence": float(confidence)}


def holm(p_values: Sequence[float], family: int | None = None) -> list[float]:
    """Holm-Bonferroni adjusted p-values (same order as given): with p_(1) <= ... <= p_(m),
    ``adj_(i) = max_{j <= i} min(1, (m - j + 1) p_(j))``. ``family``: the number of hypotheses
    named in advance when only some were tested (the untested count as p = 1, so the adjustment
    stays over the whole family); default ``len(p_values)``."""
    p = np.asarray(p_values, dtype=np.float64)
    n = p.size
    if family is not None:
        if family < n:
            raise ValueError(f"family: expected >= {n} (the p-values given), got {family}")
        p = np.concatenate([p, np.ones(family - n)])
    m = p.size
    order = np.argsort(p, kind="stable")
    adj = np.minimum(1.0, np.maximum.accumulate((m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adj
    return out[:n].tolist()


def summarize_arm(bits: np.ndarray, n_boot: int = 10000, seed: int = 0, confidence: float = 0.95) -> dict:
    """Per task and overall: successes ``k`` of ``n`` bits (runs x episodes), ``rate``, the Wilson
    interval (:func:`wilson_interval`, trials taken as independent) and the hierarchical bootstrap
    percentile interval ``boot_ci`` (:func:`bootstrap_success`, seeds and episodes resampled)."""
    x = _check_bits([bits])[0]
    rep = bootstrap_success([x], n_boot=n_boot, seed=seed)
    P, S, T, E = x.shape

    def one(k: int, n: int, boot: np.ndarray) -> dict:
        return {"k": k, "n": n, "rate": k / n, "wilson": list(wilson_interval(k, n, confidence)),
                "boot_ci": _percentile_ci(boot, confidence)}

    tasks = [one(int(x[:, :, t].sum()), P * S * E, rep["task"][:, 0, t]) for t in range(T)]
    return {"task": tasks, "overall": one(int(x.sum()), P * S * T * E, rep["overall"][:, 0]),
            "run_rates": x.mean(axis=(2, 3)).tolist(), "shape": [P, S, T, E]}


def bits_array(runs: Sequence[dict], tasks: Sequence[str]) -> np.ndarray:
    """Stack one arm's policy-job results (:func:`policy_job`: ``unit``, ``policy_seed``, ``success``)
    into [P, S, T, E] bits: units in order of first appearance, policy seeds sorted, tasks as given.
    Every (unit, policy seed) pair must be present once, with the same episodes per task."""
    units = list(dict.fromkeys(str(r["unit"]) for r in runs))
    seeds = sorted({int(r["policy_seed"]) for r in runs})
    grid: dict[tuple[str, int], dict] = {}
    for r in runs:
        key = (str(r["unit"]), int(r["policy_seed"]))
        if key in grid:
            raise ValueError(f"runs: (unit, policy seed) {key} appears twice")
        grid[key] = r
    missing = [(u, s) for u in units for s in seeds if (u, s) not in grid]
    if missing:
        raise ValueError(f"runs: (unit, policy seed) pairs missing: {missing}")
    E = {len(r["success"][t]) for r in runs for t in tasks}
    if len(E) != 1:
        raise ValueError(f"runs: episodes per task differ between runs or tasks: {sorted(E)}")
    return np.array([[[grid[(u, s)]["success"][t] for t in tasks] for s in seeds] for u in units], dtype=np.float64)


# ------------------------------------------------------------------------------------------------
# protocol jobs, in this process or in worker processes
# ------------------------------------------------------------------------------------------------


def rollout_bits(task, runner: Callable, episode_seeds: Sequence[int], tasks: dict[str, int],
                 progress: bool = False) -> tuple[dict[str, list[int]], dict[str, list[float]]]:
    """Roll ``runner`` out on every episode seed of every task (``{name: forced object class}``):
    ``({task: success bits}, {task: final object-to-goal distances [m]})``, in seed order."""
    success, dist = {}, {}
    for name, c in tasks.items():
        r = evaluate_policy(task, runner, episode_seeds, obj_class=c, progress=progress)
        success[name] = [int(x["success"]) for x in r]
        dist[name] = [float(x["final_distance"]) for x in r]
    return success, dist


def policy_job(task, demos: DemoSet, kind: str, checkpoint: str | None, unit, policy_seed: int,
               episode_seeds: Sequence[int], tasks: dict[str, int], bc_steps: int = 400, batch_size: int = 8,
               lr: float = 1e-3, encoder_lr: float = 3e-4, chunk: int = 4, model: str = "tiny",
               progress: bool = False) -> dict:
    """One run of the protocol: build the encoder, behaviour-clone a policy, roll it out.

    Args:
        kind: encoder kind; ``checkpoint`` for the kinds of :data:`CHECKPOINT_KINDS`.
        unit: the run's unit (see :data:`BLIND_UNIT_STRIDE`): a label of the pretraining seed for
            :data:`CHECKPOINT_KINDS`, else an int: the encoder's init seed (``random_frozen``,
            ``ptv3_scratch``, ``pointnet``) or ``blind``'s training-seed offset.
        policy_seed: the policy's init and batch order (``train_seed`` in the result: ``policy_seed``,
            for ``blind`` ``policy_seed + BLIND_UNIT_STRIDE * unit``).
        episode_seeds, tasks: the rollout episodes (:func:`rollout_bits`), the same for every arm.

    Returns:
        ``{"kind", "checkpoint", "unit", "policy_seed", "success" {task: bits}, "final_distance_m",
        "bc_loss_first10", "bc_loss_last10", "timing" {"build_s", "encode_demos_s", "bc_s",
        "rollout_s", "episodes"}}``.
    """
    t0 = time.perf_counter()
    enc = make_encoder(kind, checkpoint, model=model, seed=0 if kind in CHECKPOINT_KINDS else int(unit))
    train_seed = int(policy_seed) + (BLIND_UNIT_STRIDE * int(unit) if kind == "blind" else 0)
    t1 = time.perf_counter()
    cache = None if enc.trainable else encode_all(enc, demos.clouds)
    t2 = time.perf_counter()
    policy, losses = train_policy(enc, demos, steps=bc_steps, batch_size=batch_size, lr=lr, encoder_lr=encoder_lr,
                                  seed=train_seed, cfg=PolicyConfig(chunk=chunk), cache=cache, progress=progress)
    t3 = time.perf_counter()
    success, dist = rollout_bits(task, PolicyRunner(enc, policy, task.cfg.max_step), episode_seeds, tasks, progress)
    t4 = time.perf_counter()
    return {"kind": kind, "checkpoint": None if checkpoint is None else str(checkpoint), "unit": unit,
            "policy_seed": int(policy_seed), "train_seed": train_seed, "success": success, "final_distance_m": dist,
            "bc_loss_first10": float(np.mean(losses[:10])), "bc_loss_last10": float(np.mean(losses[-10:])),
            "timing": {"build_s": t1 - t0, "encode_demos_s": t2 - t1, "bc_s": t3 - t2, "rollout_s": t4 - t3,
                       "episodes": len(episode_seeds) * len(tasks)}}


def probe_job(demos: DemoSet, probe_set: DemoSet, kind: str, checkpoint: str | None, unit, probe_seeds: Sequence[int],
              probe_steps: int = 200, batch_size: int = 32, model: str = "tiny") -> dict:
    """Frozen-encoder probes of one encoder (one pretraining-level unit), one per probe seed.

    The kinds without a checkpoint are probed at their random init (seed ``unit``: for the trainable
    ones, the init their policies start from); ``blind`` has no tokens, so its "probe" is
    :func:`probe_baselines`.

    Returns:
        ``{"kind", "checkpoint", "unit", "metrics": [per probe seed: probe_errors + loss_first10,
        loss_last10, seed], "baseline": probe_baselines, "tokens_per_cloud", "timing"}``.
    """
    t0 = time.perf_counter()
    tgt_tr, tgt_te = probe_targets(demos.states), probe_targets(probe_set.states)
    base = probe_baselines(tgt_tr, tgt_te)
    out = {"kind": kind, "checkpoint": None if checkpoint is None else str(checkpoint), "unit": unit,
           "baseline": base}
    if kind == "blind":
        err = {k: v for k, v in base.items() if k != "majority_class"}
        out.update(metrics=[{**err, "seed": int(s)} for s in probe_seeds], tokens_per_cloud=0.0,
                   timing={"encode_s": 0.0, "probe_s": 0.0, "probes": 0})
        return out
    enc = make_encoder(kind, checkpoint, model=model, seed=0 if kind in CHECKPOINT_KINDS else int(unit))
    tr = encode_all(enc, demos.clouds)
    te = encode_all(enc, probe_set.clouds)
    t1 = time.perf_counter()
    metrics = []
    for s in probe_seeds:
        probe, losses = train_probe(tr, tgt_tr, steps=probe_steps, batch_size=batch_size, seed=int(s))
        m = evaluate_probe(probe, te, tgt_te)
        m.update(loss_first10=float(np.mean(losses[:10])), loss_last10=float(np.mean(losses[-10:])), seed=int(s))
        metrics.append(m)
    t2 = time.perf_counter()
    out.update(metrics=metrics, tokens_per_cloud=float(np.mean([f.shape[0] for f, _ in tr])),
               timing={"encode_s": t1 - t0, "probe_s": t2 - t1, "probes": len(metrics)})
    return out


def expert_job(task, episode_seeds: Sequence[int], tasks: dict[str, int]) -> dict:
    """The scripted expert on the rollout episodes: ``{"success", "final_distance_m", "timing"}``."""
    t0 = time.perf_counter()
    success, dist = rollout_bits(task, None, episode_seeds, tasks)
    return {"kind": "expert", "success": success, "final_distance_m": dist,
            "timing": {"rollout_s": time.perf_counter() - t0, "episodes": len(episode_seeds) * len(tasks)}}


_WORKER: dict = {}


def _worker_init(task_config: dict, demos: DemoSet, probe_set: DemoSet | None, cpu_threads: int) -> None:
    os.environ["SPLATKIT_CPU_THREADS"] = str(int(cpu_threads))
    torch.set_num_threads(1)
    import warp as wp

    wp.config.quiet = True
    from splatkit.scenes.push_task import PushTask, TaskConfig

    _WORKER.update(task=PushTask(TaskConfig(**task_config)), demos=demos, probe_set=probe_set)


def _run_job(job: dict, ctx: dict) -> dict:
    job = dict(job)
    what = job.pop("job")
    t0 = time.perf_counter()
    if what == "policy":
        res = policy_job(ctx["task"], ctx["demos"], **job)
    elif what == "probe":
        res = probe_job(ctx["demos"], ctx["probe_set"], **job)
    elif what == "expert":
        res = expert_job(ctx["task"], **job)
    else:
        raise ValueError(f"job: expected 'policy', 'probe' or 'expert', got {what!r}")
    res["timing"]["wall_s"] = time.perf_counter() - t0
    res["timing"]["pid"] = os.getpid()
    return res


def _run_in_worker(job: dict) -> dict:
    return _run_job(job, _WORKER)


def run_jobs(jobs: Sequence[dict], task_config: dict, demos: DemoSet, probe_set: DemoSet | None = None,
             workers: int = 1, task=None, cpu_threads: int | None = None) -> Iterator[tuple[int, dict]]:
    """Run protocol jobs; yields ``(index into jobs, result)`` as they finish.

    A job is ``{"job": "policy" | "probe" | "expert", **arguments}`` of :func:`policy_job` (less
    ``task``, ``demos``), :func:`probe_job` (less ``demos``, ``probe_set``) or :func:`expert_job`
    (less ``task``). With ``workers == 1`` they run here in order, on ``task`` (or a new
    ``PushTask(TaskConfig(**task_config))``). With ``workers > 1`` they run in ``spawn``-ed processes,
    each with its own task and ``SPLATKIT_CPU_THREADS = cpu_threads`` (default: usable cores //
    workers, at least 1): every job is seeded and an episode depends only on its seed, so the
    results equal the in-process ones. A script calling this needs the ``__main__`` guard.
    """
    if workers < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    if workers == 1:
        if task is None:
            from splatkit.scenes.push_task import PushTask, TaskConfig

            task = PushTask(TaskConfig(**task_config))
        ctx = {"task": task, "demos": demos, "probe_set": probe_set}
        for i, job in enumerate(jobs):
            yield i, _run_job(job, ctx)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if cpu_threads is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except AttributeError:  # pragma: no cover - not on Linux
            cores = os.cpu_count() or 1
        cpu_threads = max(1, cores // workers)
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                             initargs=(dict(task_config), demos, probe_set, int(cpu_threads))) as pool:
        futures = {pool.submit(_run_in_worker, job): i for i, job in enumerate(jobs)}
        for f in as_completed(futures):
            yield futures[f], f.result()
