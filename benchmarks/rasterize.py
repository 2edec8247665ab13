"""Rasterizer benchmark: splatkit vs gsplat 1.5.3 on tabletop scenes, forward and forward+backward.

    python benchmarks/rasterize.py --device cpu --suite cpu --out cpu.json
    python benchmarks/rasterize.py --device cuda --suite workload --gsplat --out cuda.json

Suites:
    cpu       20k Gaussians, one 256x256 view, D=32, RGB+ED (the CPU target), vs gsplat's pure-PyTorch path
              (--impls splatkit,gsplat_torch: gsplat's _rasterization with splatkit's binning and index
              walk standing in for the CUDA calls it makes)
    workload  100k Gaussians, 8 views at 256x256, D in {3, 32, 64, 128}, RGB+ED (the CUDA target)
    sweep     N, cameras, resolution and D varied one at a time around the workload
    packed    1M Gaussians x 8 views at 256x256, D in {3, 32}: packed mode's peak memory and time
    garden    gsplat's own test scene (its assets/test_garden.npz: the Mip-NeRF 360 garden points, 3 cameras at
              648x420), RGB from SH degree 3, the attributes drawn as gsplat's load_test_data draws them
    hd        one 1920x1080 view of 1.0M Gaussians (the cropped garden, 111,785 points, repeated on a 3x3 grid), RGB from SH degree 3:
              the classic 3DGS training step
The garden and hd suites read the file given by --garden (fetch gsplat 1.5.3 for it), with the principal
point at the image centre (as gswarp's Inria API assumes). --impls gswarp adds gswarp (CUDA only; one call
per camera) to them.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time

import torch

import splatkit
from _timing import wall_times
from splatkit.cameras import look_at


def tabletop_scene(n: int, cameras: int, size: int, channels: int, device: str, seed: int = 0) -> dict:
    """A 1 m table (flat Gaussians) with objects on it, seen from 1.3 m by cameras on a ring."""
    g = torch.Generator().manual_seed(seed)
    n_table = n // 2
    n_obj = n - n_table
    table = torch.cat([(torch.rand(n_table, 2, generator=g) - 0.5), torch.zeros(n_table, 1)], 1)
    centres = (torch.rand(8, 3, generator=g) - 0.5) * torch.tensor([0.7, 0.7, 0.0]) + torch.tensor([0, 0, 0.08])
    which = torch.randint(0, 8, (n_obj,), generator=g)
    obj = centres[which] + torch.randn(n_obj, 3, generator=g) * 0.04
    means = torch.cat([table, obj])
    scales = torch.cat([
        torch.cat([torch.full((n_table, 2), 1.0 / math.sqrt(n_table)), torch.full((n_table, 1), 1e-3)], 1),
        torch.full((n_obj, 3), 0.006) * torch.exp(torch.randn(n_obj, 3, generator=g) * 0.3),
    ])
    quats = torch.cat([torch.tensor([[1.0, 0, 0, 0]]).expand(n_table, 4), torch.randn(n_obj, 4, generator=g)])
    opacities = torch.rand(n, generator=g) * 0.5 + 0.5
    colors = torch.rand(n, channels, generator=g)
    viewmats = torch.stack([
        look_at(torch.tensor([1.3 * math.cos(2 * math.pi * c / cameras) * 0.6,
                              1.3 * math.sin(2 * math.pi * c / cameras) * 0.6, 1.3 * 0.8]), torch.zeros(3))
        for c in range(cameras)
    ])
    f = size / (2 * math.tan(math.radians(50) / 2))
    Ks = torch.tensor([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]]).expand(cameras, 3, 3).contiguous()
    d = dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors, viewmats=viewmats, Ks=Ks)
    d = {k: v.to(device) for k, v in d.items()}
    d.update(width=size, height=size)
    return d


def garden_scene(path: str, grid: int, device: str, size: tuple[int, int] | None = None, seed: int = 42) -> dict:
    """gsplat's test scene as its ``_helper.load_test_data`` builds it: the garden points cropped to
    [-2, 2]^3, repeated on a ``grid`` x ``grid`` layout, random scales (up to 2 cm), rotations and
    opacities; colours as SH degree 3 coefficients with the points' colours in the DC band; the
    principal points at the image centres. ``size`` (width, height): one view, camera 0 with its
    focal length scaled to the width."""
    import numpy as np

    data = np.load(path)
    g = torch.Generator().manual_seed(seed)
    means = torch.from_numpy(data["means3d"]).float()
    colors = torch.from_numpy(data["colors"] / 255.0).float()
    keep = ((means >= -2) & (means <= 2)).all(-1)
    means, colors = means[keep], colors[keep]
    r = torch.arange(-(grid // 2), grid // 2 + 1).float()
    offsets = torch.stack(torch.meshgrid(r, r, indexing="ij") + (torch.zeros(grid, grid),), -1).reshape(-1, 3) * 4.0
    means = (means[None] + offsets[:, None]).reshape(-1, 3)
    colors = colors.repeat(grid * grid, 1)
    n = means.shape[0]
    sh = torch.zeros(n, 16, 3)
    sh[:, 0] = (colors - 0.5) / 0.28209479177387814  # SH degree 0 gives the colour back
    sh[:, 1:] = torch.randn(n, 15, 3, generator=g) * 0.02
    viewmats = torch.from_numpy(data["viewmats"]).float()
    Ks = torch.from_numpy(data["Ks"]).float()
    width, height = int(data["width"]), int(data["height"])
    if size is not None:
        Ks, viewmats = Ks[:1].clone(), viewmats[:1]
        Ks[0, :2, :2] *= size[0] / width
        width, height = size
    Ks[:, 0, 2], Ks[:, 1, 2] = width / 2, height / 2
    d = dict(means=means, quats=torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1),
             scales=torch.rand(n, 3, generator=g) * 0.02, opacities=torch.rand(n, generator=g), colors=sh,
             viewmats=viewmats, Ks=Ks)
    d = {k: v.to(device) for k, v in d.items()}
    d.update(width=width, height=height)
    return d


def time_call(fn, device: str, repeats: int, warmup: int = 2) -> tuple[float, float]:
    """(median, min) wall seconds over ``repeats`` calls after ``warmup`` calls."""
    ts, _ = wall_times(fn, device, repeats, warmup)
    return statistics.median(ts), min(ts)


def renderer(impl: str, scene: dict, channel_chunk: int = 32, extra: dict | None = None):
    """``render(s)``: the tensors ``impl`` (splatkit, gsplat, gsplat_torch or gswarp) renders of
    scene ``s`` (the images first; their sum is the benchmark's loss), RGB+ED unless ``extra`` (more
    keyword arguments of rasterization, the same for every impl) says otherwise."""
    if impl == "gswarp":
        return gswarp_renderer(scene, extra or {})
    if impl == "splatkit":
        raster = splatkit.rasterization
    elif impl == "gsplat":
        from gsplat import rasterization as raster
    elif impl == "gsplat_torch":  # gsplat's PyTorch path (_rasterization), as on a machine without its CUDA build
        import sys
        from pathlib import Path

        peer = Path(__file__).resolve().parents[1] / "tests" / "peer"
        sys.path[:0] = [str(peer), str(peer / "shim")]
        # its binning and index walk are CUDA calls: splatkit's stand in; nerfacc: a torch stand-in
        import gsplat_plugin  # noqa: F401
        from gsplat.rendering import _rasterization as raster
    else:
        raise ValueError(impl)
    kwargs = {"render_mode": "RGB+ED", "channel_chunk": channel_chunk, **(extra or {})}

    def render(s: dict) -> list:
        img, alpha, _ = raster(**s, **kwargs)
        return [img, alpha]

    return render


def make_calls(impl: str, scene: dict, channel_chunk: int = 32, extra: dict | None = None):
    """(forward, forward+backward) closures rendering ``scene`` with ``impl`` (see :func:`renderer`)."""
    render = renderer(impl, scene, channel_chunk, extra)

    def fwd():
        with torch.no_grad():
            render(scene)

    leaves = {k: (v.detach().clone().requires_grad_(True) if k in ("means", "quats", "scales", "opacities", "colors") else v)
              for k, v in scene.items()}

    def fwd_bwd():
        sum(t.sum() for t in render(leaves)).backward()

    return fwd, fwd_bwd


def gswarp_settings(viewmat: torch.Tensor, K: torch.Tensor, width: int, height: int, sh_degree: int,
                    near: float = 0.01, far: float = 100.0):
    """gswarp's (the Inria API's) settings for an OpenCV camera: the transposed world-to-camera
    matrix, the OpenGL-style projection from the focal lengths (the principal point at the image
    centre, which that API assumes), and the camera centre."""
    from gswarp import GaussianRasterizationSettings

    tx, ty = width / (2 * float(K[0, 0])), height / (2 * float(K[1, 1]))
    P = torch.zeros(4, 4, device=viewmat.device)
    P[0, 0], P[1, 1], P[3, 2] = 1 / tx, 1 / ty, 1.0
    P[2, 2], P[2, 3] = far / (far - near), -far * near / (far - near)
    view = viewmat.T.contiguous()
    return GaussianRasterizationSettings(
        image_height=height, image_width=width, tanfovx=tx, tanfovy=ty, bg=torch.zeros(3, device=viewmat.device),
        scale_modifier=1.0, viewmatrix=view, projmatrix=(view @ P.T).contiguous(), sh_degree=sh_degree,
        campos=torch.linalg.inv(viewmat)[:3, 3].contiguous(), prefiltered=False, debug=False)


def gswarp_renderer(scene: dict, extra: dict):
    """``render(s)`` for gswarp (pure-Warp 3DGS, the Inria API, CUDA only): one call per camera of
    ``scene``, RGB [H, W, 3] from SH coefficients [N, K, 3] (the garden and hd suites)."""
    from gswarp import GaussianRasterizer

    if extra.get("render_mode") != "RGB" or scene["colors"].dim() != 3:
        raise ValueError("gswarp: RGB from SH coefficients only (the garden and hd suites)")
    rasterizers = [GaussianRasterizer(gswarp_settings(v, k, scene["width"], scene["height"], extra["sh_degree"]))
                   for v, k in zip(scene["viewmats"], scene["Ks"])]

    def render(s: dict) -> list:
        means2d = torch.zeros_like(s["means"], requires_grad=s["means"].requires_grad)
        return [r(means3D=s["means"], means2D=means2d, opacities=s["opacities"][:, None], shs=s["colors"],
                  scales=s["scales"], rotations=s["quats"])[0].permute(1, 2, 0) for r in rasterizers]

    return render


@torch.no_grad()
def image_difference(impl: str, scene: dict, extra: dict) -> float:
    """Mean |image - splatkit's image| of camera 0 (RGB), to show that the peers render the same scene."""
    one = {**scene, "viewmats": scene["viewmats"][:1], "Ks": scene["Ks"][:1]}
    shape = (one["height"], one["width"], -1)
    ref = renderer("splatkit", one, extra=extra)(one)[0].reshape(shape)
    return float((renderer(impl, one, extra=extra)(one)[0].reshape(shape) - ref).abs().mean())


def bench_one(impl: str, scene: dict, device: str, repeats: int, backward: bool, channel_chunk: int = 32,
              warmup: int = 2, extra: dict | None = None) -> dict:
    fwd, fwd_bwd = make_calls(impl, scene, channel_chunk, extra)
    out = {"impl": impl}
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    out["forward_s"], out["forward_min_s"] = time_call(fwd, device, repeats, warmup)
    if device.startswith("cuda"):
        out["forward_peak_mib"] = (torch.cuda.max_memory_allocated() - base) / 2**20
    if backward:
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        out["fwd_bwd_s"], out["fwd_bwd_min_s"] = time_call(fwd_bwd, device, repeats, warmup)
        if device.startswith("cuda"):
            out["fwd_bwd_peak_mib"] = (torch.cuda.max_memory_allocated() - base) / 2**20
    return out


def configs(suite: str):
    if suite == "cpu":
        yield dict(n=20_000, cameras=1, size=256, channels=32)
    elif suite == "workload":
        for d in (3, 32, 64, 128):
            yield dict(n=100_000, cameras=8, size=256, channels=d)
    elif suite == "sweep":
        base = dict(n=100_000, cameras=8, size=256, channels=32)
        for n in (10_000, 300_000, 1_000_000):
            yield {**base, "n": n}
        for c in (1, 4, 16):
            yield {**base, "cameras": c}
        for s in (128, 512):
            yield {**base, "size": s}
        for d in (1, 256):
            yield {**base, "channels": d}
    elif suite == "packed":
        for d in (3, 32):
            yield dict(n=1_000_000, cameras=8, size=256, channels=d)
    elif suite == "garden":
        yield dict(scene="garden", grid=1, channels=3)
    elif suite == "hd":
        yield dict(scene="garden", grid=3, channels=3, size=(1920, 1080))
    else:
        raise ValueError(suite)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--suite", default="cpu", choices=["cpu", "workload", "sweep", "packed", "garden", "hd"])
    ap.add_argument("--garden", default=None, help="gsplat's assets/test_garden.npz (the garden and hd suites)")
    ap.add_argument("--gsplat", action="store_true", help="also time gsplat.rasterization (needs CUDA: its PyTorch path still calls CUDA kernels)")
    ap.add_argument("--impls", default=None, help="comma-separated subset of splatkit,gsplat (overrides --gsplat)")
    ap.add_argument("--no-backward", action="store_true")
    ap.add_argument("--channel-chunk", type=int, default=32, help="rasterization(channel_chunk=...) for every impl")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2, help="untimed calls before each timing")
    ap.add_argument("--min-blocks", nargs="*", default=[], metavar="CH:FWD,BWD",
                    help="CUDA blocks per SM asked of splatkit's compositing kernels, e.g. 32:3,2")
    ap.add_argument("--channels", type=int, nargs="*", default=None, help="only these D of the suite")
    ap.add_argument("--ut", default="none", choices=["none", "plain", "distorted"],
                    help="project with the unscented transform (with_ut=True, packed=False); 'distorted' adds OpenCV "
                         "radial (k1 0.05, k2 -0.01) and tangential (1e-3, -1e-3) coefficients per camera")
    ap.add_argument("--eval3d", action="store_true",
                    help="composite along camera rays (with_eval3d=True, packed=False; with --ut gsplat's 3DGUT)")
    ap.add_argument("--out", default=None, help="write results as JSON here")
    args = ap.parse_args()
    from splatkit import _warp, compositing

    bounds = compositing.MIN_BLOCKS
    if args.min_blocks == ["-"]:  # compiler's choice everywhere
        bounds.clear()
        args.min_blocks = []
    for spec in args.min_blocks:
        ch, fb = spec.split(":")
        bounds[int(ch)] = tuple(int(x) for x in fb.split(","))
    impls = ["splatkit"] + (["gsplat"] if args.gsplat else [])
    if args.impls:
        impls = args.impls.split(",")
    results = []
    for cfg in configs(args.suite):
        if args.channels and cfg["channels"] not in args.channels:
            continue
        if cfg.get("scene") == "garden":
            if not args.garden:
                ap.error(f"--suite {args.suite}: give --garden PATH (gsplat's assets/test_garden.npz)")
            scene = garden_scene(args.garden, cfg["grid"], args.device, cfg.get("size"))
            cfg = {**cfg, "n": scene["means"].shape[0], "cameras": scene["viewmats"].shape[0],
                   "size": [scene["width"], scene["height"]]}
            extra = {"render_mode": "RGB", "sh_degree": 3}
        else:
            scene = tabletop_scene(device=args.device, **cfg)
            extra = {}
        if args.ut != "none":
            extra.update(with_ut=True, packed=False)
        if args.eval3d:
            extra.update(with_eval3d=True, packed=False)
        if args.ut == "distorted":
            C = scene["viewmats"].shape[0]
            extra["radial_coeffs"] = torch.tensor([0.05, -0.01, 0, 0, 0, 0], device=args.device).expand(C, 6).contiguous()
            extra["tangential_coeffs"] = torch.tensor([1e-3, -1e-3], device=args.device).expand(C, 2).contiguous()
        for impl in impls:
            try:
                r = bench_one(impl, scene, args.device, args.repeats, not args.no_backward, args.channel_chunk,
                              args.warmup, extra)
            except Exception as e:  # a peer that does not run here is reported, not fatal
                if impl == "splatkit":
                    raise
                r = {"impl": impl, "error": f"{type(e).__name__}: {e}"}
            if cfg.get("scene") == "garden" and "error" not in r:
                r["image_mean_abs_diff_vs_splatkit"] = image_difference(impl, scene, extra)
            r.update(cfg, channel_chunk=args.channel_chunk, ut=args.ut, eval3d=args.eval3d)
            if impl == "splatkit":
                r.update(lean_launch=getattr(_warp, "lean_launch_ok", bool)() if args.device.startswith("cuda") else False,
                         block_warps=compositing.BLOCK_WARPS,
                         tile_order=compositing.use_tile_order(args.device.split(":")[0], cfg["channels"]),
                         min_blocks={str(k): v for k, v in bounds.items()})
            results.append(r)
            print(json.dumps(r), flush=True)
    import warp as wp
    info = {
        "date": time.strftime("%Y-%m-%d"),
        "device": torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or platform.machine(),
        "torch": torch.__version__, "warp": wp.__version__, "splatkit": splatkit.__version__,
        "cpu_threads": __import__("splatkit._warp", fromlist=["cpu_threads"]).cpu_threads(),
        "repeats": args.repeats, "warmup": args.warmup,
    }
    try:
        import gsplat
        info["gsplat"] = gsplat.__version__
    except ImportError:
        pass
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"info": info, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
