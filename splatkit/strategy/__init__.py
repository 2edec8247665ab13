"""Densification strategies for training 3D Gaussian scenes, API-compatible with gsplat 1.5.3's
``gsplat.strategy``: a gsplat training script switches by importing from here instead.

- :class:`DefaultStrategy`: the 3DGS paper's clone / split / prune / opacity reset.
- :class:`MCMCStrategy`: "3D Gaussian Splatting as Markov Chain Monte Carlo" (relocation of dead
  Gaussians, growth by sampling, position noise).
- :mod:`splatkit.strategy.ops`: the in-place operations both are built from.
"""

from .base import Strategy
from .default import DefaultStrategy
from .mcmc import MCMCStrategy
from .ops import StrategyError

__all__ = ["Strategy", "DefaultStrategy", "MCMCStrategy", "StrategyError"]
