"""Writing the multi-view tabletop dataset: Newton simulation of USD scenes, rendering from many
cameras, and the on-disk format that ``splatkit.data`` reads (``docs/dataset.md``).

A frame is written into a hidden temporary folder and renamed into place, so a crash never leaves a
half-written frame; a rerun drops stale temporaries, restores the simulator from the last complete
frame and continues, giving the same files as an uninterrupted run. A scene folder has one writer at
a time (a file lock): two runs that build the same dataset write each scene once between them.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from filelock import FileLock, Timeout
from torch import Tensor

from splatkit.cameras import sample_hemisphere_viewmats
from splatkit.data import check_scene_names, complete_frames, frame_name, read_json, scene_names_in

FORMAT_VERSION = 1
TMP_PREFIX = ".tmp-"
LOCK_NAME = ".writer.lock"  # held by the one process writing a scene folder
DEFAULT_FOVY = math.radians(55.0)
#: workspace crop: the table top in x, y; from just below its surface to this height in z [m]
WORKSPACE_Z = (-0.01, 0.35)


# --------------------------------------------------------------------------------------------
# small file helpers


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _imwrite(path: Path, img: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")



def _seed_of(*parts: int | str) -> int:
    ints = [zlib.crc32(p.encode()) if isinstance(p, str) else int(p) for p in parts]
    return int(np.random.SeedSequence(ints).generate_state(1)[0])


# --------------------------------------------------------------------------------------------
# writing


@dataclass
class RenderSettings:
    """How views are sampled and rendered (part of a scene folder's identity: a resume must match).

    Attributes:
        views: views per frame, all sampled on a hemisphere around the table centre.
        width, height: image size [px].
        fovy: vertical field of view [rad].
        radius: (min, max) camera distance from the look-at point [m].
        elevation: (min, max) camera elevation [rad].
        target: look-at point [m].
        target_jitter: half width of the uniform look-at jitter [m].
        shadows: render shadows of the default light.
    """

    views: int = 6
    width: int = 128
    height: int = 96
    fovy: float = DEFAULT_FOVY
    radius: tuple[float, float] = (0.5, 0.8)
    elevation: tuple[float, float] = (math.radians(25.0), math.radians(70.0))
    target: tuple[float, float, float] = (0.0, 0.0, 0.03)
    target_jitter: float = 0.05
    shadows: bool = True

    def check(self) -> None:
        if int(self.views) < 1:
            raise ValueError(f"views: expected >= 1, got {self.views}")
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"width, height: expected positive sizes, got {self.width}x{self.height}")


def _workspace(table_size: Sequence[float]) -> list[list[float]]:
    hx, hy = 0.5 * float(table_size[0]), 0.5 * float(table_size[1])
    return [[-hx, -hy, WORKSPACE_Z[0]], [hx, hy, WORKSPACE_Z[1]]]


def _frame_viewmats(settings: RenderSettings, seed: int, scene: str, frame: int) -> Tensor:
    g = torch.Generator().manual_seed(_seed_of(seed, scene, frame, 1))
    return sample_hemisphere_viewmats(
        settings.views,
        settings.target,
        radius=tuple(settings.radius),
        elevation=tuple(settings.elevation),
        target_jitter=settings.target_jitter,
        generator=g,
    )


def _write_frame(scene_dir: Path, frame: int, views, seg: np.ndarray, meta: dict) -> Path:
    """Write one frame atomically: a temporary folder renamed to ``frame_XXXX``."""
    final = scene_dir / frame_name(frame)
    tmp = scene_dir / f"{TMP_PREFIX}{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for v in range(views.rgb.shape[0]):
        _imwrite(tmp / f"rgb_{v:02d}.png", views.rgb[v][..., ::-1])
        depth_mm = np.clip(np.rint(views.depth[v] * 1000.0), 0, 65535).astype(np.uint16)
        _imwrite(tmp / f"depth_{v:02d}.png", depth_mm)
        _imwrite(tmp / f"seg_{v:02d}.png", (seg[v] + 1).astype(np.uint16))
        _imwrite(tmp / f"shape_{v:02d}.png", (views.shape[v] + 1).astype(np.uint16))
        n = np.clip(np.rint((views.normal[v] + 1.0) * 127.5), 0, 255).astype(np.uint8)
        n[views.shape[v] < 0] = 0
        _imwrite(tmp / f"normal_{v:02d}.png", n[..., ::-1])
    # meta.json last: a folder is complete when it has one (and it is renamed only after)
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    _commit(tmp, final)
    return final


def _commit(tmp: Path, final: Path) -> None:
    """Rename a finished temporary frame folder into place (atomic on one file system)."""
    os.replace(tmp, final)


def _identity(usd_path: Path, settings: RenderSettings, seed: int, sim_config) -> dict:
    """What a scene folder's frames were made from (kept in its scene.json)."""
    return {
        "format_version": FORMAT_VERSION,
        "usd_file": usd_path.name,
        "usd_crc32": zlib.crc32(usd_path.read_bytes()),
        "seed": int(seed),
        "render": asdict(settings),
        "sim": asdict(sim_config),
    }


def _check_identity(scene_dir: Path, identity: dict) -> None:
    """Refuses a scene folder whose frames were made from something else."""
    scene_json = scene_dir / "scene.json"
    if scene_json.is_file():
        old = read_json(scene_json)
        if json.loads(json.dumps(identity)) != {k: old.get(k) for k in identity}:
            raise ValueError(
                f"scene_dir: {scene_dir} holds frames made with other settings or another scene; "
                "use a new output folder"
            )


def _resume_point(scene_dir: Path) -> int:
    """Frames are simulated in order: a rerun resumes after the contiguous prefix of complete ones."""
    have = set(complete_frames(scene_dir))
    done = 0
    while done in have:
        done += 1
    return done


def write_scene(
    usd_path: str | Path,
    scene_dir: str | Path,
    frames: int,
    settings: RenderSettings | None = None,
    seed: int = 0,
    device: str = "cpu",
    sim_config=None,
    on_frame: Callable[[str, int], None] | None = None,
) -> list[int]:
    """Simulate one scene and write ``frames`` frames into ``scene_dir``, resuming if some exist.

    Args:
        usd_path: the ``.usda`` scene.
        scene_dir: output folder of this scene (created).
        frames: total frames wanted (frames already there count).
        settings: view sampling and image settings.
        seed: dataset seed; scene and frame seeds derive from it and the scene name.
        device: Warp device for simulation and rendering.
        sim_config: :class:`splatkit.scenes.simulate.SimConfig` (default settings if None).
        on_frame: called as ``on_frame(scene_name, frame)`` after each frame is committed.

    Returns:
        Indices of the frames written by this call.

    Raises:
        ValueError: if ``scene_dir`` holds frames made with other settings.
    """
    from splatkit.scenes.simulate import SimConfig

    settings = settings or RenderSettings()
    settings.check()
    sim_config = sim_config or SimConfig()
    scene_dir = Path(scene_dir)
    usd_path = Path(usd_path)
    identity = _identity(usd_path, settings, seed, sim_config)
    _check_identity(scene_dir, identity)
    if _resume_point(scene_dir) >= frames:  # complete: nothing to write (a read-only folder is fine)
        return []
    scene_dir.mkdir(parents=True, exist_ok=True)
    # One writer per scene: a second process (two runs building one dataset) waits here and then
    # resumes after the frames the first wrote, instead of racing it for the same frame folders.
    lock = FileLock(scene_dir / LOCK_NAME)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        print(f"{scene_dir}: another process is writing this scene; waiting for it", file=sys.stderr, flush=True)
        lock.acquire()
    try:
        return _write_scene_locked(usd_path, scene_dir, int(frames), settings, seed, device, sim_config, identity,
                                   on_frame)
    finally:
        lock.release()


def _write_scene_locked(usd_path: Path, scene_dir: Path, frames: int, settings: RenderSettings, seed: int,
                        device: str, sim_config, identity: dict, on_frame) -> list[int]:
    from splatkit.scenes.render import SceneRenderer
    from splatkit.scenes.simulate import TabletopSim

    name = scene_dir.name
    for p in scene_dir.iterdir():  # stale temporaries of a crashed run (the lock makes this the only writer)
        if p.name.startswith(TMP_PREFIX):
            shutil.rmtree(p) if p.is_dir() else p.unlink()

    _check_identity(scene_dir, identity)  # again under the lock: another writer may have started the folder
    done = _resume_point(scene_dir)
    if done >= frames:
        return []

    sim = TabletopSim(usd_path, device=device, config=sim_config, seed=_seed_of(seed, name))
    classes = [i.cls for i in sim.instances[:2]]
    if classes != ["table", "floor"]:
        # the documented ids (0 = table, 1 = floor) and the workspace crop both assume a table
        raise ValueError(f"usd_path: scene {name!r} ({usd_path}) must hold a table and a floor (instances 0 and 1), "
                         f"got instance classes {[i.cls for i in sim.instances]}")
    scene_json = scene_dir / "scene.json"
    if not scene_json.is_file():
        _write_json_atomic(
            scene_json,
            {
                **identity,
                "name": name,
                "table_size": list(sim.table_size),
                "workspace": _workspace(sim.table_size),
                "class_names": list(_class_names()),
                "instances": [i.to_json() for i in sim.instances],
                "shape_count": int(sim.model.shape_count),
                "body_count": int(sim.model.body_count),
            },
        )
    if done > 0:
        last_path = scene_dir / frame_name(done - 1) / "meta.json"
        st = read_json(last_path).get("sim_state")
        if not isinstance(st, dict) or not {"time", "body_q", "body_qd"} <= st.keys():
            raise ValueError(f"{last_path}: expected 'sim_state' with time, body_q and body_qd to resume from; "
                             "delete the frame folder to rebuild it")
        try:
            sim.restore(done - 1, np.asarray(st["body_q"]), np.asarray(st["body_qd"]), st["time"])
        except (ValueError, TypeError) as e:
            raise ValueError(f"{last_path}: sim_state does not fit the scene's {sim.model.body_count} bodies ({e}); "
                             "delete the frame folder to rebuild it") from None
    renderer = SceneRenderer(sim.model, settings.width, settings.height, settings.fovy, shadows=settings.shadows)
    shape_lut = sim.shape_to_instance()
    written = []
    for k in range(done, frames):
        t0 = time.perf_counter()
        info = sim.advance_to_frame(k)
        t_sim = time.perf_counter() - t0
        viewmats = _frame_viewmats(settings, seed, name, k)
        t0 = time.perf_counter()
        views = renderer.render(sim.state_0, viewmats)
        t_render = time.perf_counter() - t0
        seg = np.where(views.shape >= 0, shape_lut[np.clip(views.shape, 0, None)], -1)
        body_q, body_qd = sim.body_state()
        lin, ang = sim.speeds()
        meta = {
            "format_version": FORMAT_VERSION,
            "scene": name,
            **info,
            "max_speed": float(lin.max(initial=0.0)),
            "max_angular_speed": float(ang.max(initial=0.0)),
            "cameras": [
                {"K": views.Ks[v].tolist(), "viewmat": views.viewmats[v].tolist()} for v in range(views.rgb.shape[0])
            ],
            "poses": sim.object_poses(),
            # float32 values as exact decimals, so a resumed run restarts from the same bits
            "sim_state": {"time": sim.time, "body_q": body_q.tolist(), "body_qd": body_qd.tolist()},
            "timing_s": {"simulate": t_sim, "render": t_render},
        }
        _write_frame(scene_dir, k, views, seg, meta)
        written.append(k)
        if on_frame is not None:
            on_frame(name, k)
    return written


def _class_names() -> tuple[str, ...]:
    from splatkit.scenes.generate import CLASS_NAMES

    return CLASS_NAMES


def generated_scenes(out_dir: str | Path, count: int, seed: int = 0) -> list[Path]:
    """``count`` random tabletop scenes from :func:`splatkit.scenes.generate.sample_scene`, written
    as ``out_dir/scenes/gen_XXXX.usda`` (scene ``i`` from seed ``1000 * (seed + 1) + i``; files
    already there are kept); for ``build_dataset(scenes=...)``."""
    from splatkit.scenes.generate import generate_scene

    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"count: expected an int >= 1, got {count!r}")
    folder = Path(out_dir) / "scenes"
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(count):
        path = folder / f"gen_{i:04d}.usda"
        if not path.is_file():
            generate_scene(path, 1000 * (int(seed) + 1) + i)
        paths.append(path)
    return paths


def _resolve_scenes(scenes) -> list[tuple[str, Path]]:
    from splatkit.scenes.generate import bundled_scene_paths

    bundled = bundled_scene_paths()
    if scenes is None:
        return list(bundled.items())
    check_scene_names(scenes)
    out = []
    for s in scenes:
        p = Path(s)
        if p.suffix == ".usda" or p.suffix == ".usd":
            if not p.is_file():
                raise ValueError(f"scenes: no such file {p}")
            out.append((p.stem, p))
        elif str(s) in bundled:
            out.append((str(s), bundled[str(s)]))
        else:
            raise ValueError(f"scenes: expected bundled names {sorted(bundled)} or .usda paths, got {s!r}")
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ValueError(f"scenes: names must be unique, got {names}")
    return out


def _worker(args) -> list[int]:
    usd, scene_dir, frames, settings, seed, device, sim_config, queue = args
    torch.set_num_threads(1)
    from splatkit._warp import init, quiet

    init()
    cb = (lambda name, k: queue.put((name, k))) if queue is not None else None
    with quiet():
        return write_scene(usd, scene_dir, frames, settings, seed, device, sim_config, on_frame=cb)


def build_dataset(
    out_dir: str | Path,
    scenes: Sequence[str | Path] | None = None,
    frames_per_scene: int = 4,
    views: int = 6,
    width: int = 128,
    height: int = 96,
    seed: int = 0,
    workers: int = 2,
    device: str = "cpu",
    fovy: float = DEFAULT_FOVY,
    settings: RenderSettings | None = None,
    sim_config=None,
    progress: bool = True,
) -> Path:
    """Simulate and render scenes into a dataset folder (resumes an interrupted build).

    Args:
        out_dir: dataset root (created).
        scenes: bundled scene names and/or ``.usda`` paths; default all bundled scenes.
        frames_per_scene: frames per scene (frame 0 = settled drop; later ones after a disturbance).
        views: views per frame.
        width, height: image size [px].
        seed: dataset seed; the same seed and settings give the same files.
        workers: processes, one scene each (1 = in this process).
        device: Warp device (``"cpu"``, ``"cuda:0"``).
        fovy: vertical field of view [rad].
        settings: full render settings; overrides ``views``, ``width``, ``height``, ``fovy``.
        sim_config: :class:`splatkit.scenes.simulate.SimConfig`.
        progress: show a tqdm bar over frames.

    Returns:
        ``out_dir`` as a Path.

    With ``workers > 1`` the scenes run in ``spawn``-ed processes, so a calling script needs the
    usual ``if __name__ == "__main__":`` guard.
    """
    from tqdm import tqdm

    if int(frames_per_scene) < 1:
        raise ValueError(f"frames_per_scene: expected >= 1, got {frames_per_scene}")
    if int(workers) < 1:
        raise ValueError(f"workers: expected >= 1, got {workers}")
    settings = settings or RenderSettings(views=int(views), width=int(width), height=int(height), fovy=float(fovy))
    settings.check()
    resolved = _resolve_scenes(scenes)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    from splatkit.scenes.simulate import SimConfig

    sim_config = sim_config or SimConfig()
    jobs = []
    for name, usd in resolved:  # scenes already complete are checked here, not handed to a worker
        _check_identity(out / name, _identity(Path(usd), settings, seed, sim_config))
        if _resume_point(out / name) < frames_per_scene:
            jobs.append((usd, out / name, int(frames_per_scene), settings, int(seed), device, sim_config))
    total = len(resolved) * int(frames_per_scene)
    already = sum(min(len(complete_frames(out / n)), frames_per_scene) for n, _ in resolved)
    bar = tqdm(total=total, initial=already, desc="frames", unit="frame", disable=not progress)
    try:
        if jobs and (workers == 1 or len(jobs) == 1):
            from splatkit._warp import init, quiet

            init()
            with quiet():  # Warp's one line per module load, for this block only
                for job in jobs:
                    write_scene(*job, on_frame=lambda n, k: bar.update(1))
        elif jobs:
            import multiprocessing as mp
            import queue as queue_mod

            ctx = mp.get_context("spawn")  # Warp and torch state must not be forked
            with ctx.Manager() as manager:
                q = manager.Queue()
                with ctx.Pool(min(int(workers), len(jobs))) as pool:
                    result = pool.map_async(_worker, [(*j, q) for j in jobs], chunksize=1)
                    while not result.ready():
                        try:
                            q.get(timeout=0.2)
                            bar.update(1)
                        except queue_mod.Empty:
                            pass
                    result.get()  # re-raises a worker's exception
                    while not q.empty():
                        q.get()
                        bar.update(1)
    finally:
        bar.close()
    _write_json_atomic(
        out / "dataset.json",
        {
            "format_version": FORMAT_VERSION,
            "scenes": sorted({*(n for n, _ in resolved), *scene_names_in(out)}),
            "frames_per_scene": int(frames_per_scene),
            "seed": int(seed),
            "render": asdict(settings),
        },
    )
    return out


