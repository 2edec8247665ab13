"""Registers, spills and instruction counts of the CUDA compositing kernels, without a GPU.

Warp compiles the CUDA variants ahead of time (NVRTC is inside Warp; no driver needed) and
``cuobjdump`` reads the cubins. ``cuobjdump`` comes with the CUDA toolkit, or with the ``triton``
wheel (``triton/backends/nvidia/bin``; put that on PATH).

    python benchmarks/cuda_resources.py --arch 90 --chunks 3 32 64
"""

from __future__ import annotations

import argparse
import glob
import shutil
import subprocess
import tempfile

import warp as wp

from splatkit.kernels import composite as K


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--chunks", type=int, nargs="+", default=[3, 32, 64])
    ap.add_argument("--min-blocks", type=int, nargs=2, default=[0, 0], metavar=("FWD", "BWD"),
                    help="CUDA blocks per SM asked of (forward, backward) by launch bounds")
    ap.add_argument("--stage-forward", action="store_true", help="the forward that stages its entries (<= 4 channels)")
    args = ap.parse_args()
    if shutil.which("cuobjdump") is None:
        raise SystemExit("cuobjdump not found on PATH (CUDA toolkit, or triton/backends/nvidia/bin)")
    print("| kernel | CH | registers | stack (spills) | shared | SASS instructions | SHFL | LDS |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for ch in args.chunks:
        for name, kern in zip(("forward", "backward"), K.composite_kernels(ch, True, tuple(args.min_blocks), args.stage_forward)):
            with tempfile.TemporaryDirectory() as out:
                wp.compile_aot_module(kern.module, arch=args.arch, module_dir=out)
                cubin = glob.glob(out + "/*.cubin")[0]
                usage = subprocess.run(["cuobjdump", "--dump-resource-usage", cubin], capture_output=True, text=True).stdout
                sass = subprocess.run(["cuobjdump", "--dump-sass", cubin], capture_output=True, text=True).stdout
            fields = dict(f.split(":") for f in next(line for line in usage.splitlines() if "REG:" in line).split())
            n_instr = sum(1 for line in sass.splitlines() if line.strip().startswith("/*") and ";" in line)
            print(f"| {name} | {ch} | {fields['REG']} | {fields['STACK']} B | {fields.get('SHARED', '?')} B | {n_instr} |"
                  f" {sass.count('SHFL')} | {sass.count('LDS')} |")


if __name__ == "__main__":
    main()
