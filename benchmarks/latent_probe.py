"""What each stage of a pretrained model knows of the input colours: linear probes on held-out scenes.

For every latent point the target is the mean colour of the input points nearest to it (the
cloud's points assigned to their nearest latent point, normalised coordinates). A ridge regression
(lambda 1e-2 on standardised inputs) is fitted on the first 75% of the samples and scored (R^2) on
the rest, which on a generated dataset are other scenes. Probed: the latent points' positions (and a
Fourier embedding of them: what position alone tells), P_sparse (the encoder's output), the PL-VAE
input, mu_f and the decoder's input P^_sparse; and per input point P_dense against its own colour.

    python benchmarks/latent_probe.py runs/pretrain/checkpoint.safetensors --data-dir data/pretrain
"""

from __future__ import annotations

import argparse
import json

import torch
from torch import Tensor

from splatkit.data import TabletopDataset
from splatkit.downstream import sine_embedding
from splatkit.pretrain import load_pretrained, subsample

RIDGE = 1e-2
TRAIN_FRACTION = 0.75


def ridge_r2(x_train: Tensor, y_train: Tensor, x_test: Tensor, y_test: Tensor, lam: float = RIDGE) -> float:
    """R^2 on the test rows of a ridge regression fitted on the training rows (float64)."""
    x_train, y_train, x_test, y_test = (t.double() for t in (x_train, y_train, x_test, y_test))
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    a = torch.nn.functional.pad((x_train - mean) / std, (0, 1), value=1.0)
    b = torch.nn.functional.pad((x_test - mean) / std, (0, 1), value=1.0)
    w = torch.linalg.solve(a.T @ a + lam * len(a) * torch.eye(a.shape[1], dtype=a.dtype), a.T @ y_train)
    return float(1.0 - ((b @ w - y_test) ** 2).sum() / ((y_test - y_train.mean(0)) ** 2).sum())


def fourier(x: Tensor) -> Tensor:
    """Normalised positions [n, 3] -> [n, 27]: x and the sines and cosines of 2^j pi x, j = 0..3."""
    return torch.cat([x, sine_embedding(x, num_freqs=4, max_wavelength=2.0)], 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--out", default=None, help="write the R^2 values here as JSON")
    args = ap.parse_args()
    module = load_pretrained(args.checkpoint)
    dataset = TabletopDataset(args.data_dir, voxel_size=module.cfg.voxel_size)
    gen = torch.Generator().manual_seed(0)
    rows = []
    with torch.no_grad():
        for i in range(len(dataset)):
            s = subsample(dataset[i], module.cfg.max_points, gen)
            out = module.model({"coord": s["points"], "color": s["colors"]})
            nearest = torch.cdist(out["coord_norm"], out["sparse_coord"]).argmin(1)
            m = out["sparse_coord"].shape[0]
            count = torch.zeros(m).index_add_(0, nearest, torch.ones(len(nearest)))
            color = torch.zeros(m, 3).index_add_(0, nearest, s["colors"].float()) / count.clamp_min(1)[:, None]
            keep = count > 0
            row = {"position": out["sparse_coord"], "position_fourier": fourier(out["sparse_coord"]),
                   "p_sparse": out["sparse_feat"]}
            if "mu_f" in out:
                row.update(vae_input=out["vae_feat"], mu_f=out["mu_f"], decoder_input=out["decoder_feat"])
            row = {k: v[keep] for k, v in row.items()}
            row.update(color=color[keep], dense=out["feat"], dense_fourier=fourier(out["coord_norm"]),
                       point_color=s["colors"].float())
            rows.append(row)
    split = int(len(rows) * TRAIN_FRACTION)
    train, test = rows[:split], rows[split:]

    def probe(key: str, target: str) -> float:
        return round(ridge_r2(torch.cat([r[key] for r in train]), torch.cat([r[target] for r in train]),
                              torch.cat([r[key] for r in test]), torch.cat([r[target] for r in test])), 4)

    result = {key: probe(key, "color") for key in rows[0] if key not in ("color", "dense", "dense_fourier", "point_color")}
    result["p_dense_point"] = probe("dense", "point_color")
    result["position_fourier_point"] = probe("dense_fourier", "point_color")
    result.update(samples_train=split, samples_test=len(rows) - split)
    print(json.dumps(result))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
