"""Densification of "3D Gaussian Splatting as Markov Chain Monte Carlo" (gsplat 1.5.3's
``MCMCStrategy``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict

import torch
from torch import Tensor

from .base import Strategy
from .ops import Params, inject_noise_to_position, relocate, sample_add


@dataclass
class MCMCStrategy(Strategy):
    """The strategy of arXiv:2404.09591, with gsplat 1.5.3's fields and defaults.

    Every ``refine_every`` steps in (``refine_start_iter``, ``refine_stop_iter``):

    - Gaussians with opacity <= ``min_opacity`` are moved onto live ones drawn by opacity
      (:func:`~splatkit.strategy.ops.relocate`);
    - the count grows by 5% (up to ``cap_max``) with copies of Gaussians drawn by opacity
      (:func:`~splatkit.strategy.ops.sample_add`).

    After every step (all steps), the means get noise scaled by ``lr * noise_lr`` and each
    Gaussian's covariance (:func:`~splatkit.strategy.ops.inject_noise_to_position`).

    Use::

        strategy = MCMCStrategy()
        strategy.check_sanity(params, optimizers)
        state = strategy.initialize_state()
        for step in range(n_steps):
            renders, alphas, info = rasterization(...)
            loss = ...
            loss.backward()
            for opt in optimizers.values(): opt.step(); opt.zero_grad(set_to_none=True)
            strategy.step_post_backward(params, optimizers, state, step, info, lr=means_lr)
    """

    _required = ("means", "scales", "quats", "opacities")

    cap_max: int = 1_000_000
    noise_lr: float = 5e5
    refine_start_iter: int = 500
    refine_stop_iter: int = 25_000
    refine_every: int = 100
    min_opacity: float = 0.005
    verbose: bool = False

    def initialize_state(self) -> Dict[str, Any]:
        """The running state: "binoms" [51, 51] float32, binoms[n, k] = C(n, k) (0 for k > n),
        moved to the Gaussians' device on the first step."""
        n_max = 51
        binoms = torch.zeros((n_max, n_max))
        for n in range(n_max):
            for k in range(n + 1):
                binoms[n, k] = math.comb(n, k)
        return {"binoms": binoms}

    def step_post_backward(
        self,
        params: Params,
        optimizers: Dict[str, torch.optim.Optimizer],
        state: Dict[str, Any],
        step: int,
        info: Dict[str, Any],
        lr: float,
    ) -> None:
        """Relocates and grows on schedule, then adds the position noise.

        Args:
            lr: the current learning rate of "means" (the noise is ``lr * noise_lr`` times the
                covariance-shaped draw).
        """
        state["binoms"] = state["binoms"].to(params["means"].device)
        binoms = state["binoms"]

        if self.refine_start_iter < step < self.refine_stop_iter and step % self.refine_every == 0:
            n_relocated = self._relocate_gs(params, optimizers, binoms)
            if self.verbose:
                print(f"Step {step}: Relocated {n_relocated} GSs.")
            n_new = self._add_new_gs(params, optimizers, binoms)
            if self.verbose:
                print(f"Step {step}: Added {n_new} GSs. Now having {len(params['means'])} GSs.")
            if params["means"].is_cuda:
                torch.cuda.empty_cache()

        inject_noise_to_position(params=params, optimizers=optimizers, state={}, scaler=lr * self.noise_lr)

    @torch.no_grad()
    def _relocate_gs(self, params: Params, optimizers: Dict[str, torch.optim.Optimizer], binoms: Tensor) -> int:
        opacities = torch.sigmoid(params["opacities"].flatten())
        dead_mask = opacities <= self.min_opacity
        n_dead = int(dead_mask.sum().item())
        if n_dead == len(dead_mask):  # nothing alive to move them onto
            return 0
        if n_dead > 0:
            relocate(params=params, optimizers=optimizers, state={}, mask=dead_mask, binoms=binoms,
                     min_opacity=self.min_opacity)
        return n_dead

    @torch.no_grad()
    def _add_new_gs(self, params: Params, optimizers: Dict[str, torch.optim.Optimizer], binoms: Tensor) -> int:
        current = len(params["means"])
        n_target = min(self.cap_max, int(1.05 * current))
        n_new = max(0, n_target - current)
        if n_new > 0:
            sample_add(params=params, optimizers=optimizers, state={}, n=n_new, binoms=binoms,
                       min_opacity=self.min_opacity)
        return n_new
