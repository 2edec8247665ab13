"""kNN benchmark: splatkit.geometry.knn (Warp hash grid) vs scipy cKDTree and torch brute force.

All points are queries (self-kNN), timings are build + query, best of ``--repeats`` after one
warm-up call (kernel compile / load excluded).

    python benchmarks/knn.py --device cpu --out knn_cpu.json
    python benchmarks/knn.py --device cuda --out knn_cuda.json

CPU: splatkit with 1 thread and with all cores, cKDTree(workers=1), torch brute force (small N).
CUDA: splatkit vs torch brute force (cdist + topk in query chunks, up to --brute-max points).
Every splatkit result is checked against cKDTree (or brute force) distances on 2000 sampled rows
(``*_maxerr``: largest |squared distance difference|).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import torch

from _timing import wall_times
from splatkit.geometry import knn


def make_cloud(kind: str, n: int, seed: int = 0) -> torch.Tensor:
    """[n, 3] float32 points in about a unit box: "uniform" volume or "surface" (tabletop scene)."""
    g = torch.Generator().manual_seed(seed)
    if kind == "uniform":
        return torch.rand(n, 3, generator=g)
    if kind == "surface":  # a table top plus sphere and box surfaces on it, as fused depth views give
        n_table = n // 2
        n_sph = n // 4
        n_box = n - n_table - n_sph
        table = torch.cat([torch.rand(n_table, 2, generator=g), torch.zeros(n_table, 1)], 1)
        c = torch.rand(6, 3, generator=g) * torch.tensor([0.8, 0.8, 0.0]) + torch.tensor([0.1, 0.1, 0.08])
        d = torch.randn(n_sph, 3, generator=g)
        sph = c[torch.randint(0, 6, (n_sph,), generator=g)] + 0.07 * d / d.norm(dim=1, keepdim=True)
        face = torch.randint(0, 6, (n_box,), generator=g)
        u = torch.rand(n_box, 3, generator=g)
        u[torch.arange(n_box), face % 3] = (face // 3).float()  # a point on one face of the unit cube
        box = u * 0.15 + torch.tensor([0.6, 0.2, 0.0])
        return torch.cat([table, sph, box])[torch.randperm(n, generator=g)]
    raise ValueError(f"kind must be 'uniform' or 'surface', got {kind!r}")


def best_time(fn, device: str, repeats: int) -> tuple[float, object]:
    ts, out = wall_times(fn, device, repeats, warmup=1)
    return min(ts), out


def brute_force(points: torch.Tensor, k: int, chunk_bytes: float) -> tuple[torch.Tensor, torch.Tensor]:
    n = points.shape[0]
    rows = max(1, int(chunk_bytes // (4 * n)))
    ds, idx = [], []
    for s in range(0, n, rows):
        d = torch.cdist(points[s : s + rows], points).square_()
        v, i = torch.topk(d, k, dim=1, largest=False)  # sorted ascending
        ds.append(v)
        idx.append(i)
    return torch.cat(ds), torch.cat(idx)


def check(sqd: torch.Tensor, ref_sqd: torch.Tensor) -> float:
    """Largest |difference| of the sampled rows' squared distances (ties may permute indices)."""
    return float((sqd.double().cpu() - ref_sqd.double().cpu()).abs().max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 50_000, 100_000, 200_000, 1_000_000])
    ap.add_argument("--ks", type=int, nargs="+", default=[8, 16, 32])
    ap.add_argument("--kinds", nargs="+", default=["uniform", "surface"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, nargs="+", default=None,
                    help="CPU thread counts for splatkit (default: 1 and all available cores)")
    ap.add_argument("--brute-max", type=int, default=None,
                    help="largest N for torch brute force (default 20k on CPU, 200k on CUDA)")
    ap.add_argument("--algorithms", nargs="+", default=["auto"], choices=["auto", "grid", "brute"],
                    help="splatkit's knn(algorithm=...) to time; 'auto' gives the splatkit_t*_s keys, "
                         "the others splatkit_<algorithm>_t*_s")
    ap.add_argument("--no-scipy", action="store_true")
    ap.add_argument("--out", required=True, help="path of the JSON results")
    args = ap.parse_args()

    dev = args.device
    on_cuda = dev.startswith("cuda")
    brute_max = args.brute_max if args.brute_max is not None else (200_000 if on_cuda else 20_000)
    chunk_bytes = 2e9 if on_cuda else 2.5e8
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    threads = args.threads or ([1] if cores == 1 else [1, cores])
    if on_cuda:
        threads = [1]
    ckdtree = None
    if not args.no_scipy:
        try:
            from scipy.spatial import cKDTree as ckdtree
        except ImportError:
            print("scipy missing: no cKDTree baseline")

    meta = dict(
        device=dev,
        device_name=torch.cuda.get_device_name(dev) if on_cuda else platform.processor() or platform.machine(),
        cores=cores,
        torch=torch.__version__,
        python=platform.python_version(),
        date=time.strftime("%Y-%m-%d"),
    )
    import warp as wp

    meta["warp"] = wp.__version__
    results = []
    for kind in args.kinds:
        for n in args.sizes:
            cloud = make_cloud(kind, n)
            pts = cloud.to(dev)
            sample = torch.linspace(0, n - 1, 2000).long()
            for k in args.ks:
                row = dict(kind=kind, n=n, k=k)
                ref = None
                if ckdtree is not None:
                    arr = cloud.numpy()
                    if not on_cuda:  # timed baseline on the CPU only

                        def run_tree():
                            return ckdtree(arr).query(arr, k, workers=1)

                        row["ckdtree_w1_s"] = best_time(run_tree, "cpu", args.repeats)[0]
                    dd, _ = ckdtree(arr).query(arr[sample.numpy()], k)  # reference rows
                    ref = torch.from_numpy(dd).square()
                if n <= brute_max:
                    t, (bd, _) = best_time(lambda: brute_force(pts, k, chunk_bytes), dev, max(1, args.repeats // 2))
                    row["brute_s"] = t
                    if ref is None:
                        ref = bd[sample.to(dev)].cpu()
                for alg, th in [(a, th) for a in args.algorithms for th in threads]:
                    os.environ["SPLATKIT_CPU_THREADS"] = str(th)
                    t, (sd, _) = best_time(lambda: knn(pts, k, algorithm=alg), dev, args.repeats)
                    key = "splatkit" + ("" if alg == "auto" else f"_{alg}") + ("_s" if on_cuda else f"_t{th}_s")
                    row[key] = t
                    if ref is not None:
                        row[key.replace("_s", "_maxerr")] = check(sd[sample.to(dev)], ref)
                print(json.dumps(row), flush=True)
                results.append(row)
    with open(args.out, "w") as f:
        json.dump(dict(meta=meta, results=results), f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
