"""In-place operations on a Gaussian set and its optimizers (gsplat 1.5.3's ``gsplat.strategy.ops``).

``params`` is a dict (or ``torch.nn.ParameterDict``) of ``[N, ...]`` tensors, one Gaussian per row;
``optimizers`` maps each trainable name to an optimizer with one param group holding that one
parameter. Every op replaces the affected parameters by new ``torch.nn.Parameter`` objects (same
``requires_grad``), re-keys their optimizer state (Adam's ``exp_avg``, ``exp_avg_sq``, ... are
edited row by row; ``step`` is kept) and edits the tensors of ``state`` the same way.
Parameters named by convention: "means" [N, 3], "scales" [N, 3] (log of the standard deviations),
"quats" [N, 4] (wxyz, any norm), "opacities" [N] or [N, 1] (logits).
"""

from __future__ import annotations

import math
from typing import Callable, Dict, List, Optional, Union

import torch
import torch.nn.functional as F
from torch import Tensor

from splatkit._warp import launch, launch_scope, run_pieces, split_range
from splatkit.kernels import strategy as K
from splatkit.projection import quat_to_rotmat

Params = Union[Dict[str, torch.nn.Parameter], torch.nn.ParameterDict]

# torch.multinomial takes at most 2**24 categories
_MULTINOMIAL_MAX = 2**24


class StrategyError(ValueError, AssertionError):
    """Bad parameters, optimizers or rasterization meta given to a strategy. gsplat raises
    ``AssertionError`` for these; this is both that and a ``ValueError``."""


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise StrategyError(message)


def _num_gaussians(params: Params) -> int:
    return len(next(iter(params.values())))


def _multinomial_sample(weights: Tensor, n: int, replacement: bool = True) -> Tensor:
    """``n`` indices drawn with probability proportional to ``weights`` [M] (torch's RNG).

    Up to 2**24 categories this is ``torch.multinomial`` (gsplat's draw); beyond that, where
    gsplat falls back to numpy's global RNG, inverse-CDF sampling with ``torch.rand`` keeps the
    draw seeded by torch and on the weights' device (with replacement only)."""
    if weights.shape[0] <= _MULTINOMIAL_MAX:
        return torch.multinomial(weights, n, replacement=replacement)
    _require(replacement, "sampling without replacement is limited to 2**24 categories")
    cdf = torch.cumsum(weights.double(), 0)
    u = torch.rand(n, dtype=torch.float64, device=weights.device) * cdf[-1]
    return torch.searchsorted(cdf, u, right=True).clamp_max_(weights.shape[0] - 1)


@torch.no_grad()
def _update_param_with_optimizer(
    param_fn: Callable[[str, Tensor], Tensor],
    optimizer_fn: Callable[[str, Tensor], Tensor],
    params: Params,
    optimizers: Dict[str, torch.optim.Optimizer],
    names: Optional[List[str]] = None,
) -> None:
    """Replaces ``params[name]`` by ``param_fn(name, param)`` for each name (all by default) and
    each optimizer state tensor ``v`` of key ``key`` (all but "step") by ``optimizer_fn(key, v)``,
    moving the state to the new parameter."""
    for name in list(params.keys()) if names is None else names:
        param = params[name]
        new_param = param_fn(name, param)
        params[name] = new_param
        if name not in optimizers:
            _require(not param.requires_grad,
                     f"params[{name!r}] requires grad but optimizers has no {name!r} entry")
            continue
        optimizer = optimizers[name]
        for group in optimizer.param_groups:
            param_state = optimizer.state.pop(param, {})
            for key, v in param_state.items():
                if key != "step":
                    param_state[key] = optimizer_fn(key, v)
            group["params"] = [new_param]
            optimizer.state[new_param] = param_state


def _new_rows(v: Tensor, n: int) -> Tensor:
    return v.new_zeros((n, *v.shape[1:]))


def _check_mask(mask: Tensor, n: int) -> None:
    _require(isinstance(mask, Tensor) and mask.dtype == torch.bool and tuple(mask.shape) == (n,),
             f"mask: expected a bool tensor of shape [{n}], got "
             f"{getattr(mask, 'dtype', type(mask).__name__)} {list(getattr(mask, 'shape', []))}")


@torch.no_grad()
def duplicate(
    params: Params,
    optimizers: Dict[str, torch.optim.Optimizer],
    state: Dict[str, Tensor],
    mask: Tensor,
) -> None:
    """Appends a copy of each Gaussian where ``mask`` [N] (bool) is set, after the existing ones
    in their order. The copies' optimizer moments are zero; ``state`` tensors are copied too."""
    _check_mask(mask, _num_gaussians(params))
    sel = torch.where(mask)[0]

    def param_fn(name: str, p: Tensor) -> Tensor:
        return torch.nn.Parameter(torch.cat([p, p[sel]]), requires_grad=p.requires_grad)

    def optimizer_fn(key: str, v: Tensor) -> Tensor:
        return torch.cat([v, _new_rows(v, len(sel))])

    _update_param_with_optimizer(param_fn, optimizer_fn, params, optimizers)
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = torch.cat((v, v[sel]))


@torch.no_grad()
def split(
    params: Params,
    optimizers: Dict[str, torch.optim.Optimizer],
    state: Dict[str, Tensor],
    mask: Tensor,
    revised_opacity: bool = False,
) -> None:
    """Replaces each Gaussian where ``mask`` is set by two, with means drawn from it
    (mean + R S z, z ~ N(0, I) from ``torch.randn(2, n, 3)``) and scales divided by 1.6.

    Order afterwards: the unsplit Gaussians, then the first halves, then the second halves.
    With ``revised_opacity`` (arXiv:2404.06109) both halves get opacity 1 - sqrt(1 - o); otherwise
    the other parameters are copied. New rows get zero optimizer moments; ``state`` tensors are
    copied into both halves."""
    _check_mask(mask, _num_gaussians(params))
    device = mask.device
    sel = torch.where(mask)[0]
    rest = torch.where(~mask)[0]

    scales = torch.exp(params["scales"][sel])
    quats = F.normalize(params["quats"][sel], dim=-1)
    rotmats = quat_to_rotmat(quats)  # [n, 3, 3]
    z = torch.randn(2, len(scales), 3, device=device)
    samples = torch.einsum("nij,nj,bnj->bni", rotmats, scales, z)  # [2, n, 3]

    def param_fn(name: str, p: Tensor) -> Tensor:
        repeats = [2] + [1] * (p.dim() - 1)
        if name == "means":
            p_split = (p[sel] + samples).reshape(-1, 3)
        elif name == "scales":
            p_split = torch.log(scales / 1.6).repeat(2, 1)
        elif name == "opacities" and revised_opacity:
            new_opacities = 1.0 - torch.sqrt(1.0 - torch.sigmoid(p[sel]))
            p_split = torch.logit(new_opacities).repeat(repeats)
        else:
            p_split = p[sel].repeat(repeats)
        return torch.nn.Parameter(torch.cat([p[rest], p_split]), requires_grad=p.requires_grad)

    def optimizer_fn(key: str, v: Tensor) -> Tensor:
        return torch.cat([v[rest], _new_rows(v, 2 * len(sel))])

    _update_param_with_optimizer(param_fn, optimizer_fn, params, optimizers)
    for k, v in state.items():
        if isinstance(v, Tensor):
            repeats = [2] + [1] * (v.dim() - 1)
            state[k] = torch.cat((v[rest], v[sel].repeat(repeats)))


@torch.no_grad()
def remove(
    params: Params,
    optimizers: Dict[str, torch.optim.Optimizer],
    state: Dict[str, Tensor],
    mask: Tensor,
) -> None:
    """Deletes the Gaussians where ``mask`` is set (rows of params, optimizer state and ``state``)."""
    _check_mask(mask, _num_gaussians(params))
    sel = torch.where(~mask)[0]

    def param_fn(name: str, p: Tensor) -> Tensor:
        return torch.nn.Parameter(p[sel], requires_grad=p.requires_grad)

    def optimizer_fn(key: str, v: Tensor) -> Tensor:
        return v[sel]

    _update_param_with_optimizer(param_fn, optimizer_fn, params, optimizers)
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = v[sel]


@torch.no_grad()
def reset_opa(
    params: Params,
    optimizers: Dict[str, torch.optim.Optimizer],
    state: Dict[str, Tensor],
    value: float,
) -> None:
    """Clamps every opacity to at most ``value`` (after the sigmoid; the logit is clamped to the
    float32 ``logit(value)``) and zeroes the opacities' optimizer moments (all rows)."""
    limit = torch.logit(torch.tensor(value)).item()

    def param_fn(name: str, p: Tensor) -> Tensor:
        return torch.nn.Parameter(torch.clamp(p, max=limit), requires_grad=p.requires_grad)

    def optimizer_fn(key: str, v: Tensor) -> Tensor:
        return torch.zeros_like(v)

    _update_param_with_optimizer(param_fn, optimizer_fn, params, optimizers, names=["opacities"])


def compute_relocation(
    opacities: Tensor,
    scales: Tensor,
    ratios: Tensor,
    binoms: Tensor,
) -> tuple[Tensor, Tensor]:
    """Opacity and scale of each of ``ratios[i]`` copies that together replace Gaussian i, from
    eq. 9 of "3D Gaussian Splatting as Markov Chain Monte Carlo" (gsplat's
    ``compute_relocation``; a Warp kernel on the inputs' device).

    Args:
        opacities: [N] in [0, 1] (after the sigmoid). scales: [N, 3] standard deviations.
        ratios: [N] integers n, clamped to [1, n_max] (the caller's tensor is not modified).
        binoms: [n_max, n_max] binomial table (``MCMCStrategy.initialize_state()["binoms"]``):
            its size sets n_max; the kernel builds C(n, k) exactly in float64 rather than reading
            the float32 entries, which are rounded above 2**24.

    Returns:
        new_opacities [N] = 1 - (1 - o)^(1/n) and new_scales [N, 3] = scales * o / D(o', n), with
        D = sum_{i=1..n} sum_{k<i} C(i-1, k) (-1)^k o'^(k+1) / sqrt(k+1) summed in float64 (D = 0,
        at o = 0, keeps the scale: its limit); float32 storage, returned in the inputs' dtypes.
    """
    _require(isinstance(opacities, Tensor) and opacities.dim() == 1 and opacities.is_floating_point(),
             f"opacities: expected a float tensor [N], got {list(getattr(opacities, 'shape', []))}")
    N = opacities.shape[0]
    _require(isinstance(scales, Tensor) and tuple(scales.shape) == (N, 3),
             f"scales: expected shape [{N}, 3], got {list(getattr(scales, 'shape', []))}")
    _require(isinstance(ratios, Tensor) and tuple(ratios.shape) == (N,) and not ratios.is_floating_point(),
             f"ratios: expected an integer tensor of shape [{N}], got {getattr(ratios, 'dtype', None)} "
             f"{list(getattr(ratios, 'shape', []))}")
    _require(isinstance(binoms, Tensor) and binoms.dim() == 2 and binoms.shape[0] == binoms.shape[1]
             and binoms.shape[0] >= 1, f"binoms: expected a square [n_max, n_max] table, got "
             f"{list(getattr(binoms, 'shape', []))}")
    devs = {opacities.device, scales.device, ratios.device, binoms.device}
    _require(len(devs) == 1, f"opacities, scales, ratios, binoms: expected one device, got {sorted(map(str, devs))}")
    n_max = binoms.shape[0]
    dtype = opacities.dtype
    f32 = lambda t: t.detach().to(torch.float32).contiguous()  # noqa: E731
    o, s = f32(opacities), f32(scales)
    r = ratios.clamp(min=1, max=n_max).to(torch.int32).contiguous()
    new_o = torch.empty_like(o)
    new_s = torch.empty_like(s)
    with launch_scope(o) as dev:
        run_pieces(lambda p, off, n: launch(K.relocation_kernel, dim=n, inputs=[off, o, s, r],
                                            outputs=[new_o, new_s], device=dev),
                   split_range(N, dev, 1024))
    return new_o.to(dtype), new_s.to(scales.dtype)


def _relocated(params: Params, opacities: Tensor, sampled_idxs: Tensor, binoms: Tensor,
               min_opacity: float) -> tuple[Tensor, Tensor]:
    """New (opacity logits, log scales) of the sampled Gaussians, each sampled k times being
    shared among k + 1 copies; opacities clamped to [min_opacity, 1 - float32 eps]."""
    eps = torch.finfo(torch.float32).eps
    new_opacities, new_scales = compute_relocation(
        opacities=opacities[sampled_idxs],
        scales=torch.exp(params["scales"])[sampled_idxs],
        ratios=torch.bincount(sampled_idxs)[sampled_idxs] + 1,
        binoms=binoms,
    )
    new_opacities = torch.clamp(new_opacities, max=1.0 - eps, min=min_opacity)
    return torch.logit(new_opacities), torch.log(new_scales)


@torch.no_grad()
def relocate(
    params: Params,
    optimizers: Dict[str, torch.optim.Optimizer],
    state: Dict[str, Tensor],
    mask: Tensor,
    binoms: Tensor,
    min_opacity: float = 0.005,
) -> None:
    """Moves the dead Gaussians (``mask`` set) onto live ones drawn with probability proportional
    to opacity (with replacement): a live Gaussian drawn k times and its k copies all get the
    opacity and scale of :func:`compute_relocation` with ratio k + 1, and every parameter of the
    dead rows is copied from their draw. The drawn rows' optimizer moments and ``state`` tensors
    are zeroed (as gsplat does; the dead rows' moments are left as they were).
    With no live Gaussian there is nothing to draw from and nothing changes."""
    _check_mask(mask, _num_gaussians(params))
    opacities = torch.sigmoid(params["opacities"]).flatten()
    dead_indices = mask.nonzero(as_tuple=True)[0]
    alive_indices = (~mask).nonzero(as_tuple=True)[0]
    n = len(dead_indices)
    if n == 0 or len(alive_indices) == 0:
        return
    sampled_idxs = alive_indices[_multinomial_sample(opacities[alive_indices], n, replacement=True)]
    new_logits, new_log_scales = _relocated(params, opacities, sampled_idxs, binoms, min_opacity)

    def param_fn(name: str, p: Tensor) -> Tensor:
        if name == "opacities":
            p[sampled_idxs] = new_logits.reshape(p[sampled_idxs].shape)
        elif name == "scales":
            p[sampled_idxs] = new_log_scales
        p[dead_indices] = p[sampled_idxs]
        return torch.nn.Parameter(p, requires_grad=p.requires_grad)

    def optimizer_fn(key: str, v: Tensor) -> Tensor:
        v[sampled_idxs] = 0
        return v

    _update_param_with_optimizer(param_fn, optimizer_fn, params, optimizers)
    for v in state.values():
        if isinstance(v, Tensor):
            v[sampled_idxs] = 0


@torch.no_grad()
def sample_add(
    params: Params,
    optimizers: Dict[str, torch.optim.Optimizer],
    state: Dict[str, Tensor],
    n: int,
    binoms: Tensor,
    min_opacity: float = 0.005,
) -> None:
    """Appends ``n`` Gaussians copied from ones drawn with probability proportional to opacity
    (with replacement); a Gaussian drawn k times and its k copies get the opacity and scale of
    :func:`compute_relocation` with ratio k + 1. New rows get zero optimizer moments and zero
    ``state`` rows."""
    n = int(n)
    _require(n >= 0, f"n: expected an integer >= 0, got {n}")
    if n == 0:
        return
    opacities = torch.sigmoid(params["opacities"]).flatten()
    sampled_idxs = _multinomial_sample(opacities, n, replacement=True)
    new_logits, new_log_scales = _relocated(params, opacities, sampled_idxs, binoms, min_opacity)

    def param_fn(name: str, p: Tensor) -> Tensor:
        if name == "opacities":
            p[sampled_idxs] = new_logits.reshape(p[sampled_idxs].shape)
        elif name == "scales":
            p[sampled_idxs] = new_log_scales
        return torch.nn.Parameter(torch.cat([p, p[sampled_idxs]]), requires_grad=p.requires_grad)

    def optimizer_fn(key: str, v: Tensor) -> Tensor:
        return torch.cat([v, _new_rows(v, len(sampled_idxs))])

    _update_param_with_optimizer(param_fn, optimizer_fn, params, optimizers)
    for k, v in state.items():
        if isinstance(v, Tensor):
            state[k] = torch.cat((v, _new_rows(v, len(sampled_idxs))))


def position_noise(quats: Tensor, scales: Tensor, opacities: Tensor, noise: Tensor, scaler: float) -> Tensor:
    """The MCMC position step for given standard-normal draws (a Warp kernel).

    Args:
        quats: [N, 4] wxyz, any norm. scales: [N, 3] log standard deviations. opacities: [N] (or
            [N, 1]) logits. noise: [N, 3] draws. scaler: the step's scale (lr * noise_lr).

    Returns:
        [N, 3] = Sigma_i (noise_i * sigmoid(100 (1 - o_i - 0.995)) * scaler), with
        Sigma = R S S^T R^T, o = sigmoid(opacities); float32.
    """
    N = noise.shape[0] if isinstance(noise, Tensor) and noise.dim() == 2 else -1
    _require(N >= 0 and noise.shape[1] == 3, f"noise: expected shape [N, 3], got {list(getattr(noise, 'shape', []))}")
    _require(isinstance(quats, Tensor) and tuple(quats.shape) == (N, 4),
             f"quats: expected shape [{N}, 4], got {list(getattr(quats, 'shape', []))}")
    _require(isinstance(scales, Tensor) and tuple(scales.shape) == (N, 3),
             f"scales: expected shape [{N}, 3], got {list(getattr(scales, 'shape', []))}")
    _require(isinstance(opacities, Tensor) and opacities.numel() == N and opacities.shape[:1] == (N,),
             f"opacities: expected shape [{N}] or [{N}, 1], got {list(getattr(opacities, 'shape', []))}")
    scaler = float(scaler)
    _require(math.isfinite(scaler), f"scaler: expected a finite number, got {scaler}")
    f32 = lambda t: t.detach().to(torch.float32).contiguous()  # noqa: E731
    q, s, o, z = f32(quats), f32(scales), f32(opacities).reshape(-1), f32(noise)
    delta = torch.empty_like(z)
    with launch_scope(z) as dev:
        run_pieces(lambda p, off, n: launch(K.position_noise_kernel, dim=n, inputs=[off, q, s, o, z, scaler],
                                            outputs=[delta], device=dev),
                   split_range(N, dev, 4096))
    return delta


@torch.no_grad()
def inject_noise_to_position(
    params: Params,
    optimizers: Dict[str, torch.optim.Optimizer],
    state: Dict[str, Tensor],
    scaler: float,
) -> None:
    """Adds the MCMC exploration noise to ``params["means"]`` in place: each Gaussian moves by
    its covariance times ``torch.randn_like(means) * sigmoid(100 (1 - o - 0.995)) * scaler``
    (see :func:`position_noise`), so only nearly transparent Gaussians move by much. ``optimizers``
    and ``state`` are not touched (taken for gsplat's signature)."""
    means = params["means"]
    noise = torch.randn_like(means)
    delta = position_noise(params["quats"], params["scales"], params["opacities"], noise, scaler)
    means.add_(delta.to(means.dtype))
