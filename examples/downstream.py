"""Downstream comparison on the Newton push task: frozen-encoder probes and ACT policies, paired statistics.

    # the pre-registered study (issue 19): 3 pretraining seeds per pretrained arm, 3 policy seeds,
    # 200 paired episodes per task; checkpoints at runs/pretrain_seeds/<arm>/seed<k>/checkpoint.safetensors
    python examples/downstream.py --pretrain-root runs/pretrain_seeds --pretrain-seeds 0,1,2 \\
        --policy-seeds 0,1,2 --eval-episodes 200 --workers 2 --out-dir runs/downstream_paired
    # explicit checkpoint lists (one per pretraining seed), e.g. for two arms only
    python examples/downstream.py --arms z_vae,no_plvae,blind \\
        --checkpoints z_vae=runs/a0/checkpoint.safetensors,runs/a1/checkpoint.safetensors \\
        --checkpoints no_plvae=runs/b0/checkpoint.safetensors,runs/b1/checkpoint.safetensors
    # smoke test (minutes): tiny sizes, one checkpoint
    python examples/downstream.py --checkpoints z_vae=runs/pretrain/checkpoint.safetensors \\
        --arms z_vae,blind,positions_only --init-seeds 0 --policy-seeds 0 --demos 4 --probe-episodes 2 \\
        --eval-episodes 2 --bc-steps 20 --probe-steps 20 --n-boot 1000 --out-dir runs/downstream_smoke
    python examples/downstream.py ... --dry-run       # print the design and the job count, run nothing

Arms (``--arms``, default all): z_vae, no_plvae, no_geometry, positions_only (read pretraining
checkpoints; positions_only reads z_vae's), random_frozen, ptv3_scratch, pointnet, blind (no
checkpoint). Every arm's runs are a grid of *units* x policy seeds: a unit is a pretraining seed's
checkpoint, or for the arms without one an init seed (``--init-seeds``; see
``splatkit.downstream.BLIND_UNIT_STRIDE``), so by default every arm has the same number of runs.

Steps: (1) expert demonstrations (``--demos`` episodes, seeds 0..), held-out probe episodes
(``--probe-episodes``, object class alternating, so the classes are balanced) and the rollout
episodes (``--eval-episodes`` seeds from 100000, each rolled out once per task with the object class
forced: push_box, push_cylinder); (2) jobs: the expert on the rollout episodes, one probe job per
(arm, unit) (``--probe-seeds`` probes) and one policy job per (arm, unit, policy seed): behaviour
cloning, then a rollout on every episode, recording each success bit; (3) statistics: per arm the
Wilson 95 % interval and the hierarchical bootstrap interval; the comparisons named in advance,
z_vae against no_plvae, ptv3_scratch and pointnet (Holm-adjusted over these three), and the
controls, z_vae against blind, positions_only, random_frozen and no_geometry: difference, paired
bootstrap 95 % CI and p, and McNemar's exact test on episode-level majorities (see
``splatkit.downstream.compare_arms``).

Jobs run in this process (``--workers 1``) or in worker processes (identical results). Each job's
result is saved under ``<out-dir>/jobs/`` with a fingerprint of its settings and checkpoint weights and the
sha1 of the code (the sources of splatkit, splatkit.scenes and splatkit.kernels), and reused by a
later run with the same fingerprint and code (``--fresh``: never; ``--ignore-code-changes``: whatever
the code), so an interrupted study resumes, and disjoint
``--arms`` runs into one ``--out-dir`` (on several machines, say) are combined by a final run.
Writes ``results.json`` (every success bit, per arm and run, and all statistics) and ``results.md``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from splatkit import downstream as ds
from splatkit.scenes.push_task import TASK_CLASSES, PushTask, TaskConfig

EVAL_SEED0 = 100_000  # rollout episodes: seeds EVAL_SEED0 + i (disjoint from demos and probe episodes)
PROBE_SEED0 = 50_000
ARMS = ("z_vae", "no_plvae", "no_geometry", "positions_only", "random_frozen", "ptv3_scratch", "pointnet", "blind")
OURS = "z_vae"
PRIMARY = ("no_plvae", "ptv3_scratch", "pointnet")  # the comparisons named in advance (issue 19)
CONTROLS = ("blind", "positions_only", "random_frozen", "no_geometry")
CKPT_ARMS = ("z_vae", "no_plvae", "no_geometry")  # arms that own checkpoints (positions_only reads z_vae's)
#: pretraining flags of each checkpoint arm, for checkpoints made here with --pretrain-steps
PRETRAIN_FLAGS = {"z_vae": dict(plvae=True, reasoned_geometry=True), "no_plvae": dict(plvae=False, reasoned_geometry=True),
                  "no_geometry": dict(plvae=True, reasoned_geometry=False)}
PRETRAIN_CMD = {"z_vae": "", "no_plvae": " --no-plvae", "no_geometry": " --no-reasoned-geometry"}


def ints(s: str) -> list[int]:
    return [int(x) for x in s.split(",") if x.strip()]


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out-dir", default="runs/downstream")
    ap.add_argument("--arms", "--encoders", dest="arms", default=",".join(ARMS), help="comma-separated arms")
    ap.add_argument("--checkpoints", action="append", default=[], metavar="ARM=PATH[,PATH...]",
                    help="one checkpoint per pretraining seed for ARM (z_vae, no_plvae, no_geometry); repeatable")
    ap.add_argument("--pretrain-root", default=None,
                    help="checkpoints at ROOT/<arm>/seed<k>/checkpoint.safetensors for k in --pretrain-seeds")
    ap.add_argument("--pretrain-seeds", default="0,1,2", help="pretraining seeds k of the --pretrain-root layout")
    ap.add_argument("--checkpoint", default="runs/pretrain/checkpoint.safetensors",
                    help="z_vae's single checkpoint when neither --checkpoints z_vae=... nor --pretrain-root is given")
    ap.add_argument("--ablation-checkpoint", default="runs/pretrain_no_plvae/checkpoint.safetensors",
                    help="no_plvae's single checkpoint, likewise")
    ap.add_argument("--no-geometry-checkpoint", default="runs/pretrain_no_geometry/checkpoint.safetensors",
                    help="no_geometry's single checkpoint, likewise")
    ap.add_argument("--pretrain-steps", type=int, default=0,
                    help="> 0: pretrain a missing checkpoint here for this many steps (tiny model, CPU); "
                         "0: a missing checkpoint is an error")
    ap.add_argument("--pretrain-data", default="data/pretrain")
    ap.add_argument("--init-seeds", default=None,
                    help="units of the arms without a checkpoint (default: as many as z_vae's pretraining seeds, 0..)")
    ap.add_argument("--policy-seeds", "--seeds", dest="policy_seeds", default="0,1,2",
                    help="policy seeds (policy init and batch order)")
    ap.add_argument("--probe-seeds", default="0,1,2")
    ap.add_argument("--demos", type=int, default=32, help="expert episodes for training")
    ap.add_argument("--probe-episodes", type=int, default=16, help="held-out episodes for probe errors (classes alternate)")
    ap.add_argument("--eval-episodes", type=int, default=200, help="rollout episodes per task, the same for every arm")
    ap.add_argument("--bc-steps", type=int, default=400)
    ap.add_argument("--probe-steps", type=int, default=200)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--chunk", type=int, default=4)
    ap.add_argument("--model", default="tiny", help="model config of random_frozen and ptv3_scratch")
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--horizon", type=int, default=16)
    ap.add_argument("--workers", type=int, default=1, help="worker processes for the jobs (results are identical)")
    ap.add_argument("--cpu-threads", type=int, default=None, help="SPLATKIT_CPU_THREADS per worker (default cores // workers)")
    ap.add_argument("--n-boot", type=int, default=10000, help="bootstrap replicates")
    ap.add_argument("--stats-seed", type=int, default=0)
    ap.add_argument("--fresh", action="store_true", help="ignore saved job results in <out-dir>/jobs")
    ap.add_argument("--ignore-code-changes", action="store_true",
                    help="reuse saved jobs made by other versions of the code (results.json lists the versions used)")
    ap.add_argument("--dry-run", action="store_true", help="print the design and the number of jobs, run nothing")
    ap.add_argument("--no-progress", dest="progress", action="store_false")
    return ap.parse_args(argv)


# ------------------------------------------------------------------------------------------------
# design: arms, units, checkpoints
# ------------------------------------------------------------------------------------------------


def ensure_checkpoint(path: Path, arm: str, seed: int, steps: int, data_dir: str, progress: bool) -> None:
    """Pretrain the tiny model at ``path`` (bundled scenes, CPU) with ``arm``'s flags and ``seed``."""
    from splatkit.data import TabletopDataset
    from splatkit.scenes.dataset import build_dataset
    from splatkit.pretrain import PretrainConfig, train

    print(f"no checkpoint at {path}: pretraining {steps} steps ({arm}, seed {seed})", flush=True)
    build_dataset(Path(data_dir), frames_per_scene=4, views=6, width=96, height=72, seed=0, progress=progress)
    cfg = PretrainConfig(data_dir=data_dir, out_dir=str(path.parent), steps=steps, seed=seed, progress=progress,
                         **PRETRAIN_FLAGS[arm])
    train(cfg, TabletopDataset(Path(data_dir), voxel_size=cfg.voxel_size), resume=False)


def checkpoint_lists(args: argparse.Namespace, arms: list[str]) -> dict[str, list[tuple[str, str]]]:
    """``{checkpoint arm: [(unit label, path)]}`` for the checkpoint arms the requested arms need."""
    need = [a for a in CKPT_ARMS if a in arms or (a == "z_vae" and "positions_only" in arms)]
    given: dict[str, list[str]] = {}
    for spec in args.checkpoints:
        arm, sep, paths = spec.partition("=")
        if not sep or arm not in CKPT_ARMS:
            raise SystemExit(f"--checkpoints: expected ARM=PATH[,PATH...] with ARM in {CKPT_ARMS}, got {spec!r}")
        given.setdefault(arm, []).extend(p for p in paths.split(",") if p)
    single = {"z_vae": args.checkpoint, "no_plvae": args.ablation_checkpoint, "no_geometry": args.no_geometry_checkpoint}
    out: dict[str, list[tuple[str, str]]] = {}
    for arm in need:
        if arm in given:
            items = [(None, p) for p in given[arm]]
        elif args.pretrain_root:
            items = [(k, str(Path(args.pretrain_root) / arm / f"seed{k}" / "checkpoint.safetensors"))
                     for k in ints(args.pretrain_seeds)]
        else:
            items = [(None, single[arm])]
        if len({p for _, p in items}) != len(items):
            raise SystemExit(f"{arm}: the same checkpoint is listed twice: {[p for _, p in items]}")
        rows = []
        for k, p in items:
            if not Path(p).is_file():
                if args.pretrain_steps > 0 and not args.dry_run:
                    ensure_checkpoint(Path(p), arm, 0 if k is None else k, args.pretrain_steps, args.pretrain_data,
                                      args.progress)
                elif not args.dry_run:
                    raise SystemExit(f"{arm}: no checkpoint at {p}. Pretrain it, e.g. `python examples/pretrain.py "
                                     f"--seed {0 if k is None else k}{PRETRAIN_CMD[arm]} --out-dir {Path(p).parent}`, "
                                     f"or pass --pretrain-steps N to pretrain it here")
            rows.append((k, p))
        out[arm] = rows
    return out


def describe_checkpoints(ckpts: dict[str, list[tuple]]) -> dict[str, list[dict]]:
    """Label each checkpoint by its pretraining seed, check its flags against the arm, warn on repeats."""
    info: dict[str, list[dict]] = {}
    for arm, rows in ckpts.items():
        items = []
        for k, p in rows:
            d = {"path": p}
            if Path(p).is_file():
                d.update(ds.checkpoint_flags(p))
                want = PRETRAIN_FLAGS[arm]
                bad = {f: d[f] for f in want if d[f] != want[f]}
                if bad:
                    raise SystemExit(f"{arm}: checkpoint {p} has {bad}; {arm} needs {want}")
                d["sha1"] = ds.weights_sha1(p)
            d["label"] = f"seed{d.get('seed', k if k is not None else '?')}"
            items.append(d)
        labels = [d["label"] for d in items]
        if len(set(labels)) != len(labels):
            print(f"WARNING: {arm}: checkpoints share a pretraining seed ({labels}); they are not independent "
                  "pretraining seeds. Labelling them by position.", flush=True)
            for i, d in enumerate(items):
                d["label"] = f"{i}:{d['label']}"
        by_sha: dict[str, list[str]] = {}
        for d in items:
            if "sha1" in d:
                by_sha.setdefault(d["sha1"], []).append(d["path"])
        same = [paths for paths in by_sha.values() if len(paths) > 1]
        if same:
            raise SystemExit(f"{arm}: these checkpoints hold the same weights: {same}")
        info[arm] = items
    return info


def units_of(arms: list[str], ckpt_info: dict[str, list[dict]], init_seeds: list[int]) -> dict[str, list[tuple]]:
    """``{arm: [(unit, checkpoint or None)]}``."""
    out = {}
    for arm in arms:
        src = "z_vae" if arm == "positions_only" else arm
        if src in ckpt_info:
            out[arm] = [(d["label"], d["path"]) for d in ckpt_info[src]]
        else:
            out[arm] = [(s, None) for s in init_seeds]
    return out


# ------------------------------------------------------------------------------------------------
# jobs and their saved results
# ------------------------------------------------------------------------------------------------


def code_fingerprint() -> str:
    """sha1 over the Python sources of splatkit, splatkit.scenes and splatkit.kernels: a saved job is
    reused only by the code that made it."""
    import splatkit
    import splatkit.kernels
    import splatkit.scenes

    h = hashlib.sha1()
    for mod in (splatkit, splatkit.scenes, splatkit.kernels):
        root = Path(mod.__file__).parent
        for f in sorted(root.rglob("*.py")):
            h.update(f"{mod.__name__}/{f.relative_to(root)}".encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def job_name(job: dict) -> str:
    if job["job"] == "expert":
        return "expert"
    name = f"{job['job']}_{job['kind']}_{job['unit']}"
    return name + (f"_p{job['policy_seed']}" if job["job"] == "policy" else "")


def fingerprint(job: dict, protocol: dict, sha: dict[str, str]) -> str:
    key = {"job": job, "protocol": protocol, "checkpoint_sha1": sha.get(str(job.get("checkpoint")))}
    return hashlib.sha1(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()


def load_saved(path: Path, fp: str, code: str | None) -> dict | None:
    """The saved result at ``path`` if its fingerprint is ``fp`` and (unless ``code`` is None) its code is ``code``."""
    try:
        d = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if d.get("fingerprint") != fp or (code is not None and d.get("code_sha1") != code):
        return None
    return dict(d["result"], code_sha1=d.get("code_sha1"))


def save(path: Path, fp: str, code: str, job: dict, result: dict) -> None:
    tmp = path.with_name(f".tmp-{path.name}.{os.getpid()}")
    tmp.write_text(json.dumps({"fingerprint": fp, "code_sha1": code, "job": job, "result": result}, default=str))
    tmp.replace(path)


# ------------------------------------------------------------------------------------------------
# statistics and tables
# ------------------------------------------------------------------------------------------------


def mean_std(x) -> dict:
    a = np.asarray(x, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=0)), "values": a.tolist()}


def statistics(policy_runs: dict[str, list[dict]], tasks: list[str], n_boot: int, seed: int) -> dict:
    bits = {arm: ds.bits_array(runs, tasks) for arm, runs in policy_runs.items()}
    arms = {arm: ds.summarize_arm(b, n_boot=n_boot, seed=seed) for arm, b in bits.items()}
    for arm, runs in policy_runs.items():
        arms[arm]["units"] = list(dict.fromkeys(str(r["unit"]) for r in runs))
        arms[arm]["policy_seeds"] = sorted({int(r["policy_seed"]) for r in runs})
        arms[arm]["final_distance_m"] = float(np.mean([d for r in runs for t in tasks for d in r["final_distance_m"][t]]))
        arms[arm]["bc_loss_first10"] = mean_std([r["bc_loss_first10"] for r in runs])
        arms[arm]["bc_loss_last10"] = mean_std([r["bc_loss_last10"] for r in runs])
    comps = {}
    for family, others in (("primary", PRIMARY), ("controls", CONTROLS)):
        for o in others:
            if OURS in bits and o in bits:
                c = ds.compare_arms(bits[OURS], bits[o], n_boot=n_boot, seed=seed)
                comps[f"{OURS}_vs_{o}"] = {"family": family, "a": OURS, "b": o, **c}
        names = [k for k, v in comps.items() if v["family"] == family]
        # over the whole family named in advance, also when --arms left some of its arms out
        for k, adj in zip(names, ds.holm([comps[k]["p_value"] for k in names], family=len(others))):
            comps[k]["p_holm"] = adj
    sr = {arm: {t: arms[arm]["task"][i]["rate"] for i, t in enumerate(tasks)} for arm in arms}
    return {"arms": arms, "comparisons": comps, "aggregate": ds.mean_sr_and_rank(sr) if len(sr) else {}}


def probe_summary(probe_runs: dict[str, list[dict]]) -> dict:
    out = {}
    keys = ("position_mae_m", "xy_mae_m", "yaw_mae_deg", "class_acc")
    for arm, runs in probe_runs.items():
        ms = [m for r in runs for m in r["metrics"]]
        out[arm] = {k: mean_std([m[k] for m in ms]) for k in keys}
        out[arm]["per_unit"] = {str(r["unit"]): {k: float(np.mean([m[k] for m in r["metrics"]])) for k in keys} for r in runs}
        out[arm]["tokens_per_cloud"] = float(np.mean([r["tokens_per_cloud"] for r in runs]))
        out[arm]["loss_last10"] = mean_std([m.get("loss_last10", float("nan")) for m in ms])
    return out


def timing_summary(results: dict, setup: dict, wall_s: float) -> dict:
    t: dict = {"setup": setup, "wall_s": wall_s, "policy": {}, "probe": {}}
    for arm, runs in results["policy_runs"].items():
        tm = [r["timing"] for r in runs]
        eps = sum(x["episodes"] for x in tm)
        t["policy"][arm] = {"runs": len(tm), "encode_demos_s_per_run": float(np.mean([x["encode_demos_s"] for x in tm])),
                            "bc_s_per_run": float(np.mean([x["bc_s"] for x in tm])),
                            "rollout_s_per_episode": float(sum(x["rollout_s"] for x in tm) / max(eps, 1)),
                            "job_s_per_run": float(np.mean([x["wall_s"] for x in tm])), "episodes": eps}
    for arm, runs in results["probe_runs"].items():
        tm = [r["timing"] for r in runs]
        n = sum(x["probes"] for x in tm)
        t["probe"][arm] = {"encode_s_per_unit": float(np.mean([x["encode_s"] for x in tm])),
                           "s_per_probe": float(sum(x["probe_s"] for x in tm) / n) if n else 0.0}
    if results.get("expert"):
        e = results["expert"]["timing"]
        t["expert_rollout_s_per_episode"] = e["rollout_s"] / max(e["episodes"], 1)
    return t


def fmt_ci(ci, f=".3f") -> str:
    return f"[{ci[0]:{f}}, {ci[1]:{f}}]"


def fmt_p(p) -> str:
    return "n/a" if p is None else (f"{p:.2g}" if p < 0.001 else f"{p:.3f}")


def markdown(res: dict) -> str:
    tasks = res["tasks"]
    st = res["stats"]
    L = [f"Rollout episodes: {res['eval_episodes']} per task (seeds {EVAL_SEED0}..{EVAL_SEED0 + res['eval_episodes'] - 1}, "
         f"object class forced per task), the same for every arm. Expert on them: "
         + ", ".join(f"{t} {np.mean(res['expert']['success'][t]):.3f}" for t in tasks) + ".", "",
         "Success per arm: k/n pooled over its runs (units x policy seeds) and episodes; Wilson 95 % interval "
         "(trials as independent); hierarchical bootstrap 95 % interval (units, policy seeds and episodes resampled; "
         "it has width 0 where every trial succeeds or every one fails, where Wilson's does not).", "",
         "| arm | runs | " + " | ".join(f"{t}: k/n, rate [Wilson] [boot]" for t in tasks)
         + " | overall: rate [Wilson] [boot] | Mean Rank | final dist [m] |",
         "|---" * (len(tasks) + 5) + "|"]
    for arm, a in st["arms"].items():
        P, S = a["shape"][:2]
        cells = [f"{x['k']}/{x['n']}, {x['rate']:.3f} {fmt_ci(x['wilson'])} {fmt_ci(x['boot_ci'])}" for x in a["task"]]
        o = a["overall"]
        L.append(f"| {arm} | {P}x{S} | " + " | ".join(cells) + f" | {o['rate']:.3f} {fmt_ci(o['wilson'])} "
                 f"{fmt_ci(o['boot_ci'])} | {st['aggregate'][arm]['mean_rank']:.2f} | {a['final_distance_m']:.4f} |")
    L += ["", "Paired comparisons (rate(A) - rate(B), overall = mean over tasks; paired bootstrap: "
          f"{res['n_boot']} replicates, seed {res['stats_seed']}; episodes resampled jointly over the tasks, "
          "which share their seeds; Holm over each family named in advance; McNemar: exact, on each episode "
          "seed's majority over runs and tasks (ties left out), per task on its majority over runs, conditional "
          "on the trained runs, no test of the seeds' variation). "
          "The bootstrap treats units and policy seeds as random; with 3 units per arm its level is approximate "
          "(see splatkit.downstream.compare_arms), so read it with the per-run rates below:", "",
          "| family | A vs B | diff [95 % CI] | p (bootstrap) | p (Holm) | "
          + " | ".join(f"{t}: diff [CI], p, McNemar p" for t in tasks) + " | McNemar n10/n01 (tied), p |",
          "|---" * (len(tasks) + 6) + "|"]
    for name, c in st["comparisons"].items():
        mc = c["mcnemar"]
        mcs = (f"{mc['n10']}/{mc['n01']} ({mc['n_tied']}), {fmt_p(mc['p_value'])}" if mc["p_value"] is not None
               else mc.get("note", "n/a"))
        L.append(f"| {c['family']} | {c['a']} vs {c['b']} | {c['diff']:+.3f} {fmt_ci(c['ci'], '+.3f')} | "
                 f"{fmt_p(c['p_value'])} | {fmt_p(c['p_holm'])} | "
                 + " | ".join(f"{x['diff']:+.3f} {fmt_ci(x['ci'], '+.3f')}, {fmt_p(x['p_value'])}, "
                              f"{fmt_p(x['mcnemar']['p_value'])}" for x in c["task"])
                 + f" | {mcs} |")
    L += ["", "Per-run success rates (rows: units, columns: policy seeds; mean over tasks and episodes):", ""]
    for arm, a in st["arms"].items():
        L.append(f"- {arm}: " + "; ".join(f"{u}: " + ", ".join(f"{v:.3f}" for v in row)
                                         for u, row in zip(a["units"], a["run_rates"])))
    if res["probe"]:
        b = res["probe_baseline"]
        L += ["", f"Frozen-encoder probe ({res['probe_obs']} held-out observations of {res['probe_episodes']} episodes, "
              "classes balanced; mean ± std over units x probe seeds):", "",
              "| encoder | position error [m] | xy error [m] | box yaw error [deg] | class accuracy | tokens |",
              "|---|---|---|---|---|---|",
              f"| baseline: no tokens (training mean position, majority class {b['majority_class']}) | "
              f"{b['position_mae_m']:.4f} | {b['xy_mae_m']:.4f} | {b['yaw_mae_deg']:.1f} | {b['class_acc']:.2f} | 0 |"]
        pm = lambda d, f: f"{d['mean']:{f}} ± {d['std']:{f}}"  # noqa: E731
        for arm, v in res["probe"].items():
            L.append(f"| {arm} | {pm(v['position_mae_m'], '.4f')} | {pm(v['xy_mae_m'], '.4f')} | "
                     f"{pm(v['yaw_mae_deg'], '.1f')} | {pm(v['class_acc'], '.2f')} | {v['tokens_per_cloud']:.0f} |")
    tm = res["timings"]
    L += ["", f"Timing (wall {tm['wall_s'] / 60:.1f} min; setup: "
          + ", ".join(f"{k} {v:.1f} s" for k, v in tm["setup"].items()) + "):", "",
          "| arm | runs | encode demos [s/run] | BC [s/run] | rollout [s/episode] | job [s/run] | probe [s/probe] |",
          "|---|---|---|---|---|---|---|"]
    for arm, v in tm["policy"].items():
        pr = tm["probe"].get(arm, {}).get("s_per_probe", float("nan"))
        L.append(f"| {arm} | {v['runs']} | {v['encode_demos_s_per_run']:.1f} | {v['bc_s_per_run']:.1f} | "
                 f"{v['rollout_s_per_episode']:.3f} | {v['job_s_per_run']:.1f} | {pr:.2f} |")
    if "expert_rollout_s_per_episode" in tm:
        L.append(f"\nExpert rollout: {tm['expert_rollout_s_per_episode']:.3f} s/episode.")
    return "\n".join(L) + "\n"


# ------------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------------


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(1)  # beside Warp's CPU threads (see splatkit.pretrain.PretrainConfig.torch_threads)
    import warp as wp

    wp.config.quiet = True
    t_start = time.time()
    arms = [a.strip() for a in args.arms.split(",") if a.strip()]
    bad = [a for a in arms if a not in ARMS]
    if bad or len(set(arms)) != len(arms):
        raise SystemExit(f"--arms: expected distinct arms of {ARMS}, got {arms}")
    policy_seeds, probe_seeds = ints(args.policy_seeds), ints(args.probe_seeds)
    ckpt_info = describe_checkpoints(checkpoint_lists(args, arms))
    n_units = len(ckpt_info["z_vae"]) if "z_vae" in ckpt_info else len(ints(args.pretrain_seeds))
    init_seeds = ints(args.init_seeds) if args.init_seeds is not None else list(range(n_units))
    units = units_of(arms, ckpt_info, init_seeds)
    tasks = {f"push_{name}": c for c, name in enumerate(TASK_CLASSES)}
    eval_seeds = list(range(EVAL_SEED0, EVAL_SEED0 + args.eval_episodes))
    tcfg = TaskConfig(width=args.width, height=args.height, num_views=args.views, horizon=args.horizon)

    jobs: list[dict] = [{"job": "expert", "episode_seeds": eval_seeds, "tasks": tasks}]
    for arm in arms:
        for u, ck in units[arm]:
            jobs.append({"job": "probe", "kind": arm, "checkpoint": ck, "unit": u, "probe_seeds": probe_seeds,
                         "probe_steps": args.probe_steps, "model": args.model})
    for arm in arms:
        for u, ck in units[arm]:
            for s in policy_seeds:
                jobs.append({"job": "policy", "kind": arm, "checkpoint": ck, "unit": u, "policy_seed": s,
                             "episode_seeds": eval_seeds, "tasks": tasks, "bc_steps": args.bc_steps,
                             "batch_size": args.batch_size, "chunk": args.chunk, "model": args.model})
    n_pol = sum(j["job"] == "policy" for j in jobs)
    print("design: " + "; ".join(f"{a}: {len(units[a])} units x {len(policy_seeds)} policy seeds" for a in arms)
          + f"; {n_pol} policy runs x {len(eval_seeds)} episodes x {len(tasks)} tasks = "
          f"{n_pol * len(eval_seeds) * len(tasks)} rollouts (+ {len(eval_seeds) * len(tasks)} expert)", flush=True)
    if args.dry_run:
        return {"jobs": jobs, "units": units}

    out = Path(args.out_dir)
    (out / "jobs").mkdir(parents=True, exist_ok=True)
    setup: dict[str, float] = {}
    t0 = time.time()
    task = PushTask(tcfg)
    setup["task_s"] = time.time() - t0
    t0 = time.time()
    demos, demo_results = ds.collect_demos(task, range(args.demos), args.chunk, progress=args.progress)
    probe_set, _ = ds.collect_demos(task, range(PROBE_SEED0, PROBE_SEED0 + args.probe_episodes), args.chunk,
                                    obj_classes=[i % len(TASK_CLASSES) for i in range(args.probe_episodes)])
    setup["demos_s"] = time.time() - t0
    print(f"demos: {len(demos)} steps from {args.demos} episodes (expert success "
          f"{np.mean([r['success'] for r in demo_results]):.2f}); probe set {len(probe_set)} observations", flush=True)

    protocol = {k: v for k, v in vars(args).items() if k in ("demos", "probe_episodes", "width", "height", "views",
                                                             "horizon", "chunk")}
    protocol["task"] = tcfg.__dict__
    code = code_fingerprint()
    sha = {d["path"]: d.get("sha1") for items in ckpt_info.values() for d in items}
    results: dict = {"expert": None, "probe_runs": {a: [] for a in arms}, "policy_runs": {a: [] for a in arms}}
    todo, fps = [], {}
    for i, job in enumerate(jobs):
        fps[i] = fingerprint(job, protocol, sha)
        saved = None if args.fresh else load_saved(out / "jobs" / f"{job_name(job)}.json", fps[i],
                                                   None if args.ignore_code_changes else code)
        if saved is None:
            todo.append(i)
        else:
            results.setdefault("_done", {})[i] = saved
    print(f"{len(jobs) - len(todo)} of {len(jobs)} jobs reused from {out / 'jobs'}; running {len(todo)} "
          f"on {args.workers} worker(s)", flush=True)
    done = results.pop("_done", {})
    bar = tqdm(total=len(todo), desc="jobs", disable=not args.progress, file=sys.stdout)
    inner = args.progress and args.workers == 1
    todo_jobs = [dict(jobs[i], progress=inner) if jobs[i]["job"] == "policy" else jobs[i] for i in todo]
    for k, res in ds.run_jobs(todo_jobs, tcfg.__dict__, demos, probe_set, workers=args.workers, task=task,
                              cpu_threads=args.cpu_threads):
        i = todo[k]
        save(out / "jobs" / f"{job_name(jobs[i])}.json", fps[i], code, jobs[i], res)
        done[i] = dict(res, code_sha1=code)
        bar.update(1)
        bar.set_postfix_str(job_name(jobs[i]))
        if jobs[i]["job"] == "policy":
            # no success rate before the whole design is in (results.md has them): no interim look
            tqdm.write(f"[{job_name(jobs[i])}] done: bc {res['timing']['bc_s']:.1f} s, "
                       f"rollouts {res['timing']['rollout_s']:.1f} s", file=sys.stdout)
    bar.close()
    for i, job in enumerate(jobs):  # in job order, whatever order they finished in
        r = done[i]
        if job["job"] == "expert":
            results["expert"] = r
        else:
            results[f"{job['job']}_runs"][job["kind"]].append(r)

    tgt_tr, tgt_te = ds.probe_targets(demos.states), ds.probe_targets(probe_set.states)
    results.update(
        tasks=list(tasks), eval_episodes=args.eval_episodes, eval_seeds=eval_seeds, n_boot=args.n_boot,
        stats_seed=args.stats_seed, config=vars(args), task=tcfg.__dict__, checkpoints=ckpt_info,
        code_sha1=code, job_code_sha1=sorted({str(r.get("code_sha1")) for r in done.values()}), units={a: [u for u, _ in units[a]] for a in arms},
        policy_seeds=policy_seeds, probe_seeds=probe_seeds,
        demo_steps=len(demos), probe_obs=len(probe_set), probe_episodes=args.probe_episodes,
        stats=statistics(results["policy_runs"], list(tasks), args.n_boot, args.stats_seed),
        probe=probe_summary(results["probe_runs"]), probe_baseline=ds.probe_baselines(tgt_tr, tgt_te),
        command=" ".join([Path(sys.argv[0]).name] + (sys.argv[1:] if argv is None else list(argv))))
    results["timings"] = timing_summary(results, setup, time.time() - t_start)
    (out / "results.json").write_text(json.dumps(results, indent=1, default=str))
    (out / "results.md").write_text(markdown(results))
    print((out / "results.md").read_text())
    print(f"total {results['timings']['wall_s'] / 60:.1f} min; outputs in {out}")
    return results


if __name__ == "__main__":
    main()
