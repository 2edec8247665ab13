"""Multi-view rendering of a simulated scene with ``newton.sensors.SensorCamera``.

Outputs per view: RGB (sRGB uint8), planar depth [m] (0 = no hit), shape index and body index
segmentation (-1 = background), and world-space normals. Cameras come in and go out as OpenCV
world-to-camera ``viewmats`` with pinhole ``K`` (see :mod:`splatkit.cameras`); Newton's cameras are
OpenGL camera-to-world transforms, converted here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp
from scipy.spatial.transform import Rotation

from splatkit.cameras import intrinsics_from_fovy, opengl_c2w_to_viewmat, viewmat_to_opengl_c2w

_BACKGROUND_SHAPE = 0xFFFFFFFF  # Newton's shape-index clear value


@dataclass
class RenderedViews:
    """Images of V views, numpy, on the host.

    Attributes:
        rgb: [V, H, W, 3] uint8, sRGB.
        depth: [V, H, W] float32 planar depth [m]; 0 where a ray hits nothing.
        shape: [V, H, W] int64 Newton shape index; -1 background.
        body: [V, H, W] int64 Newton body index; -1 background or a static shape.
        normal: [V, H, W, 3] float32 world-space unit normals; 0 background.
        Ks: [V, 3, 3] float32 intrinsics.
        viewmats: [V, 4, 4] float32 OpenCV world-to-camera.
    """

    rgb: np.ndarray
    depth: np.ndarray
    shape: np.ndarray
    body: np.ndarray
    normal: np.ndarray
    Ks: np.ndarray
    viewmats: np.ndarray


def viewmats_to_newton_transforms(viewmats: np.ndarray | torch.Tensor) -> np.ndarray:
    """OpenCV viewmats [V, 4, 4] -> Newton camera transforms [V, 7] (px, py, pz, qx, qy, qz, qw)."""
    vm = torch.as_tensor(np.asarray(viewmats), dtype=torch.float64)
    if vm.ndim != 3 or tuple(vm.shape[1:]) != (4, 4):
        raise ValueError(f"viewmats: expected [V, 4, 4], got {tuple(vm.shape)}")
    c2w = viewmat_to_opengl_c2w(vm).numpy()
    quat = Rotation.from_matrix(c2w[:, :3, :3]).as_quat()  # scipy is xyzw, like Newton
    return np.concatenate([c2w[:, :3, 3], quat], axis=1)


def usd_camera_viewmats(stage_or_path, width: int, height: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Viewmats and Ks of the ``UsdGeom.Camera`` prims of a stage (in prim order).

    The vertical field of view comes from ``verticalAperture`` and ``focalLength``; the image
    aspect is that of ``width``/``height`` (square pixels), as Newton's pinhole rays assume.

    Returns:
        ``(viewmats [R, 4, 4], Ks [R, 3, 3], prim_paths)``, float32.
    """
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(stage_or_path)) if not isinstance(stage_or_path, Usd.Stage) else stage_or_path
    vms, Ks, paths = [], [], []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Camera):
            continue
        cam = UsdGeom.Camera(prim)
        m = np.array(cam.ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64)
        c2w = m.T  # Gf matrices act on row vectors
        fovy = 2.0 * math.atan(0.5 * cam.GetVerticalApertureAttr().Get() / cam.GetFocalLengthAttr().Get())
        vms.append(opengl_c2w_to_viewmat(torch.from_numpy(c2w)).numpy())
        Ks.append(intrinsics_from_fovy(fovy, width, height, dtype=torch.float64).numpy())
        paths.append(str(prim.GetPath()))
    if not vms:
        return np.zeros((0, 4, 4), np.float32), np.zeros((0, 3, 3), np.float32), []
    return np.stack(vms).astype(np.float32), np.stack(Ks).astype(np.float32), paths


class SceneRenderer:
    """Renders V pinhole views of a Newton model with one shared field of view.

    Args:
        model: finalized Newton model (one world).
        width, height: image size [px].
        fovy: vertical field of view [rad].
        shadows: cast shadows from the default directional light.
    """

    def __init__(self, model, width: int, height: int, fovy: float = math.radians(55.0), shadows: bool = True):
        from newton.sensors import SensorCamera

        if width <= 0 or height <= 0:
            raise ValueError(f"width, height: expected positive sizes, got {width}x{height}")
        self.model = model
        self.width, self.height, self.fovy = int(width), int(height), float(fovy)
        self.device = model.device
        config = SensorCamera.RenderConfig()
        config.enable_shadows = bool(shadows)
        self.camera = SensorCamera(model, default_render_config=config)
        self.camera.create_default_light(enable_shadows=bool(shadows))
        self.rays = SensorCamera.compute_camera_rays_pinhole(
            self.width, self.height, camera_fov=self.fovy, device=self.device
        )
        self.K = intrinsics_from_fovy(self.fovy, self.width, self.height).numpy()
        self._buffers: dict[int, dict] = {}
        self._shape_body = model.shape_body.numpy().astype(np.int64)

    def _alloc(self, V: int) -> dict:
        if V not in self._buffers:
            c, W, H = self.camera, self.width, self.height
            self._buffers[V] = {
                "color": c.allocate_image_color(V, W, H),
                "depth": c.allocate_image_depth_forward(V, W, H),
                "shape": c.allocate_image_shape_index(V, W, H),
                "normal": c.allocate_image_normal(V, W, H),
                # every view renders world 0 (the default maps view i to world i)
                "worlds": wp.zeros(V, dtype=wp.int32, device=self.device),
            }
        return self._buffers[V]

    def render(self, state, viewmats: np.ndarray | torch.Tensor) -> RenderedViews:
        """Render the views of ``viewmats`` [V, 4, 4] (OpenCV world-to-camera) of ``state``.

        Refits the shape BVH from ``state`` first, so it is safe to call after stepping.
        """
        vm = np.asarray(viewmats.detach().cpu() if isinstance(viewmats, torch.Tensor) else viewmats, dtype=np.float32)
        if vm.ndim != 3 or vm.shape[1:] != (4, 4) or vm.shape[0] < 1:
            raise ValueError(f"viewmats: expected [V, 4, 4] with V >= 1, got {vm.shape}")
        V = vm.shape[0]
        buf = self._alloc(V)
        tf = viewmats_to_newton_transforms(vm).astype(np.float32)
        transforms = wp.array(tf, dtype=wp.transformf, device=self.device)
        self.model.bvh_refit_shapes(state)
        self.camera.update(
            state,
            transforms,
            self.rays,
            color_image=buf["color"],
            forward_depth_image=buf["depth"],
            shape_index_image=buf["shape"],
            normal_image=buf["normal"],
            world_indices=buf["worlds"],
        )
        H, W = self.height, self.width
        rgba = buf["color"].numpy().view(np.uint8).reshape(V, H, W, 4)  # packed little-endian RGBA
        shape_u = buf["shape"].numpy()
        hit = shape_u != _BACKGROUND_SHAPE
        shape = np.where(hit, shape_u.astype(np.int64), -1)
        body = np.where(hit, self._shape_body[np.where(hit, shape, 0)], -1)
        depth = buf["depth"].numpy().astype(np.float32)
        depth[~hit] = 0.0
        return RenderedViews(
            rgb=np.ascontiguousarray(rgba[..., :3]),
            depth=depth,
            shape=shape,
            body=body,
            normal=buf["normal"].numpy().astype(np.float32).reshape(V, H, W, 3),
            Ks=np.repeat(self.K[None], V, axis=0).astype(np.float32),
            viewmats=vm.copy(),
        )


# --------------------------------------------------------------------------------------------
# visualisation


def label_palette(n: int, seed: int = 0) -> np.ndarray:
    """[n, 3] uint8 distinct-ish colours for label ids 0..n-1 (golden-ratio hues)."""
    h = (np.arange(n) * 0.61803398875 + 0.13 + seed * 0.1) % 1.0
    s, v = 0.75, 0.95
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [
            np.stack([np.full(n, v), t, np.full(n, p)], -1),
            np.stack([q, np.full(n, v), np.full(n, p)], -1),
            np.stack([np.full(n, p), np.full(n, v), t], -1),
            np.stack([np.full(n, p), q, np.full(n, v)], -1),
            np.stack([t, np.full(n, p), np.full(n, v)], -1),
            np.stack([np.full(n, v), np.full(n, p), q], -1),
        ],
        0,
    )
    return (table[i, np.arange(n)] * 255).astype(np.uint8)


def contact_sheet(rgb: np.ndarray, depth: np.ndarray, segmentation: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """One image with a row of RGB, a row of colour-mapped depth and a row of segmentation.

    Args:
        rgb: [V, H, W, 3] uint8 (RGB order).
        depth: [V, H, W] metres, 0 = invalid (drawn black).
        segmentation: [V, H, W] integer labels, -1 = background (drawn black).
        max_depth: depth mapped to the top of the colormap (default: the largest valid depth).

    Returns:
        [3H, V*W, 3] uint8 in RGB order (flip to BGR for ``cv2.imwrite``).
    """
    from splatkit.visualize import depth_colormap

    V, H, W = depth.shape
    dmap = depth_colormap(torch.from_numpy(np.ascontiguousarray(depth).reshape(V * H, W)), hi=max_depth,
                          near_warm=True).reshape(V, H, W, 3)
    seg = segmentation.astype(np.int64)
    pal = label_palette(int(seg.max()) + 1 if seg.max() >= 0 else 1)
    smap = np.where((seg >= 0)[..., None], pal[np.clip(seg, 0, None)], 0).astype(np.uint8)
    rows = [np.concatenate(list(x), axis=1) for x in (rgb, dmap, smap)]
    return np.concatenate(rows, axis=0)
