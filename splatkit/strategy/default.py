"""The 3DGS paper's densification (gsplat 1.5.3's ``DefaultStrategy``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, Literal

import torch

from .base import Strategy
from .ops import Params, _require, duplicate, remove, reset_opa, split

#: why a 3D-evaluated render cannot be grown by the 2D-gradient criterion
_EVAL3D_HINT = ("a render with with_ut=True or with_eval3d=True gives means2d no gradient (as gsplat's does), "
                "use MCMCStrategy there")


@dataclass
class DefaultStrategy(Strategy):
    """Densification of "3D Gaussian Splatting for Real-Time Radiance Field Rendering"
    (arXiv:2308.04079), with gsplat 1.5.3's fields, defaults and state.

    Every ``refine_every`` steps in (``refine_start_iter``, ``refine_stop_iter``):

    - Gaussians whose mean image-plane gradient (pixels normalised to [-1, 1], summed over the
      cameras of a step, averaged over the steps they were visible in) exceeds ``grow_grad2d``
      are duplicated if their largest scale is <= ``grow_scale3d * scene_scale`` and split in
      two otherwise (also split: 2D radius above ``grow_scale2d`` of the image, before
      ``refine_scale2d_stop_iter``);
    - Gaussians with opacity below ``prune_opa`` are removed, and after ``reset_every`` steps
      also those larger than ``prune_scale3d * scene_scale`` (or, before
      ``refine_scale2d_stop_iter``, 2D radius above ``prune_scale2d``);
    - the running statistics are cleared.

    Every ``reset_every`` steps (step > 0) the opacities are clamped to ``2 * prune_opa`` and
    their optimizer moments zeroed. Refinement pauses for ``pause_refine_after_reset`` steps
    after each reset. gsplat 1.5.3 writes this test as ``step % reset_every == 0 & step > 0``,
    which Python reads as a chained comparison that is always false, so 1.5.3 never resets;
    splatkit resets, as the paper and gsplat 1.6 do.

    With ``absgrad`` the gradients are the per-pixel absolute ones of AbsGS (arXiv:2404.10484),
    which needs ``rasterization(..., absgrad=True)`` and a larger ``grow_grad2d`` (e.g. 0.0008).
    ``revised_opacity`` splits opacity o into 1 - sqrt(1 - o) per half (arXiv:2404.06109).
    ``key_for_gradient`` names the meta entry whose gradient is read ("means2d"; "gradient_2dgs"
    is gsplat's 2DGS entry, which splatkit's rasterization does not produce).

    Use::

        strategy = DefaultStrategy()
        strategy.check_sanity(params, optimizers)
        state = strategy.initialize_state(scene_scale=1.0)
        for step in range(n_steps):
            renders, alphas, info = rasterization(...)
            strategy.step_pre_backward(params, optimizers, state, step, info)
            loss = ...
            loss.backward()
            for opt in optimizers.values(): opt.step(); opt.zero_grad(set_to_none=True)
            strategy.step_post_backward(params, optimizers, state, step, info, packed=packed)
    """

    _required = ("means", "scales", "quats", "opacities")

    prune_opa: float = 0.005
    grow_grad2d: float = 0.0002
    grow_scale3d: float = 0.01
    grow_scale2d: float = 0.05
    prune_scale3d: float = 0.1
    prune_scale2d: float = 0.15
    refine_scale2d_stop_iter: int = 0
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    reset_every: int = 3000
    refine_every: int = 100
    pause_refine_after_reset: int = 0
    absgrad: bool = False
    revised_opacity: bool = False
    verbose: bool = False
    key_for_gradient: Literal["means2d", "gradient_2dgs"] = "means2d"

    def initialize_state(self, scene_scale: float = 1.0) -> Dict[str, Any]:
        """The running state to pass to the step callbacks: "grad2d" [N] (summed gradient
        norms), "count" [N] (times visible), "radii" [N] (largest 2D radius over the image size,
        only with ``refine_scale2d_stop_iter > 0``), allocated on the first step on the
        Gaussians' device, and "scene_scale"."""
        state: Dict[str, Any] = {"grad2d": None, "count": None, "scene_scale": scene_scale}
        if self.refine_scale2d_stop_iter > 0:
            state["radii"] = None
        return state

    def step_pre_backward(
        self,
        params: Params,
        optimizers: Dict[str, torch.optim.Optimizer],
        state: Dict[str, Any],
        step: int,
        info: Dict[str, Any],
    ) -> None:
        """Keeps the gradient of ``info[key_for_gradient]`` (the 2D means) for the post step."""
        _require(self.key_for_gradient in info,
                 f"info: {self.key_for_gradient!r} (the 2D means of the Gaussians) is required but missing")
        _require(info[self.key_for_gradient].requires_grad,
                 f"info[{self.key_for_gradient!r}] does not require grad, so DefaultStrategy cannot read its gradient: "
                 f"render trainable Gaussians; {_EVAL3D_HINT}")
        info[self.key_for_gradient].retain_grad()

    def step_post_backward(
        self,
        params: Params,
        optimizers: Dict[str, torch.optim.Optimizer],
        state: Dict[str, Any],
        step: int,
        info: Dict[str, Any],
        packed: bool = False,
    ) -> None:
        """Accumulates this step's gradients and, on schedule, grows, prunes and resets.

        ``packed`` says how ``info`` was made (``rasterization(..., packed=...)``)."""
        if step >= self.refine_stop_iter:
            return

        self._update_state(params, state, info, packed=packed)

        if (
            step > self.refine_start_iter
            and step % self.refine_every == 0
            and step % self.reset_every >= self.pause_refine_after_reset
        ):
            n_dupli, n_split = self._grow_gs(params, optimizers, state, step)
            if self.verbose:
                print(f"Step {step}: {n_dupli} GSs duplicated, {n_split} GSs split. "
                      f"Now having {len(params['means'])} GSs.")
            n_prune = self._prune_gs(params, optimizers, state, step)
            if self.verbose:
                print(f"Step {step}: {n_prune} GSs pruned. Now having {len(params['means'])} GSs.")
            state["grad2d"].zero_()
            state["count"].zero_()
            if self.refine_scale2d_stop_iter > 0:
                state["radii"].zero_()
            if params["means"].is_cuda:
                torch.cuda.empty_cache()

        if step % self.reset_every == 0 and step > 0:
            reset_opa(params=params, optimizers=optimizers, state=state, value=self.prune_opa * 2.0)

    def _update_state(self, params: Params, state: Dict[str, Any], info: Dict[str, Any], packed: bool = False) -> None:
        for key in ("width", "height", "n_cameras", "radii", "gaussian_ids", self.key_for_gradient):
            _require(key in info, f"info: {key!r} is required but missing")
        _require(info.get("n_batches", 1) == 1,
                 f"info: the strategies take one scene (no leading batch dims), got n_batches={info.get('n_batches')}")
        means2d = info[self.key_for_gradient]
        if self.absgrad:
            grads = getattr(means2d, "absgrad", None)
            _require(grads is not None, f"info[{self.key_for_gradient!r}] has no .absgrad: absgrad=True needs "
                                        f"rasterization(..., absgrad=True) and a backward pass; {_EVAL3D_HINT}")
        else:
            grads = means2d.grad
            _require(grads is not None, f"info[{self.key_for_gradient!r}] has no .grad: call step_pre_backward "
                                        f"before loss.backward(); {_EVAL3D_HINT}")
        # pixels -> [-1, 1] screen space, summed over the step's cameras
        grads = grads.clone()
        grads[..., 0] *= info["width"] / 2.0 * info["n_cameras"]
        grads[..., 1] *= info["height"] / 2.0 * info["n_cameras"]

        n_gaussian = len(next(iter(params.values())))
        if state["grad2d"] is None:
            state["grad2d"] = torch.zeros(n_gaussian, device=grads.device)
        if state["count"] is None:
            state["count"] = torch.zeros(n_gaussian, device=grads.device)
        if self.refine_scale2d_stop_iter > 0 and state["radii"] is None:
            state["radii"] = torch.zeros(n_gaussian, device=grads.device)

        if packed:
            _require(info["gaussian_ids"] is not None,
                     "info: 'gaussian_ids' is None, so info is not from a packed rasterization (pass packed=False)")
            gs_ids = info["gaussian_ids"]  # [nnz]
            radii = info["radii"].max(dim=-1).values  # [nnz]
        else:
            _require(info["radii"].dim() == 3 and info["radii"].shape[1] == n_gaussian,
                     f"info['radii']: expected [C, {n_gaussian}, 2] (unpacked, this step's Gaussians), got "
                     f"{list(info['radii'].shape)}; pass packed=True for packed info")
            sel = (info["radii"] > 0).all(dim=-1)  # [C, N]
            gs_ids = torch.where(sel)[1]  # [nnz]
            grads = grads[sel]  # [nnz, 2]
            radii = info["radii"][sel].max(dim=-1).values  # [nnz]
        state["grad2d"].index_add_(0, gs_ids, grads.norm(dim=-1))
        state["count"].index_add_(0, gs_ids, torch.ones_like(gs_ids, dtype=torch.float32))
        if self.refine_scale2d_stop_iter > 0:
            # the largest over the step's cameras (gsplat writes one camera's, racing, where several see it)
            state["radii"].scatter_reduce_(0, gs_ids, radii / float(max(info["width"], info["height"])),
                                           reduce="amax", include_self=True)

    @torch.no_grad()
    def _grow_gs(self, params: Params, optimizers: Dict[str, torch.optim.Optimizer], state: Dict[str, Any],
                 step: int) -> tuple[int, int]:
        count = state["count"]
        grads = state["grad2d"] / count.clamp_min(1)
        device = grads.device

        is_grad_high = grads > self.grow_grad2d
        is_small = torch.exp(params["scales"]).max(dim=-1).values <= self.grow_scale3d * state["scene_scale"]
        is_dupli = is_grad_high & is_small
        n_dupli = int(is_dupli.sum().item())

        is_split = is_grad_high & ~is_small
        if step < self.refine_scale2d_stop_iter:
            is_split |= state["radii"] > self.grow_scale2d
        n_split = int(is_split.sum().item())

        if n_dupli > 0:
            duplicate(params=params, optimizers=optimizers, state=state, mask=is_dupli)
        # the duplicates are not split
        is_split = torch.cat([is_split, torch.zeros(n_dupli, dtype=torch.bool, device=device)])
        if n_split > 0:
            split(params=params, optimizers=optimizers, state=state, mask=is_split,
                  revised_opacity=self.revised_opacity)
        return n_dupli, n_split

    @torch.no_grad()
    def _prune_gs(self, params: Params, optimizers: Dict[str, torch.optim.Optimizer], state: Dict[str, Any],
                  step: int) -> int:
        is_prune = torch.sigmoid(params["opacities"].flatten()) < self.prune_opa
        if step > self.reset_every:
            is_too_big = torch.exp(params["scales"]).max(dim=-1).values > self.prune_scale3d * state["scene_scale"]
            # Screen-size pruning, off by default (refine_scale2d_stop_iter = 0) as in gsplat: the
            # reference code's version is inactive through a bug (graphdeco-inria/gaussian-splatting#123).
            if step < self.refine_scale2d_stop_iter:
                is_too_big |= state["radii"] > self.prune_scale2d
            is_prune = is_prune | is_too_big
        n_prune = int(is_prune.sum().item())
        if n_prune > 0:
            remove(params=params, optimizers=optimizers, state=state, mask=is_prune)
        return n_prune
