"""The multi-view tabletop dataset: reader and torch Dataset (``splatkit.scenes.dataset`` writes it).

On-disk format (``docs/dataset.md`` has the full description)::

    root/dataset.json                      scenes and build settings
    root/<scene>/scene.json                instances (id, class, body, shapes), workspace, settings
    root/<scene>/frame_0000/meta.json      cameras (K, viewmat), poses, simulator state
    root/<scene>/frame_0000/rgb_00.png     8-bit sRGB
    root/<scene>/frame_0000/depth_00.png   16-bit planar depth [mm], 0 = no hit
    root/<scene>/frame_0000/seg_00.png     16-bit instance id + 1, 0 = background
    root/<scene>/frame_0000/shape_00.png   16-bit Newton shape index + 1, 0 = background
    root/<scene>/frame_0000/normal_00.png  8-bit world normals, (n + 1) / 2 * 255

Frames are written into hidden temporary folders and renamed into place, so a complete
``frame_XXXX`` folder is never half-written; the reader skips the temporaries.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from splatkit.cameras import backproject

FRAME_PREFIX = "frame_"


# --------------------------------------------------------------------------------------------
# small file helpers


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


def read_json(path: Path) -> dict:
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


def check_scene_names(scenes) -> None:
    if isinstance(scenes, (str, bytes, os.PathLike)):
        raise TypeError(f"scenes: expected a sequence of scene names or paths, got the single value {scenes!r}; "
                        f"pass [{str(scenes)!r}]")


def frame_name(k: int) -> str:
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
            if p.name != frame_name(int(digits)):
                raise ValueError(f"{p}: not a frame folder name; frame {int(digits)} is {frame_name(int(digits))}")
            out.append(int(digits))
    return sorted(out)


def scene_names_in(root: Path) -> list[str]:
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
    Ks, viewmats = _frame_cameras(read_json(meta_path), meta_path)
    if size is None:
        scene_json = frame_dir.parent / "scene.json"
        size = _render_size(read_json(scene_json), scene_json) if scene_json.is_file() else None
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
    info = read_json(path)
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
        root: dataset folder written by :func:`splatkit.scenes.dataset.build_dataset`.
        input_views: views that make ``P_raw``: a count (the first n views) or indices; the others
            are the held-out ``target_views``. Default: the first half (at least one).
        voxel_size: ``P_raw`` voxel edge [m]; None or 0 keeps every pixel.
        crop: drop ``P_raw`` points outside the scene's workspace box (the table top region).
        normals: also load ``normals`` [V, H, W, 3].
        scenes: restrict to these scene names.

    Each sample is a dict: ``images`` [V, H, W, 3] float32 in [0, 1], ``depths`` [V, H, W] [m]
    (0 = invalid), ``segmentation`` [V, H, W] int64 instance ids (-1 background), ``Ks`` [V, 3, 3],
    ``viewmats`` [V, 4, 4], ``input_views`` [Vi] and ``target_views`` [Vt] int64, ``points`` [N, 3]
    float32 and ``colors`` [N, 3] float32 (``P_raw``), ``point_instances`` [N] int64 instance id of
    every point (-1 background), ``instance_classes`` [I] int64 class id of every instance id,
    ``workspace`` [2, 3], ``scene_index`` and ``frame_index`` int64 scalars.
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
        names = sorted(scene_names_in(self.root))
        if scenes is not None:
            check_scene_names(scenes)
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
        return self.root / self.scene_names[si] / frame_name(k)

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
        # each point's instance: that of the first pixel that fell in its voxel
        first = torch.full((cloud.points.shape[0],), cloud.sources.shape[0], dtype=torch.long).scatter_reduce(
            0, cloud.inverse, torch.arange(cloud.sources.shape[0]), "amin")
        src = cloud.sources[first]
        sample.update(
            input_views=inp,
            target_views=tgt,
            points=cloud.points,
            colors=cloud.colors,
            point_instances=sample["segmentation"][src[:, 0], src[:, 1], src[:, 2]],
            instance_classes=classes,
            workspace=ws,
            scene_index=torch.tensor(si),
            frame_index=torch.tensor(k),
        )
        return sample


def collate_samples(batch: list[dict[str, Tensor]]) -> dict[str, Tensor]:
    """Batch samples: per-view tensors are stacked [B, V, ...]; ``points``/``colors``/``point_instances`` are
    concatenated [sum N, 3] with ``offsets`` [B] int64 cumulative end indices (Pointcept style);
    ``instance_classes`` is padded with -1 to the largest instance count."""
    if not batch:
        raise ValueError("batch: expected at least one sample")
    out: dict[str, Tensor] = {}
    for key in batch[0]:
        vals = [b[key] for b in batch]
        if key in ("points", "colors", "point_instances"):
            out[key] = torch.cat(vals, 0)
        elif key == "instance_classes":
            n = max(v.numel() for v in vals)
            out[key] = torch.stack([torch.cat([v, v.new_full((n - v.numel(),), -1)]) for v in vals])
        else:
            out[key] = torch.stack(vals)
    out["offsets"] = torch.cumsum(torch.tensor([b["points"].shape[0] for b in batch]), 0)
    return out
