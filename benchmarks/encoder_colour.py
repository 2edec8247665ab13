"""Can the pretraining encoder carry the input colours at all? The tiny PTv3 encoder with a linear
head, trained alone to regress each latent point's colour (the mean colour of the input points that
pooled into it), against a ridge probe of the same encoder at random init.

The samples are split as in ``latent_probe.py`` (the first 75% train, the rest held out); one
sample per step, AdamW. Reported on the held-out samples: the head's L1 (summed over RGB, averaged
over latent points), the L1 of each sample's mean colour, R^2, and the random-init probe's R^2.

    python benchmarks/encoder_colour.py --data-dir data/pretrain
    python benchmarks/encoder_colour.py --data-dir data/pretrain --norm layer --lr 1e-3
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torch import Tensor, nn

from latent_probe import TRAIN_FRACTION, ridge_r2
from splatkit.data import TabletopDataset
from splatkit.models import build_model
from splatkit.models.model import latent_point_colors
from splatkit.pretrain import subsample


def layer_norms(module: nn.Module) -> None:
    """Every BatchNorm1d below ``module`` replaced by a LayerNorm of the same width."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm1d):
            setattr(module, name, nn.LayerNorm(child.num_features))
        else:
            layer_norms(child)


def features_and_colours(model, sample: dict) -> tuple[Tensor, Tensor]:
    """P_sparse [M, C] of ``sample`` and its latent points' mean input colours [M, 3]."""
    out, sparse, inverse = model._encode({"coord": sample["points"], "color": sample["colors"]})
    return out["sparse_feat"], latent_point_colors(sparse, inverse, sample["colors"].float())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--model", default="tiny")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--norm", choices=("batch", "layer"), default="batch")
    ap.add_argument("--max-points", type=int, default=6000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    dataset = TabletopDataset(args.data_dir, voxel_size=0.01)
    gen = torch.Generator().manual_seed(0)
    samples = [subsample(dataset[i], args.max_points, gen) for i in range(len(dataset))]
    split = int(len(samples) * TRAIN_FRACTION)
    model = build_model(args.model)
    if args.norm == "layer":
        layer_norms(model.encoder)
    with torch.no_grad():
        model.eval()
        init = [features_and_colours(model, s) for s in samples]
    def cat(rows: list, k: int) -> Tensor:
        return torch.cat([r[k] for r in rows])

    init_r2 = ridge_r2(cat(init[:split], 0), cat(init[:split], 1), cat(init[split:], 0), cat(init[split:], 1))
    head = nn.Linear(model.encoder.out_channels, 3)
    opt = torch.optim.AdamW([*model.encoder.parameters(), *head.parameters()], lr=args.lr)
    model.train()
    tic, losses = time.perf_counter(), []
    for step in range(args.steps):
        feat, colour = features_and_colours(model, samples[step % split])
        loss = (head(feat) - colour).abs().sum(1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    model.eval()
    with torch.no_grad():
        rows = [features_and_colours(model, s) for s in samples[split:]]
        pred, colour = head(cat(rows, 0)), cat(rows, 1)
        const = torch.cat([(c - c.mean(0)).abs().sum(1) for _, c in rows]).mean()
    result = {"steps": args.steps, "lr": args.lr, "norm": args.norm,
              "train_l1_last50": round(sum(losses[-50:]) / len(losses[-50:]), 4),
              "test_l1": round(float((pred - colour).abs().sum(1).mean()), 4),
              "test_l1_sample_mean_colour": round(float(const), 4),
              "test_r2": round(float(1 - ((pred - colour) ** 2).sum() / ((colour - colour.mean(0)) ** 2).sum()), 4),
              "random_init_probe_r2": round(init_r2, 4), "seconds": round(time.perf_counter() - tic, 1)}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
