"""The multi-view tabletop dataset: writer (Newton simulation + rendering), reader and torch Dataset.

On-disk format (``docs/dataset.md`` has the full description)::

    root/dataset.json                      scenes and build settings
    root/<scene>/scene.json                instances (id, class, body, shapes), workspace, settings
    root/<scene>/frame_0000/meta.json      cameras (K, viewmat), poses, simulator state
    root/<scene>/frame_0000/rgb_00.png     8-bit sRGB
    root/<scene>/frame_0000/depth_00.png   16-bit planar depth [mm], 0 = no hit
    root/<scene>/frame_0000/seg_00.png     16-bit instance id + 1, 0 = background
    root/<scene>/frame_0000/shape_00.png   16-bit Newton shape index + 1, 0 = background
    root/<scene>/frame_0000/normal_00.png  8-bit world normals, (n + 1) / 2 * 255

A frame is written into a hidden temporary folder and renamed into place, so a crash never leaves a
half-written frame; a rerun drops stale temporaries, restores the simulator from the last complete
frame and continues, giving the same files as an uninterrupted run.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import struct
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from splatkit.cameras import backproject, sample_hemisphere_viewmats

FORMAT_VERSION = 1
FRAME_PREFIX = "frame_"
_TMP_PREFIX = ".tmp-"
DEFAULT_FOVY = math.radians(55.0)
#: workspace crop: the table top in x, y; from just below its surface to this height in z [m]
WORKSPACE_Z = (-0.01, 0.35)


# --------------------------------------------------------------------------------------------
# small file helpers


def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f"{_TMP_PREFIX}{path.name}.{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _imwrite(path: Path, img: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}  # PNG colour type -> channels


def _png_header(path: Path) -> tuple[int, int, int, int]:
    """(width, height, bit depth, channels) from a PNG's IHDR chunk, without decoding the image."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: missing (every view of a frame has rgb, depth and seg images)") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: expected a PNG file, found a folder") from None
    # 8-byte signature, then the IHDR chunk: length, b"IHDR", width, height (big-endian), depth, colour type
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ValueError(f"{path}: not a PNG file (bad signature or header)")
    width, height = struct.unpack(">II", head[16:24])
    return width, height, head[24], _PNG_CHANNELS.get(head[25], -1)


def _imread(path: Path, flags: int, size: tuple[int, int] | None = None, bits: int | None = None,
            channels: int | None = None) -> np.ndarray:
    """Decode an image; with ``size`` (W, H), ``bits`` and ``channels`` the PNG header is checked
    first, so a corrupt or foreign file never makes the decoder allocate for the size it claims."""
    import cv2

    if size is not None or bits is not None or channels is not None:
        w, h, depth, ch = _png_header(path)
        if size is not None and (w, h) != tuple(size):
            raise ValueError(f"{path}: image is {w}x{h}, expected {size[0]}x{size[1]} (the frame's size)")
        if bits is not None and depth != bits:
            raise ValueError(f"{path}: {depth}-bit PNG, expected {bits}-bit")
        if channels is not None and ch != channels:
            raise ValueError(f"{path}: PNG with {ch} channel(s), expected {channels}")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise OSError(f"could not read {path}")
    if size is not None and img.shape[:2] != (size[1], size[0]):
        raise ValueError(f"{path}: decoded to {img.shape[1]}x{img.shape[0]}, expected {size[0]}x{size[1]}")
    return img


def _read_json(path: Path) -> dict:
    """A JSON object from ``path``; a corrupt or non-object file raises ``ValueError`` naming it."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise ValueError(f"{path}: not valid JSON ({e}); the file is corrupt") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(obj).__name__}")
    return obj


def _check_scenes_arg(scenes) -> None:
    if isinstance(scenes, (str, bytes, os.PathLike)):
        raise TypeError(f"scenes: expected a sequence of scene names or paths, got the single value {scenes!r}; "
                        f"pass [{str(scenes)!r}]")


def _frame_name(k: int) -> str:
    return f"{FRAME_PREFIX}{k:04d}"


def complete_frames(scene_dir: str | Path) -> list[int]:
    """Indices of the complete frames of a scene folder (those renamed into place), sorted."""
    scene_dir = Path(scene_dir)
    out = []
    if not scene_dir.is_dir():
        return out
    for p in scene_dir.iterdir():
        if p.is_dir() and p.name.startswith(FRAME_PREFIX) and (p / "meta.json").is_file():
            digits = p.name[len(FRAME_PREFIX) :]
            if not (digits.isascii() and digits.isdigit()):
                continue
            # frame_00000 or frame_1 would alias another frame's index: refuse rather than load a frame twice
            if p.name != _frame_name(int(digits)):
                raise ValueError(f"{p}: not a frame folder name; frame {int(digits)} is {_frame_name(int(digits))}")
            out.append(int(digits))
    return sorted(out)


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
    final = scene_dir / _frame_name(frame)
    tmp = scene_dir / f"{_TMP_PREFIX}{final.name}-{os.getpid()}"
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
    from splatkit.scenes.render import SceneRenderer
    from splatkit.scenes.simulate import SimConfig, TabletopSim

    settings = settings or RenderSettings()
    settings.check()
    sim_config = sim_config or SimConfig()
    usd_path = Path(usd_path)
    scene_dir = Path(scene_dir)
    name = scene_dir.name
    scene_dir.mkdir(parents=True, exist_ok=True)
    for p in scene_dir.iterdir():  # stale temporaries of a crashed run (one writer per scene)
        if p.name.startswith(_TMP_PREFIX):
            shutil.rmtree(p) if p.is_dir() else p.unlink()

    identity = {
        "format_version": FORMAT_VERSION,
        "usd_file": usd_path.name,
        "usd_crc32": zlib.crc32(usd_path.read_bytes()),
        "seed": int(seed),
        "render": asdict(settings),
        "sim": asdict(sim_config),
    }
    scene_json = scene_dir / "scene.json"
    if scene_json.is_file():
        old = _read_json(scene_json)
        old_identity = {k: old.get(k) for k in identity}
        if json.loads(json.dumps(identity)) != old_identity:
            raise ValueError(
                f"scene_dir: {scene_dir} holds frames made with other settings or another scene; "
                "use a new output folder"
            )

    have = complete_frames(scene_dir)
    done = 0
    while done in have:  # frames are simulated in order: resume after the contiguous prefix
        done += 1
    if done >= frames:
        return []

    sim = TabletopSim(usd_path, device=device, config=sim_config, seed=_seed_of(seed, name))
    classes = [i.cls for i in sim.instances[:2]]
    if classes != ["table", "floor"]:
        # the documented ids (0 = table, 1 = floor) and the workspace crop both assume a table
        raise ValueError(f"usd_path: scene {name!r} ({usd_path}) must hold a table and a floor (instances 0 and 1), "
                         f"got instance classes {[i.cls for i in sim.instances]}")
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
        last_path = scene_dir / _frame_name(done - 1) / "meta.json"
        st = _read_json(last_path).get("sim_state")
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


def _resolve_scenes(scenes) -> list[tuple[str, Path]]:
    from splatkit.scenes.generate import bundled_scene_paths

    bundled = bundled_scene_paths()
    if scenes is None:
        return list(bundled.items())
    _check_scenes_arg(scenes)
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
    import warp as wp

    wp.config.quiet = True
    if hasattr(wp, "LOG_WARNING"):  # Warp >= 1.19 logs every module load at INFO
        wp.config.log_level = wp.LOG_WARNING
    cb = (lambda name, k: queue.put((name, k))) if queue is not None else None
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
    total = len(resolved) * int(frames_per_scene)
    already = sum(min(len(complete_frames(out / n)), frames_per_scene) for n, _ in resolved)
    bar = tqdm(total=total, initial=already, desc="frames", unit="frame", disable=not progress)
    jobs = [(usd, out / name, int(frames_per_scene), settings, int(seed), device, sim_config) for name, usd in resolved]
    try:
        if workers == 1 or len(jobs) == 1:
            for job in jobs:
                write_scene(*job, on_frame=lambda n, k: bar.update(1))
        else:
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
            "scenes": sorted({*(n for n, _ in resolved), *_existing_scene_names(out)}),
            "frames_per_scene": int(frames_per_scene),
            "seed": int(seed),
            "render": asdict(settings),
        },
    )
    return out


def _existing_scene_names(root: Path) -> list[str]:
    return [p.name for p in root.iterdir() if p.is_dir() and (p / "scene.json").is_file()]


# --------------------------------------------------------------------------------------------
# reading


def _frame_cameras(meta: dict, meta_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(Ks [V, 3, 3], viewmats [V, 4, 4])`` float32 of a frame's ``meta.json``."""
    cams = meta.get("cameras")
    if not isinstance(cams, list) or not cams:
        got = "no 'cameras' key" if cams is None else f"cameras = {cams!r}"[:80]
        raise ValueError(f"{meta_path}: expected 'cameras', a non-empty list of {{K, viewmat}}, got {got}")
    Ks, viewmats = [], []
    for v, cam in enumerate(cams):
        try:
            K = np.asarray(cam["K"], dtype=np.float64)
            vm = np.asarray(cam["viewmat"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{meta_path}: cameras[{v}]: expected numeric 'K' [3, 3] and 'viewmat' [4, 4] "
                             f"({e!r})") from None
        if K.shape != (3, 3) or vm.shape != (4, 4):
            raise ValueError(f"{meta_path}: cameras[{v}]: expected K [3, 3] and viewmat [4, 4], got "
                             f"{list(K.shape)}, {list(vm.shape)}")
        if not (np.isfinite(K).all() and np.isfinite(vm).all()):
            raise ValueError(f"{meta_path}: cameras[{v}]: K and viewmat must be finite")
        if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
            raise ValueError(f"{meta_path}: cameras[{v}].K: expected pinhole intrinsics "
                             f"[[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}")
        R = vm[:3, :3]
        if not np.allclose(vm[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-3) \
                or np.linalg.det(R) <= 0:
            raise ValueError(f"{meta_path}: cameras[{v}].viewmat: expected a rigid world-to-camera transform "
                             f"(rotation, translation, last row [0, 0, 0, 1]), got {vm.tolist()}")
        Ks.append(K)
        viewmats.append(vm)
    return np.stack(Ks).astype(np.float32), np.stack(viewmats).astype(np.float32)


def _render_size(info: dict, path: Path) -> tuple[int, int] | None:
    """(width, height) from a scene.json's ``render`` settings, None if it has none."""
    render = info.get("render")
    if not isinstance(render, dict) or "width" not in render or "height" not in render:
        return None
    w, h = render["width"], render["height"]
    if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
        raise ValueError(f"{path}: render width and height must be positive integers, got {w!r} x {h!r}")
    return w, h


def read_frame(frame_dir: str | Path, normals: bool = False, shapes: bool = False,
               size: tuple[int, int] | None = None) -> dict[str, Tensor]:
    """Load one frame folder as CPU tensors.

    Args:
        frame_dir: a ``frame_XXXX`` folder.
        normals, shapes: also load the normal and shape-index images.
        size: expected (width, height); default the scene's ``scene.json`` render size, else the
            size the intrinsics imply (principal point at the image centre, as the writer makes it).

    Returns:
        ``images`` [V, H, W, 3] float32 in [0, 1]; ``depths`` [V, H, W] float32 [m] (0 = no hit);
        ``segmentation`` [V, H, W] int64 instance ids (-1 background); ``Ks`` [V, 3, 3];
        ``viewmats`` [V, 4, 4] (OpenCV world-to-camera); optionally ``normals`` [V, H, W, 3] float32
        world-space (0 background) and ``shapes`` [V, H, W] int64 Newton shape index (-1 background).

    Raises:
        ValueError: naming the file, if ``meta.json`` is corrupt or its cameras are not valid, or an
            image is not a PNG of the expected size, bit depth and channels (checked from its header
            before it is decoded).
    """
    import cv2

    frame_dir = Path(frame_dir)
    if not frame_dir.is_dir():
        raise FileNotFoundError(f"frame_dir: no such folder {frame_dir}")
    meta_path = frame_dir / "meta.json"
    Ks, viewmats = _frame_cameras(_read_json(meta_path), meta_path)
    if size is None:
        scene_json = frame_dir.parent / "scene.json"
        size = _render_size(_read_json(scene_json), scene_json) if scene_json.is_file() else None
    if size is None:
        size = (int(round(2 * float(Ks[0, 0, 2]))), int(round(2 * float(Ks[0, 1, 2]))))
    W, H = int(size[0]), int(size[1])
    for v in range(len(Ks)):
        cx, cy = float(Ks[v, 0, 2]), float(Ks[v, 1, 2])
        if abs(2 * cx - W) > 1 or abs(2 * cy - H) > 1:
            raise ValueError(f"{meta_path}: cameras[{v}].K has its principal point at ({cx:g}, {cy:g}), "
                             f"which implies {2 * cx:g}x{2 * cy:g} images, but the frame's images are {W}x{H}")
    rgb, depth, seg, nrm, shp = [], [], [], [], []
    for v in range(len(Ks)):
        rgb.append(_imread(frame_dir / f"rgb_{v:02d}.png", cv2.IMREAD_COLOR, (W, H), 8, 3)[..., ::-1])
        depth.append(_imread(frame_dir / f"depth_{v:02d}.png", cv2.IMREAD_UNCHANGED, (W, H), 16, 1))
        seg.append(_imread(frame_dir / f"seg_{v:02d}.png", cv2.IMREAD_UNCHANGED, (W, H), 16, 1))
        if normals:
            nrm.append(_imread(frame_dir / f"normal_{v:02d}.png", cv2.IMREAD_COLOR, (W, H), 8, 3)[..., ::-1])
        if shapes:
            shp.append(_imread(frame_dir / f"shape_{v:02d}.png", cv2.IMREAD_UNCHANGED, (W, H), 16, 1))
    out = {
        "images": torch.from_numpy(np.stack(rgb).astype(np.float32) / 255.0),
        "depths": torch.from_numpy(np.stack(depth).astype(np.float32) / 1000.0),
        "segmentation": torch.from_numpy(np.stack(seg).astype(np.int64) - 1),
        "Ks": torch.from_numpy(Ks),
        "viewmats": torch.from_numpy(viewmats),
    }
    if normals:
        n = torch.from_numpy(np.stack(nrm).astype(np.float32) / 127.5 - 1.0)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        out["normals"] = torch.where((out["segmentation"] >= 0).unsqueeze(-1), n, torch.zeros_like(n))
    if shapes:
        out["shapes"] = torch.from_numpy(np.stack(shp).astype(np.int64) - 1)
    return out


@dataclass
class FusedCloud:
    """A coloured point cloud fused from views.

    Attributes:
        points: [N, 3] float32 world points [m].
        colors: [N, 3] float32 in [0, 1].
        sources: [N0, 3] int64 (view, row, column) of every pixel before voxelisation.
        inverse: [N0] int64 index into ``points`` of every source pixel (identity without voxels).
    """

    points: Tensor
    colors: Tensor
    sources: Tensor
    inverse: Tensor


def fuse_views(
    images: Tensor,
    depths: Tensor,
    Ks: Tensor,
    viewmats: Tensor,
    views: Sequence[int] | Tensor | None = None,
    workspace: Tensor | Sequence[Sequence[float]] | None = None,
    voxel_size: float | None = None,
) -> FusedCloud:
    """Back-project the valid pixels of some views into one coloured cloud (``P_raw``).

    Args:
        images: [V, H, W, 3] float in [0, 1].
        depths: [V, H, W] planar depth [m], 0 = invalid.
        Ks: [V, 3, 3]; viewmats: [V, 4, 4] OpenCV world-to-camera.
        views: which views to fuse (default all).
        workspace: [2, 3] (min, max) world box; points outside are dropped.
        voxel_size: voxel edge [m] for :func:`splatkit.geometry.voxel_downsample` (mean position and
            colour per voxel); None or 0 keeps every pixel.

    Returns:
        The fused cloud, on the device of ``depths``.
    """
    if not isinstance(depths, Tensor) or depths.ndim != 3:
        raise ValueError(f"depths: expected [V, H, W], got {getattr(depths, 'shape', type(depths))}")
    V, H, W = depths.shape
    if not isinstance(images, Tensor) or tuple(images.shape) != (V, H, W, 3):
        raise ValueError(f"images: expected [{V}, {H}, {W}, 3], got {getattr(images, 'shape', type(images))}")
    if tuple(Ks.shape) != (V, 3, 3) or tuple(viewmats.shape) != (V, 4, 4):
        raise ValueError(f"Ks, viewmats: expected [{V}, 3, 3] and [{V}, 4, 4], got {tuple(Ks.shape)}, {tuple(viewmats.shape)}")
    dev = depths.device
    sel = torch.arange(V, device=dev) if views is None else torch.as_tensor(views, dtype=torch.long, device=dev).reshape(-1)
    if sel.numel() == 0 or bool(((sel < 0) | (sel >= V)).any()):
        raise ValueError(f"views: expected indices in [0, {V}), got {sel.tolist()}")
    pts = backproject(depths[sel].float(), Ks[sel].float(), viewmats[sel].float())  # [S, HW, 3]
    cols = images[sel].reshape(sel.numel(), H * W, 3).float()
    valid = depths[sel].reshape(sel.numel(), H * W) > 0
    if workspace is not None:
        ws = torch.as_tensor(workspace, dtype=pts.dtype, device=dev)
        if tuple(ws.shape) != (2, 3):
            raise ValueError(f"workspace: expected [2, 3] (min, max), got {tuple(ws.shape)}")
        valid &= ((pts >= ws[0]) & (pts <= ws[1])).all(-1)
    s_idx, pix = valid.nonzero(as_tuple=True)
    sources = torch.stack([sel[s_idx], pix // W, pix % W], dim=-1)
    points, colors = pts[s_idx, pix], cols[s_idx, pix]
    inverse = torch.arange(points.shape[0], device=dev)
    if voxel_size:
        from splatkit.geometry import voxel_downsample

        points, colors, inverse = voxel_downsample(points, float(voxel_size), colors, reduce="mean")
    return FusedCloud(points.float(), colors.float(), sources, inverse)


def _read_scene_info(scene_dir: Path) -> dict:
    """A scene folder's ``scene.json``, checked for what the reader relies on."""
    path = scene_dir / "scene.json"
    info = _read_json(path)
    missing = [k for k in ("workspace", "instances") if k not in info]
    if missing:
        raise ValueError(f"{path}: missing key(s) {missing}")
    try:
        ws = np.asarray(info["workspace"], dtype=np.float64)
    except (TypeError, ValueError):
        ws = None
    if ws is None or ws.shape != (2, 3) or not np.isfinite(ws).all() or not (ws[0] < ws[1]).all():
        raise ValueError(f"{path}: workspace: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max, "
                         f"got {info['workspace']!r}")
    inst = info["instances"]
    keys = {"id", "class", "class_id"}
    if not isinstance(inst, list) or not all(isinstance(i, dict) and keys <= i.keys() for i in inst):
        raise ValueError(f"{path}: instances: expected a list of {{id, class, class_id, ...}}")
    if [i["id"] for i in inst] != list(range(len(inst))):
        raise ValueError(f"{path}: instances: expected ids 0..{len(inst) - 1} in order, got {[i['id'] for i in inst]}")
    if [i["class"] for i in inst[:2]] != ["table", "floor"]:
        raise ValueError(f"{path}: scene {scene_dir.name!r} must have instance 0 = table and 1 = floor "
                         f"(docs/dataset.md), got classes {[i['class'] for i in inst]}")
    _render_size(info, path)
    return info


class TabletopDataset(torch.utils.data.Dataset):
    """Multi-view samples of a dataset folder, one per (scene, frame).

    Args:
        root: dataset folder written by :func:`build_dataset`.
        input_views: views that make ``P_raw``: a count (the first n views) or indices; the others
            are the held-out ``target_views``. Default: the first half (at least one).
        voxel_size: ``P_raw`` voxel edge [m]; None or 0 keeps every pixel.
        crop: drop ``P_raw`` points outside the scene's workspace box (the table top region).
        normals: also load ``normals`` [V, H, W, 3].
        scenes: restrict to these scene names.

    Each sample is a dict: ``images`` [V, H, W, 3] float32 in [0, 1], ``depths`` [V, H, W] [m]
    (0 = invalid), ``segmentation`` [V, H, W] int64 instance ids (-1 background), ``Ks`` [V, 3, 3],
    ``viewmats`` [V, 4, 4], ``input_views`` [Vi] and ``target_views`` [Vt] int64, ``points`` [N, 3]
    float32 and ``colors`` [N, 3] float32 (``P_raw``), ``instance_classes`` [I] int64 class id of
    every instance id, ``workspace`` [2, 3], ``scene_index`` and ``frame_index`` int64 scalars.
    """

    def __init__(
        self,
        root: str | Path,
        input_views: int | Sequence[int] | None = None,
        voxel_size: float | None = 0.005,
        crop: bool = True,
        normals: bool = False,
        scenes: Sequence[str] | None = None,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"root: no such folder {self.root}")
        names = sorted(_existing_scene_names(self.root))
        if scenes is not None:
            _check_scenes_arg(scenes)
            scenes = [str(n) for n in scenes]
            missing = sorted(set(scenes) - set(names))
            if missing:
                raise ValueError(f"scenes: not in {self.root}: {missing}")
            names = [n for n in names if n in set(scenes)]
        self.scene_names = names
        self.scene_info = [_read_scene_info(self.root / n) for n in names]
        self._sizes = [_render_size(info, self.root / n / "scene.json") for info, n in zip(self.scene_info, names)]
        self.items = [(si, k) for si, n in enumerate(names) for k in complete_frames(self.root / n)]
        if not self.items:
            raise ValueError(f"root: {self.root} holds no complete frames")
        self.voxel_size = voxel_size
        self.crop = bool(crop)
        self.normals = bool(normals)
        self._input_views = input_views

    def __len__(self) -> int:
        return len(self.items)

    def frame_dir(self, index: int) -> Path:
        si, k = self.items[index]
        return self.root / self.scene_names[si] / _frame_name(k)

    def split_views(self, V: int) -> tuple[Tensor, Tensor]:
        """(input_views, target_views) int64 index tensors for frames of V views."""
        iv = self._input_views
        if iv is None:
            iv = max(1, V // 2)
        if isinstance(iv, int):
            if not 1 <= iv <= V:
                raise ValueError(f"input_views: expected a count in [1, {V}], got {iv}")
            inp = list(range(iv))
        else:
            inp = sorted({int(i) for i in iv})
            if not inp or inp[0] < 0 or inp[-1] >= V:
                raise ValueError(f"input_views: expected indices in [0, {V}), got {list(iv)}")
        tgt = [v for v in range(V) if v not in inp]
        return torch.tensor(inp, dtype=torch.long), torch.tensor(tgt, dtype=torch.long)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        index %= len(self)
        si, k = self.items[index]
        info = self.scene_info[si]
        sample = read_frame(self.frame_dir(index), normals=self.normals, size=self._sizes[si])
        V = sample["images"].shape[0]
        inp, tgt = self.split_views(V)
        ws = torch.tensor(info["workspace"], dtype=torch.float32)
        cloud = fuse_views(
            sample["images"],
            sample["depths"],
            sample["Ks"],
            sample["viewmats"],
            views=inp,
            workspace=ws if self.crop else None,
            voxel_size=self.voxel_size,
        )
        if cloud.points.shape[0] == 0:
            where = f" in the workspace {info['workspace']}" if self.crop else ""
            raise ValueError(f"{self.frame_dir(index)}: P_raw is empty: no pixel with depth in input views "
                             f"{inp.tolist()}{where} (scene {self.scene_names[si]!r})")
        classes = torch.full((len(info["instances"]),), -1, dtype=torch.long)
        for inst in info["instances"]:
            classes[inst["id"]] = inst["class_id"]
        sample.update(
            input_views=inp,
            target_views=tgt,
            points=cloud.points,
            colors=cloud.colors,
            instance_classes=classes,
            workspace=ws,
            scene_index=torch.tensor(si),
            frame_index=torch.tensor(k),
        )
        return sample


def collate_samples(batch: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Batch samples: per-view tensors are stacked [B, V, ...]; ``points``/``colors`` are
    concatenated [sum N, 3] with ``offsets`` [B] int64 cumulative end indices (Pointcept style);
    ``instance_classes`` is padded with -1 to the largest instance count."""
    if not batch:
        raise ValueError("batch: expected at least one sample")
    out: dict[str, Tensor] = {}
    for key in batch[0]:
        vals = [b[key] for b in batch]
        if key in ("points", "colors"):
            out[key] = torch.cat(vals, 0)
        elif key == "instance_classes":
            n = max(v.numel() for v in vals)
            out[key] = torch.stack([torch.cat([v, v.new_full((n - v.numel(),), -1)]) for v in vals])
        else:
            out[key] = torch.stack(vals)
    out["offsets"] = torch.cumsum(torch.tensor([b["points"].shape[0] for b in batch]), 0)
    return out
