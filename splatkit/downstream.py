"""Downstream evaluation of point-cloud encoders: a frozen-encoder probe and a behaviour-cloned policy.

Encoders share one interface, :class:`PointEncoder`: a list of coloured clouds in, padded tokens
out (:class:`Tokens`: features [B, T, C], world positions [B, T, 3] in metres, a validity mask).

    ``z_vae``         the pretrained structural-latent model, frozen: tokens are (mu_f, mu_p)
                      of the PL-VAE (eval mode), mu_p mapped back to world coordinates;
    ``no_plvae``      the no-PL-VAE ablation checkpoint, frozen: P_sparse features and coordinates;
    ``ptv3_scratch``  the same PTv3 encoder randomly initialised and trained with the policy;
    ``pointnet``      a PointNet (shared MLP + max pool) trained with the policy: one global token.

Probe (:class:`AttentionProbe`): a learned query attends over the frozen tokens and regresses the
active object's position [m], its yaw (as cos/sin of 4 yaw: a box is symmetric under 90 degree
turns; cylinders carry no yaw target) and its class.

Policy (:class:`ACTPolicy`): an ACT-style action-chunking transformer in a small configuration,
without ACT's CVAE latent (deterministic). Encoder input: one low-dimensional token
(proprioception: the paddle pose; the goal is seen only as the marker painted into P_raw) and the
observation tokens (feature projected + a sine embedding of the world position); a decoder of
``chunk`` learned queries predicts the next ``chunk`` actions, normalised by the task's ``max_step``.
Training minimises the L1 error of the chunk (ACT's loss) on expert demonstrations; rollouts execute
a temporal ensemble of the overlapping chunks (ACT's exponential weighting).

Everything is seeded and deterministic on CPU (one torch thread is recommended beside Warp).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

ENCODER_KINDS: tuple[str, ...] = ("z_vae", "no_plvae", "ptv3_scratch", "pointnet")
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
    """Pad per-sample ``(feat [T_i, C], pos [T_i, 3])`` into :class:`Tokens` [B, max T_i]."""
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
        if n == 0 or f.shape[1] != C or p.shape != (n, 3):
            raise ValueError(f"items[{b}]: expected feat [T>0, {C}] and pos [T, 3], got {tuple(f.shape)}, {tuple(p.shape)}")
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


def make_encoder(kind: str, checkpoint: str | Path | None = None, model: str = "tiny", seed: int = 0) -> PointEncoder:
    """Build an encoder of :data:`ENCODER_KINDS`.

    Args:
        kind: ``z_vae`` / ``no_plvae`` (need ``checkpoint``, a pretraining checkpoint with and
            without the PL-VAE), ``ptv3_scratch`` (the ``model`` config's PTv3, random init) or
            ``pointnet``.
        checkpoint: safetensors checkpoint written by :func:`splatkit.pretrain.train`.
        model: model config name for ``ptv3_scratch``.
        seed: initialisation seed of the trainable encoders (re-seeds torch's global generator).
    """
    if kind not in ENCODER_KINDS:
        raise ValueError(f"kind: expected one of {ENCODER_KINDS}, got {kind!r}")
    if kind in ("z_vae", "no_plvae"):
        from splatkit.pretrain import load_pretrained

        if checkpoint is None or not Path(checkpoint).is_file():
            raise ValueError(f"checkpoint: {kind} needs an existing pretraining checkpoint, got {checkpoint!r}")
        module = load_pretrained(checkpoint)
        has_vae = module.model.plvae is not None
        if has_vae != (kind == "z_vae"):
            raise ValueError(f"checkpoint: {checkpoint} {'has' if has_vae else 'lacks'} a PL-VAE, which {kind} "
                             f"{'must not' if has_vae else 'needs'}")
        return LatentPointEncoder(module.model, trainable=False)
    torch.manual_seed(seed)
    if kind == "ptv3_scratch":
        from splatkit.models import build_model

        return LatentPointEncoder(build_model(model, plvae=False), trainable=True)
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
    """Errors of a probe: ``position_mae_m`` (mean Euclidean error [m]), ``xy_mae_m``,
    ``yaw_mae_deg`` (boxes, modulo 90 degrees), ``class_acc``."""
    out = probe(pad_tokens(list(tokens)))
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


def collect_demos(task, seeds: Sequence[int], chunk: int, progress: bool = False) -> tuple[DemoSet, list[dict]]:
    """Roll out the scripted expert on ``seeds`` and flatten the episodes into a :class:`DemoSet`.

    Returns:
        ``(demos, per-episode results)`` (results as :func:`splatkit.scenes.push_task.run_episode`,
        without the recorded lists).
    """
    from splatkit.scenes.push_task import run_episode

    if chunk < 1:
        raise ValueError(f"chunk: expected >= 1, got {chunk}")
    clouds, low, acts, masks, states, ep, results = [], [], [], [], [], [], []
    scale = 1.0 / task.cfg.max_step
    for e, s in enumerate(tqdm(list(seeds), desc="demos", disable=not progress, leave=False)):
        r = run_episode(task, int(s), record=True)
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
