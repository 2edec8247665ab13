"""Peak host memory of one rasterization call on the CPU, as a proxy for CUDA peak memory.

The CPU path allocates the same buffers as the CUDA path (plus the CPU compositing loops' packed
copy of the intersections, 24 B each, 48 B for 2DGS), and glibc returns large blocks to the
system, so the rise of the process's peak RSS over one call tracks the live-buffer peak that
``torch.cuda.max_memory_allocated`` measures on a GPU (once measured: 158 / 206 MiB here against
155 / 198 MiB on an H100 for the same code, D = 3 forward / forward+backward). Run each case in a
fresh process (the peak is per process):

    python benchmarks/memory_cpu.py --channels 3 --backward
    python benchmarks/memory_cpu.py --spread 3.0 --n 1000000 --size 128 --backward   # packed mode, few pairs visible

``--spread S`` renders a Gaussian blob of standard deviation S m around the ring's centre instead
of the tabletop (at S = 3 about a quarter of the (camera, Gaussian) pairs are visible).
``--2dgs`` renders the scene's Gaussians as surfels with ``rasterization_2dgs`` (packed unless
``--unpacked``), RGB, its normals and distortion map included in the loss:

    python benchmarks/memory_cpu.py --2dgs --spread 3.0 --n 1000000 --size 128 [--backward] [--unpacked]
"""

from __future__ import annotations

import argparse
import gc
import resource

from rasterize import make_calls, tabletop_scene


def surfel_calls(scene: dict, packed: bool):
    """(forward, forward+backward) closures of ``rasterization_2dgs`` on ``scene``."""
    import torch

    import splatkit

    def fwd():
        with torch.no_grad():
            splatkit.rasterization_2dgs(**scene, packed=packed)

    leaves = {k: (v.detach().clone().requires_grad_(True) if k in ("means", "quats", "scales", "opacities", "colors")
                  else v) for k, v in scene.items()}

    def fwd_bwd():
        img, alpha, normals, _, distort, _, _ = splatkit.rasterization_2dgs(**leaves, packed=packed)
        (img.sum() + alpha.sum() + normals.sum() + distort.sum()).backward()

    return fwd, fwd_bwd


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--channels", type=int, default=3)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--backward", action="store_true")
    ap.add_argument("--spread", type=float, default=None, help="a blob of this standard deviation (m) instead")
    ap.add_argument("--2dgs", dest="surfels", action="store_true", help="rasterization_2dgs instead")
    ap.add_argument("--unpacked", action="store_true", help="with --2dgs: packed=False")
    args = ap.parse_args()
    scene = tabletop_scene(args.n, args.cameras, args.size, args.channels, "cpu")
    if args.spread is not None:
        import torch

        g = torch.Generator().manual_seed(0)
        scene.update(means=torch.randn(args.n, 3, generator=g) * args.spread,
                     scales=torch.rand(args.n, 3, generator=g) * 0.02 + 0.005)
    def calls(sc):
        return surfel_calls(sc, not args.unpacked) if args.surfels else make_calls("splatkit", sc)
    fwd, fwd_bwd = calls(scene)
    small_f, small_fb = calls(tabletop_scene(2000, 1, 64, args.channels, "cpu"))
    (small_fb if args.backward else small_f)()  # load the kernels outside the measured call
    gc.collect()
    before = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                 int(open("/proc/self/statm").read().split()[1]) * resource.getpagesize() // 1024)
    (fwd_bwd if args.backward else fwd)()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    name = "fwd+bwd" if args.backward else "forward"
    kind = ("2DGS unpacked" if args.unpacked else "2DGS packed") if args.surfels else "3DGS"
    print(f"{kind} N={args.n} C={args.cameras} {args.size}px D={args.channels} {name}: "
          f"peak +{(peak - before) / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
