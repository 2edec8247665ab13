"""Downstream comparison on the Newton push task: frozen-encoder probe and ACT policies on z_vae.

    python examples/downstream.py                                   # tiny config, CPU, ~30 min
    python examples/downstream.py --checkpoint runs/pretrain/checkpoint.safetensors \\
        --ablation-checkpoint runs/pretrain_no_plvae/checkpoint.safetensors
    python examples/downstream.py --demos 4 --probe-episodes 2 --eval-episodes 2 --seeds 0 \\
        --bc-steps 20 --probe-steps 20 --out-dir runs/downstream_smoke            # smoke test, ~2 min

Steps: (1) pretraining checkpoints with and without the PL-VAE (used if present, else pretrained
here with ``--pretrain-steps``), (2) expert demonstrations and held-out probe episodes, (3) for each
encoder (z_vae, no_plvae, ptv3_scratch, pointnet) and seed: an attention probe on the frozen tokens
(object position, yaw, class) and an ACT policy trained by behaviour cloning and rolled out on
seeded episodes of two tasks (push the box, push the cylinder), (4) mean +- std over seeds, Mean S.R.
and Mean Rank (per-task rank by success rate, averaged over tasks; VC-1 / PCM protocol).
Writes ``results.json`` and ``results.md`` under ``--out-dir``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from splatkit import downstream as ds
from splatkit.scenes.push_task import TASK_CLASSES, PushTask, TaskConfig, run_episode

EVAL_SEED0 = 100_000  # rollout episodes: seeds EVAL_SEED0 + i (disjoint from demos and probe episodes)
PROBE_SEED0 = 50_000


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out-dir", default="runs/downstream")
    ap.add_argument("--checkpoint", default="runs/pretrain/checkpoint.safetensors", help="pretrained model with the PL-VAE")
    ap.add_argument("--ablation-checkpoint", default="runs/pretrain_no_plvae/checkpoint.safetensors",
                    help="pretrained model without the PL-VAE")
    ap.add_argument("--pretrain-steps", type=int, default=200, help="steps of a pretraining run made when a checkpoint is missing")
    ap.add_argument("--pretrain-data", default="data/pretrain")
    ap.add_argument("--encoders", default=",".join(ds.ENCODER_KINDS))
    ap.add_argument("--seeds", default="0,1,2", help="training seeds (policy/probe init, batch order)")
    ap.add_argument("--demos", type=int, default=32, help="expert episodes for training")
    ap.add_argument("--probe-episodes", type=int, default=8, help="held-out episodes for probe errors")
    ap.add_argument("--eval-episodes", type=int, default=8, help="rollouts per task and seed")
    ap.add_argument("--bc-steps", type=int, default=400)
    ap.add_argument("--probe-steps", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--no-progress", dest="progress", action="store_false")
    return ap.parse_args()


def ensure_checkpoint(path: str, plvae: bool, steps: int, data_dir: str, progress: bool) -> str:
    """Use ``path`` if it exists, else pretrain the tiny model there (bundled scenes, CPU)."""
    p = Path(path)
    if p.is_file():
        return str(p)
    from splatkit.data import TabletopDataset, build_dataset
    from splatkit.pretrain import PretrainConfig, train

    print(f"no checkpoint at {p}: pretraining {steps} steps (plvae={plvae})", flush=True)
    build_dataset(Path(data_dir), frames_per_scene=4, views=6, width=96, height=72, seed=0, progress=progress)
    cfg = PretrainConfig(data_dir=data_dir, out_dir=str(p.parent), steps=steps, plvae=plvae, progress=progress)
    train(cfg, TabletopDataset(Path(data_dir), voxel_size=cfg.voxel_size), resume=False)
    return str(p)


def mean_std(x) -> dict:
    a = np.asarray(x, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=0)), "values": a.tolist()}


def main() -> None:
    args = parse_args()
    torch.set_num_threads(1)  # beside Warp's CPU threads (see splatkit.pretrain.PretrainConfig.torch_threads)
    import warp as wp

    wp.config.quiet = True
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    kinds = [k.strip() for k in args.encoders.split(",") if k.strip()]
    bad = [k for k in kinds if k not in ds.ENCODER_KINDS]
    if bad:
        raise ValueError(f"--encoders: unknown {bad}; expected a subset of {ds.ENCODER_KINDS}")
    seeds = [int(s) for s in args.seeds.split(",")]
    t_start = time.time()
    timings: dict[str, float] = {}

    ckpts = {}
    if "z_vae" in kinds:
        ckpts["z_vae"] = ensure_checkpoint(args.checkpoint, True, args.pretrain_steps, args.pretrain_data, args.progress)
    if "no_plvae" in kinds:
        ckpts["no_plvae"] = ensure_checkpoint(args.ablation_checkpoint, False, args.pretrain_steps, args.pretrain_data, args.progress)
    timings["pretrain_s"] = time.time() - t_start

    t0 = time.time()
    tcfg = TaskConfig(width=args.width, height=args.height, num_views=args.views, horizon=args.horizon)
    task = PushTask(tcfg)
    demos, demo_results = ds.collect_demos(task, range(args.demos), args.chunk, progress=args.progress)
    probe_set, _ = ds.collect_demos(task, range(PROBE_SEED0, PROBE_SEED0 + args.probe_episodes), args.chunk)
    eval_seeds = list(range(EVAL_SEED0, EVAL_SEED0 + args.eval_episodes))
    tasks = {f"push_{name}": c for c, name in enumerate(TASK_CLASSES)}
    expert = {t: float(np.mean([run_episode(task, s, obj_class=c)["success"] for s in eval_seeds])) for t, c in tasks.items()}
    timings["demos_s"] = time.time() - t0
    print(f"demos: {len(demos)} steps from {args.demos} episodes, expert success on demos "
          f"{np.mean([r['success'] for r in demo_results]):.2f}, on eval episodes {expert}", flush=True)

    probe_tgt_train = ds.probe_targets(demos.states)
    probe_tgt_test = ds.probe_targets(probe_set.states)
    results: dict = {"probe": {}, "policy": {}}
    for kind in kinds:
        t0 = time.time()
        # probe: tokens of the frozen encoder as it comes (pretrained, or at its random init)
        enc = ds.make_encoder(kind, ckpts.get(kind), seed=seeds[0])
        tr = ds.encode_all(enc, demos.clouds, progress=args.progress)
        te = ds.encode_all(enc, probe_set.clouds)
        metrics = []
        for s in seeds:
            probe, losses = ds.train_probe(tr, probe_tgt_train, steps=args.probe_steps, seed=s)
            m = ds.evaluate_probe(probe, te, probe_tgt_test)
            m["loss_first10"], m["loss_last10"] = float(np.mean(losses[:10])), float(np.mean(losses[-10:]))
            metrics.append(m)
        results["probe"][kind] = {k: mean_std([m[k] for m in metrics]) for k in metrics[0]}
        results["probe"][kind]["tokens_per_cloud"] = float(np.mean([f.shape[0] for f, _ in tr]))
        timings[f"probe_{kind}_s"] = time.time() - t0
        print(f"[{kind}] probe: " + ", ".join(f"{k} {v['mean']:.4f}" for k, v in results["probe"][kind].items()
                                              if isinstance(v, dict)), flush=True)

        t0 = time.time()
        runs = []
        for s in seeds:
            enc_s = enc if not enc.trainable else ds.make_encoder(kind, ckpts.get(kind), seed=s)
            policy, losses = ds.train_policy(enc_s, demos, steps=args.bc_steps, batch_size=args.batch_size, seed=s,
                                             cfg=ds.PolicyConfig(chunk=args.chunk),
                                             cache=None if enc_s.trainable else tr, progress=args.progress)
            runner = ds.PolicyRunner(enc_s, policy, tcfg.max_step)
            per_task = {}
            dists = {}
            for t, c in tasks.items():
                r = ds.evaluate_policy(task, runner, eval_seeds, obj_class=c)
                per_task[t] = float(np.mean([x["success"] for x in r]))
                dists[t] = float(np.mean([x["final_distance"] for x in r]))
            runs.append({"seed": s, "success": per_task, "final_distance_m": dists,
                         "bc_loss_first10": float(np.mean(losses[:10])), "bc_loss_last10": float(np.mean(losses[-10:]))})
            print(f"[{kind}] seed {s}: success {per_task}, bc loss {runs[-1]['bc_loss_first10']:.3f} -> "
                  f"{runs[-1]['bc_loss_last10']:.3f}", flush=True)
        results["policy"][kind] = {
            "runs": runs,
            "success": {t: mean_std([r["success"][t] for r in runs]) for t in tasks},
            "overall": mean_std([np.mean(list(r["success"].values())) for r in runs]),
        }
        timings[f"policy_{kind}_s"] = time.time() - t0

    sr = {k: {t: v["success"][t]["mean"] for t in tasks} for k, v in results["policy"].items()}
    results["aggregate"] = ds.mean_sr_and_rank(sr)
    timings["total_s"] = time.time() - t_start
    results.update(config=vars(args), task=tcfg.__dict__, expert_success=expert, timings=timings,
                   checkpoints=ckpts, eval_seeds=eval_seeds, demo_steps=len(demos))
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    (out / "results.md").write_text(markdown(results, list(tasks)))
    print((out / "results.md").read_text())
    print(f"total {timings['total_s'] / 60:.1f} min; outputs in {out}")


def markdown(results: dict, tasks: list[str]) -> str:
    """The comparison tables (policy success and probe errors) as markdown."""
    pm = lambda d, f=".2f": f"{d['mean']:{f}} ± {d['std']:{f}}"  # noqa: E731
    lines = ["| encoder | " + " | ".join(f"S.R. {t}" for t in tasks) + " | S.R. overall | Mean S.R. | Mean Rank |",
             "|---" * (len(tasks) + 4) + "|"]
    for k, v in results["policy"].items():
        agg = results["aggregate"][k]
        lines.append(f"| {k} | " + " | ".join(pm(v["success"][t]) for t in tasks)
                     + f" | {pm(v['overall'])} | {agg['mean_sr']:.2f} | {agg['mean_rank']:.2f} |")
    lines.append("")
    lines.append(f"Expert success on the same rollout episodes: {results['expert_success']}")
    lines.append("")
    lines.append("| encoder (frozen) | position error [m] | xy error [m] | box yaw error [deg] | class accuracy | tokens |")
    lines.append("|---|---|---|---|---|---|")
    for k, v in results["probe"].items():
        lines.append(f"| {k} | {pm(v['position_mae_m'], '.4f')} | {pm(v['xy_mae_m'], '.4f')} | "
                     f"{pm(v['yaw_mae_deg'], '.1f')} | {pm(v['class_acc'])} | {v['tokens_per_cloud']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
