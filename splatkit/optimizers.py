"""gsplat 1.5.3's ``SelectiveAdam`` and the ``adam`` step under it, over a Warp kernel (CPU and CUDA).

Adam that updates only the Gaussians seen in a step ("Taming 3DGS", Mallick et al. 2024): a row
of a parameter [N, ...] whose ``visibility`` is False keeps its value and both moments. As in
gsplat, the step has no bias correction (its ``state["step"]`` stays 0), which matters only in the
first few hundred steps. The state keys are torch Adam's (``exp_avg``, ``exp_avg_sq``, ``step``),
so the densification strategies (``splatkit.strategy``) edit it as they edit Adam's.
"""

from __future__ import annotations

from typing import Optional

import torch
import warp as wp
from torch import Tensor

from splatkit import _checks
from splatkit._warp import dummy, launch, launch_scope
from splatkit.kernels import optim as K


def adam(param: Tensor, param_grad: Tensor, exp_avg: Tensor, exp_avg_sq: Tensor, valid: Optional[Tensor],
         lr: float, b1: float, b2: float, eps: float) -> None:
    """In place, for the rows r of ``param`` [N, ...] with ``valid[r]`` (every row if None):
    m = b1 m + (1 - b1) g, v = b2 v + (1 - b2) g^2, param -= lr m / (sqrt(v) + eps).

    Args:
        param, param_grad, exp_avg, exp_avg_sq: float32 tensors of one shape [N, ...], contiguous,
            on one device (``param``, ``exp_avg`` and ``exp_avg_sq`` are updated). gsplat's CUDA
            step also takes float64; this one takes float32, what gsplat's trainers use.
        valid: [N] bool, or None.
        lr, b1, b2, eps: the step size and Adam's betas and epsilon.
    """
    if not isinstance(param, Tensor) or param.dim() < 1:
        raise ValueError(f"param: expected a float32 tensor [N, ...], got {getattr(param, 'shape', type(param).__name__)}")
    shape = tuple(param.shape)
    for name, t in (("param", param), ("param_grad", param_grad), ("exp_avg", exp_avg), ("exp_avg_sq", exp_avg_sq)):
        _checks.tensor(name, t, shape, finite=False)
        if not t.is_contiguous():
            raise ValueError(f"{name}: expected a contiguous tensor (the step reads and writes it flat)")
    if valid is not None:
        _checks.tensor("valid", valid, (shape[0],), dtype=torch.bool)
    _checks.same_device(param=param, param_grad=param_grad, exp_avg=exp_avg, exp_avg_sq=exp_avg_sq, valid=valid)
    lr, b1, b2, eps = (_checks.number(n, v) for n, v in (("lr", lr), ("b1", b1), ("b2", b2), ("eps", eps)))
    if param.numel() == 0:
        return
    _checks.int32_extent("param", "values", param.numel())
    with launch_scope(param) as dev:
        launch(K.selective_adam_kernel, dim=param.numel(),
               inputs=[param.view(-1), param_grad.view(-1), exp_avg.view(-1), exp_avg_sq.view(-1),
                       valid.contiguous().view(torch.uint8) if valid is not None else dummy(wp.uint8, dev),
                       int(valid is not None), param.numel() // shape[0], lr, b1, b2, eps],
               device=dev)


class SelectiveAdam(torch.optim.Adam):
    """gsplat 1.5.3's ``SelectiveAdam``: ``step(visibility)`` updates only the visible Gaussians.

    Each parameter group holds one tensor [N, ...] (as gsplat's trainers make them);
    ``visibility`` [N] bool says which rows to update, e.g. ``(info["radii"] > 0).all(-1).any(0)``
    after an unpacked ``rasterization``.

    Args:
        params: parameter groups, one tensor each.
        eps: Adam's epsilon. betas: (b1, b2).
    """

    def __init__(self, params, eps: float, betas: tuple[float, float]):
        super().__init__(params=params, eps=eps, betas=betas)

    @torch.no_grad()
    def step(self, visibility: Tensor) -> None:  # type: ignore[override]
        """One selective step; ``visibility``: [N] bool (N rows of every parameter). Everything is
        checked before any group steps."""
        if not isinstance(visibility, Tensor) or visibility.dtype != torch.bool or visibility.dim() != 1:
            raise ValueError("visibility: expected a [N] bool tensor, got "
                             + (f"{visibility.dtype} {tuple(visibility.shape)}" if isinstance(visibility, Tensor)
                                else type(visibility).__name__))
        todo = []
        for group in self.param_groups:
            if len(group["params"]) != 1:
                raise ValueError(f"params: SelectiveAdam takes one tensor per parameter group, "
                                 f"got {len(group['params'])}")
            param = group["params"][0]
            if param.grad is None:
                continue
            if param.grad.is_sparse:
                raise ValueError("params: SelectiveAdam takes dense gradients (sparse_grad=False)")
            if visibility.shape != (param.shape[0],) or visibility.device != param.device:
                raise ValueError(f"visibility: expected shape ({param.shape[0]},) on {param.device} (the rows of "
                                 f"parameter group {group.get('name', len(todo))!r}), got {tuple(visibility.shape)} "
                                 f"on {visibility.device}")
            todo.append((group, param))
        for group, param in todo:
            state = self.state[param]
            if len(state) == 0:
                state["step"] = torch.tensor(0.0, dtype=torch.float32)
                state["exp_avg"] = torch.zeros_like(param, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(param, memory_format=torch.preserve_format)
            b1, b2 = group["betas"]
            adam(param, param.grad.contiguous(), state["exp_avg"], state["exp_avg_sq"], visibility,
                 group["lr"], b1, b2, group["eps"])
