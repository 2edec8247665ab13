"""examples/train_scene.py with splatkit against gsplat in one process: steps/s and held-out PSNR/SSIM.

    # here (the scene tools render the bundled scene once): the views as one file
    python benchmarks/train_scene.py --save-data .gpu/g/ts_128x96.pt
    python benchmarks/train_scene.py --save-data .gpu/g/ts_320x240.pt --width 320 --height 240
    # on a CUDA machine (gsplat installed; OpenCV, TensorBoard and plyfile may be missing there)
    python benchmarks/train_scene.py --data ts_128x96.pt --device cuda --impls splatkit,gsplat --out ts.json

Each impl runs the example's `train_scene` unchanged except for what is compared: "splatkit" as it
is; "gsplat" with `gsplat.rasterization` in `render` and `gsplat.strategy` in place of
`splatkit.strategy`. SSIM (splatkit.losses.fused_ssim), Adam and the data are the same for both.
Without OpenCV, TensorBoard or plyfile the grids, logs and PLY are skipped (stand-ins that write
nothing), which the timings then exclude for both impls alike.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
import types
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _stub_missing() -> list[str]:
    """Stand-ins for the example's optional writers when the machine lacks them."""
    stubbed = []
    try:
        import cv2  # noqa: F401
    except ImportError:
        cv2 = types.ModuleType("cv2")
        cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA, cv2.COLOR_RGB2BGR = 0, 0, 0
        cv2.getTextSize = lambda text, font, scale, thick: ((8 * len(text), 8), 0)
        cv2.putText = lambda *a, **k: None
        cv2.imwrite = lambda *a, **k: True
        cv2.cvtColor = lambda img, code: img
        sys.modules["cv2"] = cv2
        stubbed.append("cv2")
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        tb = types.ModuleType("torch.utils.tensorboard")

        class SummaryWriter:
            def __init__(self, *a, **k):
                pass

            def __getattr__(self, name):
                return lambda *a, **k: None

        tb.SummaryWriter = SummaryWriter
        sys.modules["torch.utils.tensorboard"] = tb
        stubbed.append("tensorboard")
    return stubbed


def _example():
    spec = importlib.util.spec_from_file_location("train_scene_example", ROOT / "examples" / "train_scene.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--save-data", default=None, help="render the bundled scene and save its views here, then stop")
    ap.add_argument("--data", default=None, help="views saved by --save-data")
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--views", type=int, default=40)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--impls", default="splatkit,gsplat")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--strategy", default="default", choices=["default", "mcmc"])
    ap.add_argument("--out", default=None, help="JSON results")
    args = ap.parse_args()
    stubbed = _stub_missing()
    ts = _example()
    if args.save_data:
        cfg = ts.TrainSceneConfig(views=args.views, width=args.width, height=args.height)
        data = ts.load_data(cfg)
        # uint8 images keep the file small enough to carry; the example sees float32 in [0, 1]
        blob = {k: getattr(data, k) for k in ("Ks", "viewmats", "names", "points", "colors", "train", "test")}
        blob["images_u8"] = (data.images.clamp(0, 1) * 255 + 0.5).to(torch.uint8)
        torch.save(blob, args.save_data)
        print(f"saved {data.images.shape[0]} views of {data.width}x{data.height}, {data.points.shape[0]} points")
        return
    if args.data is None:
        ap.error("--data (or --save-data) is required")
    blob = torch.load(args.data, weights_only=False)
    images = blob.pop("images_u8").float() / 255.0
    data = ts.MultiViewScene(images=images, **blob)
    ts.load_data = lambda cfg: data
    if importlib.util.find_spec("plyfile") is None:
        ts.export_splats = lambda *a, **k: None
    own = {"render": ts.render, "DefaultStrategy": ts.DefaultStrategy, "MCMCStrategy": ts.MCMCStrategy}
    results = []
    for impl in args.impls.split(","):
        for k, v in own.items():
            setattr(ts, k, v)
        if impl == "gsplat":
            import gsplat
            import gsplat.strategy as gs

            def render(params, viewmats, Ks, width, height, sh_degree, cfg, absgrad=False):
                colors = torch.cat([params["sh0"], params["shN"]], 1)
                return gsplat.rasterization(
                    params["means"], params["quats"], torch.exp(params["scales"]), torch.sigmoid(params["opacities"]),
                    colors, viewmats, Ks, width, height, sh_degree=sh_degree, near_plane=cfg.near_plane,
                    far_plane=cfg.far_plane, packed=False, absgrad=absgrad)

            ts.render, ts.DefaultStrategy, ts.MCMCStrategy = render, gs.DefaultStrategy, gs.MCMCStrategy
        elif impl != "splatkit":
            raise ValueError(f"--impls: expected splatkit and/or gsplat, got {impl!r}")
        cfg = ts.TrainSceneConfig(steps=args.steps, eval_every=args.steps, strategy=args.strategy, device=args.device,
                                  out=f"/tmp/train_scene_{impl}", progress=False, views=args.views,
                                  width=data.width, height=data.height)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        tic = time.perf_counter()
        m = ts.train_scene(cfg)
        wall = time.perf_counter() - tic
        r = {"impl": impl, "psnr": m["psnr"], "ssim": m["ssim"], "num_gaussians": m["num_gaussians"],
             "train_seconds": m["train_seconds"], "steps_per_s": args.steps / m["train_seconds"], "wall_seconds": wall,
             "width": data.width, "height": data.height, "steps": args.steps, "strategy": args.strategy,
             "baseline_mean_color_psnr": m["baseline_mean_color_psnr"]}
        results.append(r)
        print(json.dumps(r), flush=True)
    import warp as wp

    info = {"date": time.strftime("%Y-%m-%d"), "torch": torch.__version__, "warp": wp.__version__, "stubbed": stubbed,
            "device": torch.cuda.get_device_name() if args.device.startswith("cuda") else args.device}
    try:
        import gsplat

        info["gsplat"] = gsplat.__version__
    except ImportError:
        pass
    if args.out:
        Path(args.out).write_text(json.dumps({"info": info, "results": results}, indent=1))


if __name__ == "__main__":
    main()
