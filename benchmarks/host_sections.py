"""Host time per section of one ``splatkit.rasterization`` forward (no extra synchronisation).

Wraps the functions ``splatkit.rendering`` calls with wall-clock timers and reports the mean
host time of each over repeated calls; "sync" is the one host read (it includes the wait for
queued GPU work), "other" is the Python between the sections.

    python benchmarks/host_sections.py --device cuda --channels 3 32
    python benchmarks/host_sections.py --device cpu --garden test_garden.npz --grid 3 --hd   # rasterize.py's hd suite
"""

from __future__ import annotations

import argparse
import collections
import time

import torch

import splatkit.rendering as R
from _timing import sync
from rasterize import garden_scene, make_calls, tabletop_scene

SECTIONS = ("_validate", "_projection_op", "visibility", "tile_scan", "host_stats", "packed_pairs", "fill_and_sort",
            "offsets_and_order", "isect_offset_encode", "composite")
# timed inside the sections above (reported with a leading "in "; not subtracted from "other")
NESTED = ("launch", "_Layout", "torch.zeros", "torch.empty", "torch.cumsum", "torch._foreach_norm", "torch.stack",
          "torch.cat")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--channels", type=int, nargs="+", default=[3, 32])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--garden", default=None, help="gsplat's test_garden.npz: its scene (SH degree 3, RGB) instead")
    ap.add_argument("--grid", type=int, default=1, help="with --garden: the garden repeated on a grid x grid layout")
    ap.add_argument("--hd", action="store_true", help="with --garden: one 1920x1080 view")
    args = ap.parse_args()
    if args.garden:
        args.channels = [3]
    acc: dict[str, float] = collections.defaultdict(float)

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            acc[name] += time.perf_counter() - t0
            return out
        return wrapper

    for name in SECTIONS:
        if hasattr(R, name):  # (older versions of the package lack some)
            setattr(R, name, timed(name, getattr(R, name)))
    import importlib.util
    from splatkit import compositing
    mods = [importlib.import_module(f"splatkit.{m}") for m in ("compositing", "projection", "tiles", "_host_read")
            if importlib.util.find_spec(f"splatkit.{m}") is not None]
    for mod in mods:
        if hasattr(mod, "launch"):
            mod.launch = timed("in launch", mod.launch)
    compositing._Layout.__init__ = timed("in _Layout", compositing._Layout.__init__)
    # torch ops called from rendering.py itself (part of "other")
    wrapped = {name: getattr(torch, name) for name in ("zeros", "empty", "cumsum", "_foreach_norm", "stack", "cat")}
    for name, fn in wrapped.items():
        setattr(torch, name, timed(f"in torch.{name}", fn))
    tolist = torch.Tensor.tolist
    torch.Tensor.tolist = timed("sync", tolist)
    try:
        for d in args.channels:
            extra = {}
            if args.garden:
                scene = garden_scene(args.garden, args.grid, args.device, (1920, 1080) if args.hd else None)
                extra = {"render_mode": "RGB", "sh_degree": 3}
            else:
                scene = tabletop_scene(args.n, args.cameras, args.size, d, args.device)
            fwd, _ = make_calls("splatkit", scene, extra=extra)
            for _ in range(3):
                fwd()
            sync(args.device)
            acc.clear()
            total = 0.0
            for _ in range(args.repeats):
                sync(args.device)
                t0 = time.perf_counter()
                fwd()
                t1 = time.perf_counter()  # host done: everything is queued
                sync(args.device)
                acc["host total"] += t1 - t0
                total += time.perf_counter() - t0
            acc["other"] = acc["host total"] - sum(v for k, v in acc.items()
                                                   if k not in ("host total", "other") and not k.startswith("in "))
            print(f"D={d}: wall {total / args.repeats * 1e3:.3f} ms per call; host time per section (ms):")
            for k, v in sorted(acc.items(), key=lambda kv: -kv[1]):
                print(f"  {k:22s} {v / args.repeats * 1e3:8.3f}")
            # forward+backward: host time of the forward (with the loss) and of backward(), which
            # returns once autograd has run every backward function (their kernels queued)
            leaves = {k: (v.detach().clone().requires_grad_(True) if k in ("means", "quats", "scales", "opacities",
                                                                          "colors") else v) for k, v in scene.items()}
            times = collections.defaultdict(float)
            acc.clear()
            for r in range(args.repeats + 3):
                sync(args.device)
                t0 = time.perf_counter()
                img, alpha, _ = R.rasterization(**leaves, **{"render_mode": "RGB+ED", **extra})
                loss = img.sum() + alpha.sum()
                t1 = time.perf_counter()
                loss.backward()
                t2 = time.perf_counter()
                sync(args.device)
                t3 = time.perf_counter()
                if r == 2:
                    acc.clear()
                if r >= 3:
                    times["forward host"] += t1 - t0
                    times["backward host"] += t2 - t1
                    times["wall"] += t3 - t0
            print(f"D={d} forward+backward (ms): " + ", ".join(f"{k} {v / args.repeats * 1e3:.3f}" for k, v in times.items()))
            # the same sections, forward and backward together, with autograd recording
            print("  with autograd, per section (ms, forward and backward):")
            for k, v in sorted(acc.items(), key=lambda kv: -kv[1]):
                print(f"  {k:22s} {v / args.repeats * 1e3:8.3f}")
    finally:
        torch.Tensor.tolist = tolist
        for name, fn in wrapped.items():
            setattr(torch, name, fn)


if __name__ == "__main__":
    main()
