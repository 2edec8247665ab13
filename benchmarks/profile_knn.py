"""Host-side profile of splatkit.knn (cProfile over repeated calls): where the wall time goes.

    python benchmarks/profile_knn.py --device cuda --n 100000 --k 16 --out prof_knn.txt
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

import torch

from _timing import sync
from splatkit import knn


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--n", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    lines = []
    for n in args.n:
        pts = torch.rand(n, 3, generator=torch.Generator().manual_seed(0)).to(args.device)
        for _ in range(3):
            knn(pts, args.k)
        sync(args.device)
        t0 = time.perf_counter()
        for _ in range(10):
            knn(pts, args.k)
        sync(args.device)
        lines.append(f"n={n} k={args.k}: {(time.perf_counter() - t0) / 10 * 1e3:.2f} ms per call")
        pr = cProfile.Profile()
        pr.enable()
        for _ in range(10):
            knn(pts, args.k)
        sync(args.device)
        pr.disable()
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(18)
        lines.append(s.getvalue())
        print(lines[-2], flush=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines))


if __name__ == "__main__":
    main()
