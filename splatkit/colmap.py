"""COLMAP sparse models (``cameras``, ``images``, ``points3D``; text or binary) for scene training.

:func:`read_colmap` returns the cameras as OpenCV world-to-camera ``viewmats`` and pinhole ``Ks``
(COLMAP's pixel convention is splatkit's: pixel centres at integer + 0.5) plus each camera's lens
distortion, and the sparse points with their colours. :func:`load_image` reads one image, resizes
it and, for the distorted models, undistorts it (OpenCV's ``getOptimalNewCameraMatrix`` with
``alpha=0``: every output pixel is valid, the border is cropped) and returns the pinhole ``K`` of
the image it returns. Supported models: SIMPLE_PINHOLE, PINHOLE (used as they are), SIMPLE_RADIAL,
RADIAL, OPENCV (undistorted on load); any other model is refused with a ``ValueError``.

``pycolmap`` (reading) and ``opencv-python-headless`` (images) come with ``pip install "splatkit[train]"``
and are imported only by these functions.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from splatkit.cameras import camera_centers, camera_extent

__all__ = ["ColmapScene", "read_colmap", "load_image", "undistort", "SUPPORTED_MODELS"]

#: model name -> number of distortion coefficients it has (of k1, k2, p1, p2)
SUPPORTED_MODELS: dict[str, int] = {"SIMPLE_PINHOLE": 0, "PINHOLE": 0, "SIMPLE_RADIAL": 1, "RADIAL": 2, "OPENCV": 4}


def _pycolmap():
    try:
        import pycolmap
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError('splatkit.colmap needs pycolmap: pip install "splatkit[train]"') from e
    return pycolmap


def _cv2():
    try:
        import cv2
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError('splatkit.colmap needs opencv-python-headless: pip install "splatkit[train]"') from e
    return cv2


@dataclass
class ColmapScene:
    """A COLMAP reconstruction's registered images (sorted by name) and sparse points.

    Attributes:
        names: [N] image names as stored in the model (relative paths under the image folder).
        image_paths: [N] ``images_dir / name``, or None without an image folder.
        image_ids, camera_ids: [N] int64 COLMAP ids.
        viewmats: [N, 4, 4] float32 OpenCV world-to-camera.
        Ks: [N, 3, 3] float32 pinhole intrinsics of the *distorted* (as captured) images.
        sizes: [N, 2] int64 (width, height) [px] of the captured images.
        models: [N] COLMAP camera model names.
        distortion: [N, 4] float32 OpenCV (k1, k2, p1, p2); zeros for the pinhole models.
        points: [P, 3] float32 sparse points [model units].
        point_colors: [P, 3] float32 in [0, 1].
        point_errors: [P] float32 mean reprojection error [px].
        point_ids: [P] int64 COLMAP point ids, ascending (the order of the other point arrays).
    """

    names: list[str]
    image_paths: list[Path] | None
    image_ids: Tensor
    camera_ids: Tensor
    viewmats: Tensor
    Ks: Tensor
    sizes: Tensor
    models: list[str]
    distortion: Tensor
    points: Tensor
    point_colors: Tensor
    point_errors: Tensor
    point_ids: Tensor

    def __len__(self) -> int:
        return len(self.names)

    def camera_centers(self) -> Tensor:
        """[V, 3] camera positions in the world (:func:`splatkit.cameras.camera_centers`)."""
        return camera_centers(self.viewmats)

    def scene_scale(self) -> float:
        """gsplat's scene extent (:func:`splatkit.cameras.camera_extent`) [m]."""
        return camera_extent(self.viewmats)


def _camera_K_dist(cam, name: str) -> tuple[np.ndarray, np.ndarray, str]:
    model = cam.model_name if hasattr(cam, "model_name") else str(cam.model).split(".")[-1]
    if model not in SUPPORTED_MODELS:
        raise ValueError(f"sparse_dir: camera {cam.camera_id} (image {name!r}) has model {model}; splatkit reads "
                         f"{sorted(SUPPORTED_MODELS)} (undistort the images with COLMAP's image_undistorter first)")
    p = np.asarray(cam.params, dtype=np.float64)
    dist = np.zeros(4)
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        fx = fy = f
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
    elif model == "SIMPLE_RADIAL":
        f, cx, cy, k1 = p
        fx = fy = f
        dist[0] = k1
    elif model == "RADIAL":
        f, cx, cy, k1, k2 = p
        fx = fy = f
        dist[:2] = k1, k2
    else:  # OPENCV
        fx, fy, cx, cy = p[:4]
        dist[:] = p[4:8]
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return K, dist, model


def read_colmap(sparse_dir: str | os.PathLike, images_dir: str | os.PathLike | None = None) -> ColmapScene:
    """Read a COLMAP sparse model folder (``cameras.bin/.txt``, ``images``, ``points3D``).

    Args:
        sparse_dir: the model folder, e.g. ``scene/sparse/0``.
        images_dir: folder the image names are relative to; if given, every image must exist.

    Returns:
        The registered images sorted by name, and the sparse points.

    Raises:
        ValueError: if the folder holds no model, no registered image, a camera of an unsupported
            model, or (with ``images_dir``) names an image that is not there.
    """
    pycolmap = _pycolmap()
    sparse_dir = Path(sparse_dir)
    if not sparse_dir.is_dir():
        raise ValueError(f"sparse_dir: no such folder {sparse_dir}")
    stems = {p.stem for p in sparse_dir.iterdir() if p.suffix in (".bin", ".txt")}
    if not {"cameras", "images", "points3D"} <= stems:
        raise ValueError(f"sparse_dir: {sparse_dir} holds no COLMAP model (expected cameras, images and points3D "
                         f".bin or .txt files)")
    rec = pycolmap.Reconstruction(str(sparse_dir))
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise ValueError(f"sparse_dir: {sparse_dir} has no registered image")
    vms, Ks, sizes, models, dists = [], [], [], [], []
    for im in images:
        cam = rec.cameras[im.camera_id]
        K, dist, model = _camera_K_dist(cam, im.name)
        pose = im.cam_from_world
        pose = pose() if callable(pose) else pose  # a method since pycolmap 3.12 (rigs)
        vm = np.eye(4)
        vm[:3, :4] = pose.matrix()
        vms.append(vm)
        Ks.append(K)
        dists.append(dist)
        sizes.append((int(cam.width), int(cam.height)))
        models.append(model)
    paths = None
    if images_dir is not None:
        paths = [Path(images_dir) / im.name for im in images]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise ValueError(f"images_dir: {len(missing)} of the model's images are not there, e.g. {missing[0]}")
    ids = sorted(rec.points3D)
    pts = [rec.points3D[i] for i in ids]
    xyz = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], dtype=np.float64).reshape(-1, 3)
    err = np.array([p.error for p in pts], dtype=np.float64).reshape(-1)
    return ColmapScene(
        names=[im.name for im in images],
        image_paths=paths,
        image_ids=torch.tensor([im.image_id for im in images], dtype=torch.int64),
        camera_ids=torch.tensor([im.camera_id for im in images], dtype=torch.int64),
        viewmats=torch.from_numpy(np.stack(vms)).float(),
        Ks=torch.from_numpy(np.stack(Ks)).float(),
        sizes=torch.tensor(sizes, dtype=torch.int64),
        models=models,
        distortion=torch.from_numpy(np.stack(dists)).float(),
        points=torch.from_numpy(xyz).float(),
        point_colors=torch.from_numpy(rgb / 255.0).float(),
        point_errors=torch.from_numpy(err).float(),
        point_ids=torch.tensor(ids, dtype=torch.int64),
    )


def undistort(image: np.ndarray, K: np.ndarray, distortion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undistort an image of an OpenCV (k1, k2, p1, p2) camera to a pinhole one.

    The new intrinsics are OpenCV's ``getOptimalNewCameraMatrix`` with ``alpha=0`` (only valid
    pixels), and the image is cropped to that valid rectangle; bilinear resampling.

    Args:
        image: [H, W, C] or [H, W] array (uint8 or float).
        K: [3, 3] intrinsics, pixel centres at integer + 0.5 (COLMAP's and splatkit's convention).
        distortion: [4] (k1, k2, p1, p2).

    Returns:
        ``(image [H', W', ...], K' [3, 3] float64)`` in the same pixel convention.
    """
    cv2 = _cv2()
    dist = np.asarray(distortion, dtype=np.float64).reshape(-1)
    if dist.shape != (4,):
        raise ValueError(f"distortion: expected (k1, k2, p1, p2), got shape {dist.shape}")
    if not np.any(dist):  # a pinhole camera (OpenCV's valid rectangle would still lose a border pixel)
        return image, np.asarray(K, dtype=np.float64).copy()
    H, W = image.shape[:2]
    Kc = np.asarray(K, dtype=np.float64).copy()
    Kc[:2, 2] -= 0.5  # OpenCV puts pixel centres at integers
    Kn, roi = cv2.getOptimalNewCameraMatrix(Kc, dist, (W, H), 0)
    mx, my = cv2.initUndistortRectifyMap(Kc, dist, None, Kn, (W, H), cv2.CV_32FC1)
    out = cv2.remap(image, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    x, y, w, h = (int(v) for v in roi)
    if w <= 0 or h <= 0:
        raise ValueError(f"distortion: {dist.tolist()} leaves no valid pixel after undistortion")
    out = out[y:y + h, x:x + w]
    Kn = Kn.copy()
    Kn[0, 2] += 0.5 - x
    Kn[1, 2] += 0.5 - y
    return out, Kn


def load_image(scene: ColmapScene, index: int, downscale: float = 1.0) -> tuple[Tensor, Tensor]:
    """One image of ``scene``, resized by 1/``downscale`` and undistorted if its model is distorted.

    Args:
        scene: from :func:`read_colmap` with an ``images_dir``.
        index: image index in ``scene`` (0 .. N-1).
        downscale: shrink factor >= 1 (area resampling); the intrinsics scale with the image.

    Returns:
        ``(image [H, W, 3] float32 RGB in [0, 1], K [3, 3] float32)`` on the CPU, pinhole.
    """
    cv2 = _cv2()
    if scene.image_paths is None:
        raise ValueError("scene: read without images_dir; pass images_dir to read_colmap")
    if not (0 <= int(index) < len(scene)):
        raise ValueError(f"index: expected 0 <= index < {len(scene)}, got {index}")
    if not float(downscale) >= 1.0:
        raise ValueError(f"downscale: expected a factor >= 1, got {downscale}")
    path = scene.image_paths[index]
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"scene: cannot read image {path}")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    K = scene.Ks[index].double().numpy().copy()
    W0, H0 = (int(v) for v in scene.sizes[index])
    if img.shape[1] != W0 or img.shape[0] != H0:
        # images downscaled after reconstruction (gsplat's images_N folders): rescale K to them
        K[0] *= img.shape[1] / W0
        K[1] *= img.shape[0] / H0
    dist = scene.distortion[index].double().numpy()
    if np.any(dist != 0):
        img, K = undistort(img, K, dist)
    if downscale != 1.0:
        W, H = max(1, round(img.shape[1] / downscale)), max(1, round(img.shape[0] / downscale))
        K[0] *= W / img.shape[1]
        K[1] *= H / img.shape[0]
        img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(np.ascontiguousarray(img)).float() / 255.0, torch.from_numpy(K).float()
