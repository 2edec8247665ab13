"""Encode point clouds into z_vae with a pretrained checkpoint.

    python examples/encode.py                                   # sample 0 of data/pretrain, runs/pretrain
    python examples/encode.py --checkpoint runs/pretrain/checkpoint.safetensors --points cloud.npy
    python examples/encode.py --sample 3 --out z.safetensors

``--points`` takes an .npy / .npz array [N, 6] (xyz in metres, rgb in [0, 1]) or [N, 3] (grey).
Prints the shapes and writes z_f [M, L], z_p [M, 3] (normalised coordinates), center and scale.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from safetensors.torch import save_file

from splatkit.pretrain import encode, load_pretrained


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="runs/pretrain/checkpoint.safetensors")
    ap.add_argument("--points", default=None, help=".npy/.npz [N,6] or [N,3]; default: a dataset sample")
    ap.add_argument("--data-dir", default="data/pretrain")
    ap.add_argument("--sample", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="z_vae.safetensors")
    args = ap.parse_args()

    module = load_pretrained(args.checkpoint, device=args.device)
    if args.points is None:
        from splatkit.data import TabletopDataset

        s = TabletopDataset(args.data_dir, voxel_size=module.cfg.voxel_size)[args.sample]
        xyz, rgb = s["points"], s["colors"]
    else:
        arr = np.load(args.points)
        arr = arr[arr.files[0]] if hasattr(arr, "files") else arr
        if arr.ndim != 2 or arr.shape[1] not in (3, 6):
            raise ValueError(f"--points: expected an array [N, 3] or [N, 6], got shape {arr.shape}")
        xyz = torch.from_numpy(arr[:, :3]).float()
        rgb = torch.from_numpy(arr[:, 3:6]).float() if arr.shape[1] == 6 else torch.full_like(xyz, 0.5)
    z = encode(module, xyz.to(args.device), rgb.to(args.device))
    for k, v in z.items():
        print(f"{k}: {list(v.shape)} {v.dtype}")
    save_file({k: v.detach().cpu().contiguous() for k, v in z.items()}, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
