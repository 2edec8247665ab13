"""Input validation: every public entry point raises ``ValueError`` naming the bad argument."""

from __future__ import annotations

from typing import Any, Optional, Sequence

import torch
from torch import Tensor


def tensor(
    name: str,
    t: Any,
    shape: Sequence[Any],
    dtype: Optional[torch.dtype] = torch.float32,
    finite: bool = True,
) -> None:
    """Checks type, rank, fixed sizes (ints; None = any; a leading ``...`` = any batch) and dtype."""
    # fast path (this runs for every input of every call): a plain tensor that matches exactly
    if t.__class__ is torch.Tensor and (dtype is None or t.dtype is dtype) and not (finite and t.is_floating_point()):
        ts = t.shape
        if len(ts) == len(shape):
            for s, d in zip(shape, ts):
                if s is not None and s != d:
                    break
            else:
                return
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    shape = list(shape)
    batch = shape and shape[0] is Ellipsis
    if batch:
        shape = shape[1:]
        ok = t.dim() >= len(shape)
    else:
        ok = t.dim() == len(shape)
    if ok:
        tail = t.shape[t.dim() - len(shape):]
        ok = all(s is None or s == d for s, d in zip(shape, tail))
    if not ok:
        want = ", ".join("..." if s is Ellipsis else ("*" if s is None else str(s)) for s in ([...] if batch else []) + shape)
        raise ValueError(f"{name}: expected shape [{want}], got {list(t.shape)}")
    if dtype is not None and t.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype}, got {t.dtype}")
    if finite and t.is_floating_point() and t.numel() and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains NaN or infinite values")


def same_device(**tensors: Optional[Tensor]) -> torch.device:
    """All given tensors are on one device (CPU or CUDA); returns it."""
    devs = {k: v.device for k, v in tensors.items() if v is not None}
    first = next(iter(devs.values()))
    for k, d in devs.items():
        if d != first:
            names = ", ".join(f"{n}={dd}" for n, dd in devs.items())
            raise ValueError(f"{k}: expected all inputs on one device, got {names}")
    if first.type not in ("cpu", "cuda"):
        raise ValueError(f"{next(iter(devs))}: expected a CPU or CUDA tensor, got device {first}")
    return first


def image_size(width: Any, height: Any) -> None:
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")


def projection_inputs(means, covars, quats, scales, opacities, viewmats, Ks, width, height) -> None:
    tensor("means", means, (None, 3))
    n = means.shape[0]
    if covars is not None:
        tensor("covars", covars, (n, 6))
    else:
        if quats is None or scales is None:
            raise ValueError("quats, scales: both are required when covars is None")
        tensor("quats", quats, (n, 4))
        tensor("scales", scales, (n, 3))
    if opacities is not None:
        tensor("opacities", opacities, (n,))
    tensor("viewmats", viewmats, (None, 4, 4))
    tensor("Ks", Ks, (viewmats.shape[0], 3, 3))
    image_size(width, height)
    same_device(means=means, covars=covars, quats=quats, scales=scales, opacities=opacities, viewmats=viewmats, Ks=Ks)
