"""Multi-view image sets for fitting one static 3DGS scene: a bundled tabletop scene rendered from
many cameras (Newton, cached on disk), or a user's COLMAP capture.

Both give a :class:`MultiViewScene`: images, OpenCV cameras, an initial coloured point cloud and a
train / held-out split in gsplat's convention (every ``test_every``-th view is held out).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from splatkit.cameras import camera_centers, camera_extent


@dataclass
class MultiViewScene:
    """Views of one static scene, on the CPU.

    Attributes:
        images: [V, H, W, 3] float32 RGB in [0, 1].
        Ks: [V, 3, 3] float32 pinhole intrinsics.
        viewmats: [V, 4, 4] float32 OpenCV world-to-camera.
        names: [V] view names.
        points: [P, 3] float32 initial points [m] (fused depth or SfM points).
        colors: [P, 3] float32 their colours in [0, 1].
        train: [T] int64 indices of the training views.
        test: [V - T] int64 indices of the held-out views.
    """

    images: Tensor
    Ks: Tensor
    viewmats: Tensor
    names: list[str]
    points: Tensor
    colors: Tensor
    train: Tensor
    test: Tensor

    @property
    def height(self) -> int:
        return int(self.images.shape[1])

    @property
    def width(self) -> int:
        return int(self.images.shape[2])

    def camera_centers(self) -> Tensor:
        """[V, 3] camera positions in the world (:func:`splatkit.cameras.camera_centers`)."""
        return camera_centers(self.viewmats)

    def scene_scale(self) -> float:
        """gsplat's scene extent (:func:`splatkit.cameras.camera_extent`) [m]."""
        return camera_extent(self.viewmats)


def split_views(V: int, test_every: int) -> tuple[Tensor, Tensor]:
    """(train, test) indices: view ``i`` is held out when ``i % test_every == 0`` (gsplat's split);
    ``test_every = 0`` holds none out."""
    if isinstance(test_every, bool) or not isinstance(test_every, int) or test_every < 0 or test_every == 1:
        raise ValueError(f"test_every: expected 0 (no held-out views) or an int >= 2, got {test_every!r}")
    idx = torch.arange(V)
    if test_every == 0:
        return idx, idx[:0]
    held = idx % test_every == 0
    return idx[~held], idx[held]


def bundled_views(
    cache_dir: str | os.PathLike,
    scene: str = "tabletop_a",
    views: int = 40,
    width: int = 128,
    height: int = 96,
    seed: int = 0,
    test_every: int = 8,
    voxel_size: float = 0.02,
    device: str = "cpu",
) -> MultiViewScene:
    """A bundled tabletop scene (its settled first frame) rendered from ``views`` hemisphere cameras.

    The frame is simulated and rendered once into ``cache_dir/<scene>-<views>v-<W>x<H>-s<seed>``
    (about 10 s on a CPU for 40 views of 128x96) and read from there afterwards. The initial cloud
    fuses the depth maps of the *training* views only, voxelised to ``voxel_size`` [m].

    Args:
        cache_dir: folder for the rendered frame (created).
        scene: a bundled scene name (``tabletop_a``, ``tabletop_b``, ``tabletop_c``) or a ``.usda`` path.
        views, width, height: cameras and image size [px].
        seed: camera sampling seed.
        test_every: every ``test_every``-th view is held out (0 = none).
        voxel_size: voxel edge of the fused initial cloud [m].
        device: Warp device for simulating and rendering.
    """
    from splatkit.data import complete_frames, fuse_views, read_frame
    from splatkit.scenes.dataset import RenderSettings, write_scene
    from splatkit.scenes.generate import bundled_scene_paths

    bundled = bundled_scene_paths()
    p = Path(scene)
    if p.suffix in (".usda", ".usd"):
        if not p.is_file():
            raise ValueError(f"scene: no such file {p}")
        usd, name = p, p.stem
    elif scene in bundled:
        usd, name = bundled[scene], scene
    else:
        raise ValueError(f"scene: expected one of {sorted(bundled)} or a .usda path, got {scene!r}")
    if int(views) < 2:
        raise ValueError(f"views: expected >= 2, got {views}")
    # a tighter ring than the pretraining data's: every camera sees the table, few see past the floor
    settings = RenderSettings(views=int(views), width=int(width), height=int(height), radius=(0.55, 0.8),
                              target_jitter=0.02)
    scene_dir = Path(cache_dir) / f"{name}-{views}v-{width}x{height}-s{seed}"
    if 0 not in complete_frames(scene_dir):
        write_scene(usd, scene_dir, 1, settings, seed=seed, device=device)
    f = read_frame(scene_dir / "frame_0000")
    train, test = split_views(int(views), test_every)
    cloud = fuse_views(f["images"], f["depths"], f["Ks"], f["viewmats"], views=train, voxel_size=voxel_size)
    return MultiViewScene(
        images=f["images"], Ks=f["Ks"], viewmats=f["viewmats"], names=[f"view_{v:02d}" for v in range(int(views))],
        points=cloud.points.cpu(), colors=cloud.colors.cpu(), train=train, test=test)


def colmap_views(
    sparse_dir: str | os.PathLike,
    images_dir: str | os.PathLike,
    downscale: float = 1.0,
    test_every: int = 8,
) -> MultiViewScene:
    """A COLMAP capture via :mod:`splatkit.colmap`: images undistorted and resized by 1/``downscale``.

    All images must come out the same size (one camera, or cameras of one size), as the trainer
    renders a batch of one size.
    """
    from splatkit.colmap import load_image, read_colmap

    sc = read_colmap(sparse_dir, images_dir)
    imgs, Ks = [], []
    for i in range(len(sc)):
        img, K = load_image(sc, i, downscale)
        if imgs and img.shape != imgs[0].shape:
            raise ValueError(f"images_dir: {sc.names[i]} is {img.shape[1]}x{img.shape[0]} after undistortion, "
                             f"{sc.names[0]} is {imgs[0].shape[1]}x{imgs[0].shape[0]}; expected one image size")
        imgs.append(img)
        Ks.append(K)
    if sc.points.shape[0] == 0:
        raise ValueError(f"sparse_dir: {sparse_dir} has no 3D points to start from")
    train, test = split_views(len(sc), test_every)
    return MultiViewScene(images=torch.stack(imgs), Ks=torch.stack(Ks), viewmats=sc.viewmats, names=list(sc.names),
                          points=sc.points, colors=sc.point_colors, train=train, test=test)


def mean_color_psnr(scene: MultiViewScene) -> float:
    """PSNR [dB] of the trivial predictor that paints every held-out pixel the training views' mean
    colour, averaged over the held-out views (as the trainer's PSNR is)."""
    if scene.test.numel() == 0:
        raise ValueError("scene: has no held-out views")
    mean = scene.images[scene.train].reshape(-1, 3).double().mean(0)
    mse = ((scene.images[scene.test].double() - mean) ** 2).mean(dim=(1, 2, 3)).clamp_min(1e-12)
    return float((-10.0 * torch.log10(mse)).mean())
