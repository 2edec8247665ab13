"""Which decoder and loss design makes the PL-VAE latent carry the scene: trains the default
pretraining job once per variant (same data, seed and steps) and tabulates the latent diagnostics
(active units, KL per latent point, latent reliance) beside the held-out depth / RGB metrics.

    python benchmarks/latent_study.py                      # every variant, 800 steps each (CPU)
    python benchmarks/latent_study.py --steps 300 --variants full_skips detached default

Results: runs/latent_study/<variant>/metrics.json and runs/latent_study/table.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the data of the GPU configuration (48 samples of 24 generated scenes)
GEN24 = ["--data-dir", "data/gpu24", "--scenes", "24", "--frames", "2"]
#: the defaults before LayerNorm, the standardised P_sparse and the colour target (the rows measured
#: against them keep their flags relative to these)
BN = ["--point-norm", "batch", "--no-vae-standardize", "--vae-color-weight", "0"]
#: variant -> the flags of examples/pretrain.py that make it (the defaults fill in the rest);
#: ``<variant>_seed<k>`` is the same run at training seed k (see ``variant_flags``)
VARIANTS: dict[str, list[str]] = {
    # the U-Net as it was: encoder features at every decoder level, L_vae moving the encoder, KL in full
    "full_skips": [*BN, "--skip-levels", "99", "--no-detach-vae-target", "--kl-free-bits", "0"],
    "detached": [*BN, "--skip-levels", "99", "--kl-free-bits", "0"],  # L_vae target detached
    "skip0": [*BN, "--skip-levels", "0", "--kl-free-bits", "0"],  # positions only below the latent
    # the default: LayerNorm in the U-Net, P_sparse standardised for the PL-VAE, its colour target;
    # positions-only skips and 0.5 free nats per latent dimension
    "default": [],
    "default_fine": ["--model", "tiny_fine"],  # ~4x the latent points
    "default_offsets_only": ["--no-skip-coords"],  # the skips carry no absolute position
    # the skips' absolute coordinates blurred in training by N(0, 0.1^2) (normalised units, about 4 cm on the bundled tables)
    "default_coord_noise": ["--skip-coord-noise", "0.1"],
    "default_recoloured": ["--color-jitter", "1.0"],  # each object recoloured per step
    "default_turned": ["--yaw-jitter", "1.0"],  # each sample's world turned per step
    # the present default on generated scenes, where an object's colour cannot be told from where it lies
    "default_generated": [*GEN24],
    "default_generated_full_skips": [*GEN24, "--skip-levels", "99"],  # encoder features around the latent
    "default_generated_no_plvae": [*GEN24, "--no-plvae"],  # a deterministic bottleneck: P_sparse to the decoder
    "default_generated_kl_0.1": [*GEN24, "--kl-weight", "0.1"],  # a less noisy z
    "default_generated_3000": [*GEN24, "--steps", "3000"],
    "default_generated_fine": [*GEN24, "--model", "tiny_fine"],  # ~4x the latent points: finer colour in z
    "batch_norm": BN,  # the earlier default (BatchNorm, P_sparse as it is, no colour target)
    "standardized": [*BN, "--vae-standardize"],  # ... and the PL-VAE sees P_sparse standardised per channel
    "skip1": [*BN, "--skip-levels", "1"],  # encoder features at the finest level only
    # recoloured light: colours must come through z
    "default_light": [*BN, "--light-jitter", "1.0"],
    "default_albedo": [*BN, "--color-jitter", "1.0"],  # recoloured objects
    # turned worlds: positions no longer tell the objects apart
    "default_yaw": [*BN, "--yaw-jitter", "1.0"],
    # a sharper posterior for free: a less noisy z
    "free_bits_2": [*BN, "--kl-free-bits", "2.0"],
    # twice the schedule: does the decoder learn to read z later?
    "steps_1600": [*BN, "--steps", "1600"],
    # 48 samples of 24 generated scenes (random objects and colours: shape no longer tells colour),
    # the GPU configuration's data: python examples/pretrain.py --scenes 24 --frames 2 --data-dir data/gpu24 --steps 1
    "generated_24": [*BN, *GEN24],
    "generated_24_kl_0.1": [*BN, *GEN24, "--kl-weight", "0.1"],
    "generated_24_standardized": [*BN, *GEN24, "--vae-standardize"],
    # ... with input colours at every decoder level / at the finest one
    "generated_24_standardized_full_skips": [*BN, *GEN24, "--vae-standardize", "--skip-levels", "99"],
    "generated_24_standardized_skip1": [*BN, *GEN24, "--vae-standardize", "--skip-levels", "1"],
    # L_vae and L_KL train the PL-VAE only: the encoder learns from what the decoder restores through z
    "routed": [*BN, "--no-vae-grad-to-encoder"],
    "generated_24_standardized_routed": [*BN, *GEN24, "--vae-standardize", "--no-vae-grad-to-encoder"],
    "generated_24_standardized_routed_free_bits_2": [*BN, *GEN24, "--vae-standardize", "--no-vae-grad-to-encoder",
                                                     "--kl-free-bits", "2.0"],
    # L_vae's feature term as a mean over P_sparse's 128 channels instead of their sum (0.1 / 128)
    "generated_24_vae_feat_mean": [*BN, *GEN24, "--vae-feat-weight", "0.00078125"],
    "generated_24_standardized_routed_vae_feat_mean": [*BN, *GEN24, "--vae-standardize", "--no-vae-grad-to-encoder",
                                                       "--vae-feat-weight", "0.00078125"],
    # P_sparse's coordinates decoded from z^p alone: z^f is not needed to place the points
    "coord_from_position": [*BN, "--vae-coord-from-position"],
    "generated_24_standardized_routed_coord_from_position": [*BN, *GEN24, "--vae-standardize", "--no-vae-grad-to-encoder",
                                                             "--vae-coord-from-position"],
    "generated_24_coord_from_position": [*BN, *GEN24, "--vae-coord-from-position"],
    "generated_24_standardized_routed_coord_from_position_3000": [
        *BN, *GEN24, "--vae-standardize", "--no-vae-grad-to-encoder", "--vae-coord-from-position", "--steps", "3000"],
    # ... and nothing but the render trains z^f (beyond the KL over its free bits)
    "render_trained_z": [*BN, "--vae-standardize", "--no-vae-grad-to-encoder", "--vae-coord-from-position",
                         "--vae-feat-weight", "0.00078125"],
    "generated_24_render_trained_z": [*BN, *GEN24, "--vae-standardize", "--no-vae-grad-to-encoder",
                                      "--vae-coord-from-position", "--vae-feat-weight", "0.00078125"],
    # about 4x the latent points (one pooling stage fewer)
    "fine": [*BN, "--model", "tiny_fine"],
    "generated_24_standardized_fine": [*BN, *GEN24, "--vae-standardize", "--model", "tiny_fine"],
    # no PL-VAE: the decoder reads P_sparse as it is (positions-only skips): what a deterministic
    # bottleneck of the same points passes to the render
    "generated_24_no_plvae": [*BN, *GEN24, "--no-plvae"],
    # the PL-VAE also reconstructs each latent point's mean input colour; the positional skips
    # without absolute coordinates (offsets only); both
    "vae_color": [*BN, "--vae-color-weight", "1.0"],
    "offsets_only": [*BN, "--no-skip-coords"],
    "vae_color_offsets_only": [*BN, "--vae-color-weight", "1.0", "--no-skip-coords"],
    # ... with recoloured objects, so that the colours can come only from the input, through z
    "vae_color_albedo": [*BN, "--vae-color-weight", "1.0", "--color-jitter", "1.0"],
    "vae_color_10_albedo": [*BN, "--vae-color-weight", "10.0", "--color-jitter", "1.0"],
    # LayerNorm in the U-Net's stem, poolings and unpoolings (BatchNorm's statistics come from one scene)
    "layer_norm": [*BN, "--point-norm", "layer"],
    "layer_norm_vae_color": [*BN, "--point-norm", "layer", "--vae-color-weight", "1.0"],
    "layer_norm_standardized": [*BN, "--point-norm", "layer", "--vae-standardize"],
    "layer_norm_free_bits_2": [*BN, "--point-norm", "layer", "--kl-free-bits", "2.0"],
    "layer_norm_standardized_offsets_only": [*BN, "--point-norm", "layer", "--vae-standardize", "--no-skip-coords"],
    "generated_24_standardized_3000": [*BN, *GEN24, "--vae-standardize", "--steps", "3000"],
    "generated_24_standardized_full_skips_3000": [*BN, *GEN24, "--vae-standardize", "--skip-levels", "99", "--steps", "3000"],
}

COLUMNS = [("latent_active_units_f", "active mu_f", "{:d}"), ("latent_active_units_p", "active mu_p", "{:d}"),
           ("latent_kl_f", "KL f [nats/pt]", "{:.3f}"), ("latent_kl_p", "KL p [nats/pt]", "{:.3f}"),
           ("latent_reliance", "reliance", "{:.1%}"), ("latent_points", "M", "{:.0f}"),
           ("depth_l1_m", "depth L1 [cm]", "{:.2f}"), ("rgb_l1_all", "RGB L1", "{:.4f}"), ("rgb_l1", "RGB L1 workspace", "{:.4f}"),
           ("rgb_l1_mean_color_all", "mean-colour L1", "{:.4f}"), ("train_seconds", "train [s]", "{:.0f}")]


def variant_flags(name: str) -> list[str]:
    """The flags of variant ``name``: a ``VARIANTS`` key, or one with ``_seed<k>`` appended."""
    base, sep, seed = name.rpartition("_seed")
    if name not in VARIANTS and sep and seed.isdigit() and base in VARIANTS:
        return [*VARIANTS[base], "--seed", seed]
    if name not in VARIANTS:
        raise argparse.ArgumentTypeError(f"expected a variant of {list(VARIANTS)}, optionally with _seed<k>, got {name!r}")
    return VARIANTS[name]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), help="variants, each optionally with _seed<k>")
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--out-dir", default="runs/latent_study")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="flags passed to every run")
    args = ap.parse_args()
    try:
        flags = {name: variant_flags(name) for name in args.variants}
    except argparse.ArgumentTypeError as e:
        ap.error(f"--variants: {e}")
    out = Path(args.out_dir)
    rows = {}
    for name in args.variants:
        run = out / name
        cmd = [sys.executable, str(ROOT / "examples" / "pretrain.py"), "--steps", str(args.steps), "--out-dir", str(run),
               "--fresh", "--no-progress", *flags[name], *args.extra]
        print(" ".join(cmd), flush=True)
        tic = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        rows[name] = json.loads((run / "metrics.json").read_text())
        print(f"{name}: {time.perf_counter() - tic:.0f} s", {k: rows[name].get(k) for k, _, _ in COLUMNS}, flush=True)
    lines = ["| variant | flags | " + " | ".join(c[1] for c in COLUMNS) + " |",
             "| --- | --- |" + " --- |" * len(COLUMNS)]
    for name, m in rows.items():
        cells = []
        for key, _, fmt in COLUMNS:
            v = m.get(key)
            if v is None:
                cells.append("-")
            else:
                v = v * 100 if key == "depth_l1_m" else v
                cells.append(fmt.format(int(v) if "d}" in fmt else v))
        lines.append(f"| {name} | `{' '.join(flags[name])}` | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    (out / "table.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
