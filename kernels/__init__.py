"""Warp kernels of splatkit, installed as ``splatkit.kernels``.

Each module defines its kernels at import time (Warp recompiles a whole module when a kernel is
added after a launch); variants over a compile-time size come from cached factories.
"""
