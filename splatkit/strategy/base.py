"""The strategy interface (gsplat 1.5.3's ``gsplat.strategy.Strategy``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict

import torch

from .ops import Params, _require


@dataclass
class Strategy:
    """Base class of the densification strategies: callbacks run around ``loss.backward()``
    that grow, prune and move the Gaussians in ``params`` and keep ``optimizers`` in step."""

    _required = ()  # the params a strategy reads (a class attribute, not a dataclass field)

    def check_sanity(self, params: Params, optimizers: Dict[str, torch.optim.Optimizer]) -> None:
        """Checks that the trainable parameters (``requires_grad``) and ``optimizers`` have the
        same names, that each optimizer has exactly one param group, and that ``params`` has the
        entries the strategy reads.

        Raises:
            StrategyError (an ``AssertionError``, as gsplat raises, and a ``ValueError``).
        """
        trainable = {name for name, p in params.items() if p.requires_grad}
        _require(trainable == set(optimizers.keys()),
                 f"trainable parameters and optimizers must have the same keys, got {sorted(trainable)} "
                 f"and {sorted(optimizers.keys())}")
        for name, optimizer in optimizers.items():
            _require(len(optimizer.param_groups) == 1,
                     f"optimizers[{name!r}]: expected exactly one param_group (the parameter {name!r}), "
                     f"got {len(optimizer.param_groups)}")
        for key in self._required:
            _require(key in params, f"params: {key!r} is required but missing")

    def step_pre_backward(self, *args: Any, **kwargs: Any) -> None:
        """Runs before ``loss.backward()``; nothing here."""

    def step_post_backward(self, *args: Any, **kwargs: Any) -> None:
        """Runs after ``loss.backward()``; nothing here."""
