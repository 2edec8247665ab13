"""Build the multi-view tabletop dataset from the bundled USD scenes, with contact sheets.

Each bundled scene is simulated in Newton (drop, settle, then alternating pusher sweeps and
re-drops) in its own process and rendered from randomised hemisphere views. A contact sheet per
frame (RGB, depth colour map, instance segmentation) goes to ``<out>/contact_sheets``. Rerunning
with the same arguments resumes an interrupted build.

    python examples/simulate.py                      # small default, a few minutes on 2 CPU cores
    python examples/simulate.py --frames 8 --views 8 --width 256 --height 192 --device cuda:0
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np

from splatkit.data import TabletopDataset, read_frame
from splatkit.scenes.dataset import RenderSettings, build_dataset
from splatkit.scenes.generate import bundled_scene_paths
from splatkit.scenes.render import contact_sheet


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/dataset"), help="dataset folder")
    ap.add_argument("--scenes", nargs="*", default=None, help=f"bundled names {sorted(bundled_scene_paths())} or .usda paths")
    ap.add_argument("--frames", type=int, default=4, help="frames per scene")
    ap.add_argument("--views", type=int, default=6, help="views per frame")
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--fovy", type=float, default=55.0, help="vertical field of view [deg]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2, help="processes (one scene each)")
    ap.add_argument("--device", default="cpu", help="Warp device: cpu or cuda:0")
    ap.add_argument("--no-sheets", action="store_true", help="skip the contact sheets")
    args = ap.parse_args()

    settings = RenderSettings(views=args.views, width=args.width, height=args.height, fovy=math.radians(args.fovy))
    t0 = time.perf_counter()
    root = build_dataset(
        args.out,
        scenes=args.scenes,
        frames_per_scene=args.frames,
        seed=args.seed,
        workers=args.workers,
        device=args.device,
        settings=settings,
    )
    wall = time.perf_counter() - t0

    ds = TabletopDataset(root)
    sim_s = render_s = 0.0
    sheets = root / "contact_sheets"
    sheets.mkdir(exist_ok=True)
    for i in range(len(ds)):
        fd = ds.frame_dir(i)
        meta = json.loads((fd / "meta.json").read_text())
        sim_s += meta["timing_s"]["simulate"]
        render_s += meta["timing_s"]["render"]
        if not args.no_sheets:
            f = read_frame(fd)
            rgb = (f["images"].numpy() * 255).round().astype(np.uint8)
            sheet = contact_sheet(rgb, f["depths"].numpy(), f["segmentation"].numpy(), max_depth=1.5)
            cv2.imwrite(str(sheets / f"{fd.parent.name}_{fd.name}.png"), sheet[..., ::-1])
    n = len(ds)
    print(f"{n} frames x {args.views} views at {args.width}x{args.height} in {root} ({wall:.1f} s wall)")
    if n:
        print(
            f"per frame: simulate {sim_s / n:.3f} s, render {render_s / n:.3f} s "
            f"-> {n / max(sim_s + render_s, 1e-9):.1f} frames/s per process (excluding start-up)"
        )
    sample = ds[0]
    print("sample:", {k: tuple(v.shape) for k, v in sample.items()})


if __name__ == "__main__":
    main()
