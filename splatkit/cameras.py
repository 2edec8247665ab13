"""Camera utilities: OpenCV world-to-camera ``viewmats`` and pinhole intrinsics ``Ks`` (as gsplat).

Conventions. A viewmat maps world points to camera coordinates with OpenCV axes (x right, y down,
z forward). Pixel ``(u, v)`` covers ``[u, u+1) x [v, v+1)``, so the pixel centre of column ``i`` is
``u = i + 0.5`` and ``u = fx * x / z + cx``. Depth is planar (camera z) in metres; 0 marks no hit.
Newton and USD cameras are camera-to-world transforms with OpenGL axes (x right, y up, -z forward).

All functions take and return torch tensors on the caller's device and broadcast over leading
batch dimensions.
"""

from __future__ import annotations

import enum

import math
from collections.abc import Sequence

import torch
from torch import Tensor

# flips y and z: OpenGL camera axes <-> OpenCV camera axes (its own inverse)
_GL_TO_CV = (1.0, -1.0, -1.0, 1.0)


def _check_square(name: str, t: Tensor, n: int) -> None:
    if not isinstance(t, Tensor) or t.ndim < 2 or tuple(t.shape[-2:]) != (n, n):
        shape = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
        raise ValueError(f"{name}: expected a tensor of shape [..., {n}, {n}], got {shape}")


def opengl_c2w_to_viewmat(c2w: Tensor) -> Tensor:
    """OpenGL/USD/Newton camera-to-world [..., 4, 4] -> OpenCV world-to-camera viewmat [..., 4, 4].

    ``viewmat = inverse(c2w @ diag(1, -1, -1, 1))``; the inverse of a rigid transform is taken in
    closed form (R^T, -R^T t), so the result stays exactly rigid.
    """
    _check_square("c2w", c2w, 4)
    flip = torch.tensor(_GL_TO_CV, dtype=c2w.dtype, device=c2w.device)
    c2w_cv = c2w * flip  # scales the columns: camera axes y, z flip
    return rigid_inverse(c2w_cv)


def viewmat_to_opengl_c2w(viewmat: Tensor) -> Tensor:
    """OpenCV world-to-camera viewmat [..., 4, 4] -> OpenGL camera-to-world [..., 4, 4]."""
    _check_square("viewmat", viewmat, 4)
    flip = torch.tensor(_GL_TO_CV, dtype=viewmat.dtype, device=viewmat.device)
    return rigid_inverse(viewmat) * flip


def rigid_inverse(T: Tensor) -> Tensor:
    """Inverse of rigid transforms [..., 4, 4] (rotation + translation), in closed form."""
    _check_square("T", T, 4)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = torch.zeros_like(T)
    Rt = R.transpose(-1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def intrinsics_from_fovy(
    fovy: float, width: int, height: int, *, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> Tensor:
    """Pinhole K [3, 3] from a vertical field of view [rad], square pixels, centred principal point.

    ``fx = fy = height / (2 tan(fovy / 2))``, ``cx = width / 2``, ``cy = height / 2``: the camera
    Newton's ``SensorCamera.compute_camera_rays_pinhole(width, height, camera_fov=fovy)`` renders.
    """
    if not 0.0 < float(fovy) < math.pi:
        raise ValueError(f"fovy: expected radians in (0, pi), got {fovy}")
    if int(width) <= 0 or int(height) <= 0:
        raise ValueError(f"width, height: expected positive sizes, got {width}x{height}")
    f = float(height) / (2.0 * math.tan(0.5 * float(fovy)))
    return torch.tensor(
        [[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]], dtype=dtype, device=device
    )


def fovy_from_intrinsics(K: Tensor, height: int) -> Tensor:
    """Vertical field of view [rad] of K [..., 3, 3] for an image ``height`` pixels tall."""
    _check_square("K", K, 3)
    return 2.0 * torch.atan(0.5 * float(height) / K[..., 1, 1])


def look_at(eye: Tensor, target: Tensor, up: Sequence[float] | Tensor = (0.0, 0.0, 1.0)) -> Tensor:
    """OpenCV viewmats [..., 4, 4] of cameras at ``eye`` [..., 3] looking at ``target`` [..., 3].

    The camera's image "up" (-y) is as close to ``up`` as possible; ``up`` must not be parallel to
    the viewing direction.
    """
    eye = torch.as_tensor(eye)
    target = torch.as_tensor(target, dtype=eye.dtype, device=eye.device)
    up_t = torch.as_tensor(up, dtype=eye.dtype, device=eye.device)
    if eye.shape[-1] != 3 or target.shape[-1] != 3 or up_t.shape[-1] != 3:
        raise ValueError("eye, target, up: expected tensors whose last dimension is 3")
    z = target - eye
    z = z / z.norm(dim=-1, keepdim=True)
    x = torch.linalg.cross(z, up_t.expand_as(z))
    nx = x.norm(dim=-1, keepdim=True)
    if bool((nx < 1e-8).any()):
        raise ValueError("up: parallel to the viewing direction of some camera")
    x = x / nx
    y = torch.linalg.cross(z, x)  # completes a right-handed frame with y pointing down
    R = torch.stack([x, y, z], dim=-2)  # rows: camera axes in world coordinates
    batch = torch.broadcast_shapes(eye.shape[:-1], R.shape[:-2])
    out = torch.zeros(*batch, 4, 4, dtype=eye.dtype, device=eye.device)
    out[..., :3, :3] = R
    out[..., :3, 3] = -(R @ eye.unsqueeze(-1)).squeeze(-1)
    out[..., 3, 3] = 1.0
    return out


def camera_centers(viewmat: Tensor) -> Tensor:
    """World positions [..., 3] of the camera centres of viewmats [..., 4, 4]."""
    _check_square("viewmat", viewmat, 4)
    R = viewmat[..., :3, :3]
    t = viewmat[..., :3, 3:]
    return -(R.transpose(-1, -2) @ t).squeeze(-1)


def camera_extent(viewmats: Tensor) -> float:
    """gsplat's scene scale of a camera set: the largest distance [m] of a camera centre of
    viewmats [V, 4, 4] from their mean."""
    c = camera_centers(viewmats).double()
    return float((c - c.mean(0)).norm(dim=-1).max())


def pixel_centers(height: int, width: int, *, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """Pixel-centre coordinates [H, W, 2] as (u, v) = (column + 0.5, row + 0.5)."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device) + 0.5,
        torch.arange(width, dtype=dtype, device=device) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def backproject(depth: Tensor, K: Tensor, viewmat: Tensor) -> Tensor:
    """World points of every pixel of planar depth maps.

    Args:
        depth: [..., H, W] planar depth [m] (camera z); 0 marks no hit (the point lands on the
            camera centre: mask with ``depth > 0``).
        K: [..., 3, 3] intrinsics.
        viewmat: [..., 4, 4] OpenCV world-to-camera.

    Returns:
        [..., H*W, 3] world points [m], row-major over (row, column).
    """
    if not isinstance(depth, Tensor) or depth.ndim < 2:
        raise ValueError(f"depth: expected a tensor [..., H, W], got {getattr(depth, 'shape', type(depth))}")
    _check_square("K", K, 3)
    _check_square("viewmat", viewmat, 4)
    H, W = depth.shape[-2:]
    dtype = depth.dtype if depth.is_floating_point() else torch.float32
    uv = pixel_centers(H, W, dtype=dtype, device=depth.device).reshape(H * W, 2)
    z = depth.to(dtype).reshape(*depth.shape[:-2], H * W)
    K = K.to(dtype)
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    x = (uv[:, 0] - cx) / fx * z
    y = (uv[:, 1] - cy) / fy * z
    cam = torch.stack([x, y, z], dim=-1)  # [..., HW, 3]
    R = viewmat[..., :3, :3].to(dtype)
    t = viewmat[..., :3, 3].to(dtype)
    # world = R^T (cam - t)
    return (cam - t.unsqueeze(-2)) @ R


def project(points: Tensor, K: Tensor, viewmat: Tensor) -> tuple[Tensor, Tensor]:
    """Project world points into a camera.

    Args:
        points: [..., N, 3] world points [m].
        K: [..., 3, 3] intrinsics.
        viewmat: [..., 4, 4] OpenCV world-to-camera.

    Returns:
        ``(uv, z)``: uv [..., N, 2] continuous pixel coordinates (pixel centres at +0.5) and z
        [..., N] planar depth [m]. Points behind the camera get z <= 0 and meaningless uv.
    """
    if not isinstance(points, Tensor) or points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"points: expected a tensor [..., N, 3], got {getattr(points, 'shape', type(points))}")
    _check_square("K", K, 3)
    _check_square("viewmat", viewmat, 4)
    R = viewmat[..., :3, :3].to(points.dtype)
    t = viewmat[..., :3, 3].to(points.dtype)
    cam = points @ R.transpose(-1, -2) + t.unsqueeze(-2)
    z = cam[..., 2]
    K = K.to(points.dtype)
    safe = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
    u = K[..., 0, 0, None] * cam[..., 0] / safe + K[..., 0, 2, None]
    v = K[..., 1, 1, None] * cam[..., 1] / safe + K[..., 1, 2, None]
    return torch.stack([u, v], dim=-1), z


def sample_hemisphere_viewmats(
    n: int,
    target: Sequence[float] | Tensor = (0.0, 0.0, 0.0),
    *,
    radius: tuple[float, float] = (0.6, 0.9),
    elevation: tuple[float, float] = (math.radians(25.0), math.radians(70.0)),
    target_jitter: float = 0.05,
    generator: torch.Generator | None = None,
    stratified: bool = True,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Random OpenCV viewmats [n, 4, 4] on a hemisphere (z up) around ``target``, looking at it.

    Args:
        n: number of cameras.
        target: look-at centre [m].
        radius: (min, max) distance from the target [m].
        elevation: (min, max) elevation above the horizontal plane [rad], below pi/2.
        target_jitter: each camera looks at ``target`` plus uniform noise of this half width [m].
        generator: torch RNG (CPU) for reproducible draws.
        stratified: spread azimuths over n equal sectors (one random azimuth in each) instead of
            drawing them independently, so few views still surround the scene.
        dtype: output dtype.

    Returns:
        [n, 4, 4] viewmats on the CPU.
    """
    if n < 1:
        raise ValueError(f"n: expected >= 1, got {n}")
    if not (0.0 <= elevation[0] <= elevation[1] < 0.5 * math.pi):
        raise ValueError(f"elevation: expected 0 <= min <= max < pi/2 radians, got {elevation}")
    if not (0.0 < radius[0] <= radius[1]):
        raise ValueError(f"radius: expected 0 < min <= max, got {radius}")
    g = generator
    u = torch.rand(n, 4, generator=g, dtype=torch.float64)
    jit = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2.0 - 1.0) * target_jitter
    if stratified:
        az = (torch.arange(n, dtype=torch.float64) + u[:, 0]) * (2.0 * math.pi / n) + u[0, 3] * 2.0 * math.pi
    else:
        az = u[:, 0] * 2.0 * math.pi
    # uniform in sin(elevation): uniform over the spherical zone's area
    s0, s1 = math.sin(elevation[0]), math.sin(elevation[1])
    el = torch.asin(s0 + (s1 - s0) * u[:, 1])
    r = radius[0] + (radius[1] - radius[0]) * u[:, 2]
    c = torch.as_tensor(target, dtype=torch.float64)
    eye = c + torch.stack([r * el.cos() * az.cos(), r * el.cos() * az.sin(), r * el.sin()], dim=-1)
    return look_at(eye, c + jit).to(dtype)


class RollingShutterType(enum.Enum):
    """gsplat's rolling-shutter modes (``rasterization(rolling_shutter=..., viewmats_rs=...)``, with
    ``with_ut=True``): the order in which the sensor reads its rows or columns between the
    frame's start pose (``viewmats``) and end pose (``viewmats_rs``); ``GLOBAL`` reads all at once."""

    ROLLING_TOP_TO_BOTTOM = 0
    ROLLING_LEFT_TO_RIGHT = 1
    ROLLING_BOTTOM_TO_TOP = 2
    ROLLING_RIGHT_TO_LEFT = 3
    GLOBAL = 4
