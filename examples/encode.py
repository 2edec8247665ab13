"""Encode point clouds into z_vae with a pretrained checkpoint.

    python examples/encode.py                                   # sample 0 of data/pretrain, runs/pretrain
    python examples/encode.py --checkpoint runs/pretrain/checkpoint.safetensors --points cloud.npy
    python examples/encode.py --sample 3 --out z.safetensors

``--points`` takes an .npy / .npz array [N, 6] (xyz in metres, rgb in [0, 1]) or [N, 3] (grey).
Prints the shapes and writes z_f [M, L], z_p [M, 3] (normalised coordinates), center and scale.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from splatkit.pretrain import encode, load_pretrained


def load_points(path: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(xyz [N, 3], rgb [N, 3]) float32 from an .npy / .npz file; errors name ``--points`` and the file."""
    p = Path(path)
    if not p.is_file():
        what = "a folder" if p.is_dir() else "not a file"
        raise ValueError(f"--points: {p} is {what}; expected an .npy or .npz array")
    try:
        arr = np.load(p, allow_pickle=False)
        if hasattr(arr, "files"):
            if not arr.files:
                raise ValueError("the .npz archive holds no array")
            arr = arr[arr.files[0]]
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"--points: cannot read {p} as .npy / .npz ({e})") from None
    if arr.ndim != 2 or arr.shape[1] not in (3, 6):
        raise ValueError(f"--points: expected an array [N, 3] or [N, 6], got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"--points: expected a numeric array, got dtype {arr.dtype}")
    xyz = torch.from_numpy(np.ascontiguousarray(arr[:, :3], dtype=np.float32))
    rgb = torch.from_numpy(np.ascontiguousarray(arr[:, 3:6], dtype=np.float32)) if arr.shape[1] == 6 \
        else torch.full_like(xyz, 0.5)
    return xyz, rgb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="runs/pretrain/checkpoint.safetensors")
    ap.add_argument("--points", default=None, help=".npy/.npz [N,6] or [N,3]; default: a dataset sample")
    ap.add_argument("--data-dir", default="data/pretrain")
    ap.add_argument("--sample", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default="z_vae.safetensors")
    args = ap.parse_args()

    # bad input ends in one line naming the flag or file, not a traceback
    try:
        module = load_pretrained(args.checkpoint, device=args.device)
    except (ValueError, OSError) as e:
        ap.error(f"--checkpoint: {e}")
    try:
        if args.points is None:
            from splatkit.data import TabletopDataset

            ds = TabletopDataset(args.data_dir, voxel_size=module.cfg.voxel_size)
            if not 0 <= args.sample < len(ds):
                raise ValueError(f"--sample: expected 0..{len(ds) - 1} ({args.data_dir} has {len(ds)} samples), "
                                 f"got {args.sample}")
            s = ds[args.sample]
            xyz, rgb = s["points"], s["colors"]
        else:
            xyz, rgb = load_points(args.points)
        z = encode(module, xyz.to(args.device), rgb.to(args.device))
    except (ValueError, TypeError, OSError) as e:
        ap.error(f"--points {args.points}: {e}" if args.points and not str(e).startswith("--") else str(e))
    for k, v in z.items():
        print(f"{k}: {list(v.shape)} {v.dtype}")
    save_file({k: v.detach().cpu().contiguous() for k, v in z.items()}, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
