"""How much of the latent reliance is the measurement: re-measures ``latent_diagnostics`` on
trained checkpoints with other prior draws (``seed``), so the spread over draws can be read beside
the spread over training seeds.

    python benchmarks/latent_reliance_draws.py runs/pretrain/checkpoint.safetensors --draws 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from splatkit.data import TabletopDataset
from splatkit.pretrain import latent_diagnostics, load_pretrained


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--draws", nargs="+", type=int, default=[0, 1, 2, 3, 4], help="seeds of the prior draws")
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows, datasets = {}, {}
    for ckpt in args.checkpoints:
        module = load_pretrained(ckpt)
        cfg = module.cfg
        key = (cfg.data_dir, cfg.voxel_size)  # the checkpoints of one study share their data
        if key not in datasets:
            datasets[key] = TabletopDataset(Path(cfg.data_dir), voxel_size=cfg.voxel_size)
        dataset = datasets[key]
        rel = [latent_diagnostics(module, dataset, seed=s)["latent_reliance"] for s in args.draws]
        rows[ckpt] = {"training_seed": cfg.seed, "draws": args.draws, "reliance": [round(r, 6) for r in rel]}
        print(f"{ckpt} (training seed {cfg.seed}): " + ", ".join(f"{r:.2%}" for r in rel), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
