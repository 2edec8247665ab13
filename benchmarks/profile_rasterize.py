"""Kernel-level profile of one rasterization call (torch.profiler, CUDA activity): where the time goes.
With ``--host``, a cProfile of the Python side instead (where the host time per call goes); with
``--api``, the torch profiler's table by self CPU time (CUDA runtime calls such as cudaMalloc,
cudaFree or cudaStreamSynchronize show where the host blocks).

    python benchmarks/profile_rasterize.py --impls splatkit,gsplat --channels 3 32 --out prof.txt
    python benchmarks/profile_rasterize.py --host --channels 3 --out host.txt
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats

import torch
from torch.profiler import ProfilerActivity, profile

from rasterize import make_calls, tabletop_scene


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--impls", default="splatkit")
    ap.add_argument("--channels", type=int, nargs="+", default=[3, 32, 128])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--host", action="store_true", help="cProfile the host side instead")
    ap.add_argument("--api", action="store_true", help="sort the profile by self CPU time (host blocking)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    lines = []
    for d in args.channels:
        scene = tabletop_scene(args.n, args.cameras, args.size, d, "cuda")
        for impl in args.impls.split(","):
            fwd, fwd_bwd = make_calls(impl, scene)
            for name, fn in (("forward", fwd), ("fwd+bwd", fwd_bwd)):
                for _ in range(3):
                    fn()
                torch.cuda.synchronize()
                if args.host:
                    pr = cProfile.Profile()
                    pr.enable()
                    for _ in range(5):
                        fn()
                    torch.cuda.synchronize()
                    pr.disable()
                    buf = io.StringIO()
                    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(30)
                    table = buf.getvalue()
                else:
                    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
                        for _ in range(5):
                            fn()
                        torch.cuda.synchronize()
                    table = prof.key_averages().table(sort_by="self_cpu_time_total" if args.api else "cuda_time_total",
                                                      row_limit=40 if args.api else 25, max_name_column_width=60)
                lines.append(f"===== {impl} {name} D={d} (5 calls) =====\n{table}\n")
                print(lines[-1][:3000], flush=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines))


if __name__ == "__main__":
    main()
