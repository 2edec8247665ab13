"""splatkit.cameras against closed forms: pinhole K, OpenGL <-> OpenCV, look-at, back-projection."""

from __future__ import annotations

import math

import pytest
import torch

from splatkit.cameras import (
    backproject,
    camera_centers,
    fovy_from_intrinsics,
    intrinsics_from_fovy,
    look_at,
    opengl_c2w_to_viewmat,
    pixel_centers,
    project,
    rigid_inverse,
    sample_hemisphere_viewmats,
    viewmat_to_opengl_c2w,
)


def _random_rigid(g: torch.Generator, n: int) -> torch.Tensor:
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    R = torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return T


def test_intrinsics_from_fovy_closed_form():
    K = intrinsics_from_fovy(math.radians(60.0), 64, 48)
    f = 48 / (2 * math.tan(math.radians(30.0)))
    assert torch.allclose(K, torch.tensor([[f, 0, 32.0], [0, f, 24.0], [0, 0, 1]]), atol=1e-5)
    assert abs(float(fovy_from_intrinsics(K, 48)) - math.radians(60.0)) < 1e-6
    # the top edge of the image is fovy/2 above the optical axis
    uv, z = project(torch.tensor([[0.0, -math.tan(math.radians(30.0)), 1.0]]), K, torch.eye(4))
    assert abs(float(uv[0, 1])) < 1e-4 and abs(float(uv[0, 0]) - 32.0) < 1e-4
    for bad in (0.0, math.pi, -1.0):
        with pytest.raises(ValueError, match="fovy"):
            intrinsics_from_fovy(bad, 64, 48)
    with pytest.raises(ValueError, match="width"):
        intrinsics_from_fovy(1.0, 0, 48)


def test_opengl_to_opencv_axes():
    # identity OpenGL camera at the origin looks down -z with +y up
    vm = opengl_c2w_to_viewmat(torch.eye(4, dtype=torch.float64))
    assert torch.equal(vm, torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64)))
    K = intrinsics_from_fovy(1.0, 64, 48, dtype=torch.float64)
    # a point 2 m in front and a bit up in OpenGL terms: in front (z > 0) and above centre (v < cy)
    uv, z = project(torch.tensor([[0.0, 0.3, -2.0]], dtype=torch.float64), K, vm)
    assert float(z[0]) == pytest.approx(2.0)
    assert float(uv[0, 1]) < 24.0 and float(uv[0, 0]) == pytest.approx(32.0)


def test_opengl_opencv_roundtrip_and_rigid_inverse():
    g = torch.Generator().manual_seed(0)
    T = _random_rigid(g, 5)
    vm = opengl_c2w_to_viewmat(T)
    assert torch.allclose(viewmat_to_opengl_c2w(vm), T, atol=1e-12)
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=torch.float64))
    assert torch.allclose(vm, torch.linalg.inv(T @ flip), atol=1e-12)
    assert torch.allclose(rigid_inverse(T) @ T, torch.eye(4, dtype=torch.float64).expand(5, 4, 4), atol=1e-12)
    # the camera centre of the viewmat is the translation of the camera-to-world
    assert torch.allclose(camera_centers(vm), T[:, :3, 3], atol=1e-12)
    with pytest.raises(ValueError, match="c2w"):
        opengl_c2w_to_viewmat(torch.eye(3))


def test_look_at_centres_target_and_keeps_up():
    eye = torch.tensor([0.7, -0.4, 0.6], dtype=torch.float64)
    target = torch.tensor([0.05, 0.02, 0.0], dtype=torch.float64)
    vm = look_at(eye, target)
    K = intrinsics_from_fovy(1.0, 64, 48, dtype=torch.float64)
    uv, z = project(target[None], K, vm)
    assert torch.allclose(uv[0], torch.tensor([32.0, 24.0], dtype=torch.float64), atol=1e-9)
    assert float(z[0]) == pytest.approx(float((target - eye).norm()))
    # a point above the target (world +z) appears higher in the image (smaller v)
    uv_up, _ = project((target + torch.tensor([0, 0, 0.1], dtype=torch.float64))[None], K, vm)
    assert float(uv_up[0, 1]) < 24.0
    R = vm[:3, :3]
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert float(torch.det(R)) == pytest.approx(1.0)
    assert torch.allclose(camera_centers(vm), eye, atol=1e-12)
    with pytest.raises(ValueError, match="up"):
        look_at(torch.tensor([0.0, 0.0, 1.0]), torch.zeros(3))


def test_backproject_project_roundtrip_batched():
    g = torch.Generator().manual_seed(1)
    V, H, W = 3, 6, 8
    vms = opengl_c2w_to_viewmat(_random_rigid(g, V))
    Ks = torch.stack([intrinsics_from_fovy(0.6 + 0.2 * i, W, H, dtype=torch.float64) for i in range(V)])
    Ks[1, 0, 2] += 1.5  # off-centre principal point, non-square pixels
    Ks[1, 0, 0] *= 1.1
    depth = 0.3 + torch.rand(V, H, W, generator=g, dtype=torch.float64) * 2
    pts = backproject(depth, Ks, vms)
    assert pts.shape == (V, H * W, 3)
    uv, z = project(pts, Ks, vms)
    assert torch.allclose(z, depth.reshape(V, -1), atol=1e-10)
    assert torch.allclose(uv, pixel_centers(H, W, dtype=torch.float64).reshape(1, -1, 2).expand(V, -1, -1), atol=1e-9)
    # one view against the explicit formula x = (u - cx) z / fx, world = R^T (x - t)
    v, r, c = 1, 4, 5
    K, M = Ks[v], vms[v]
    zc = depth[v, r, c]
    cam = torch.stack([(c + 0.5 - K[0, 2]) * zc / K[0, 0], (r + 0.5 - K[1, 2]) * zc / K[1, 1], zc])
    world = M[:3, :3].T @ (cam - M[:3, 3])
    assert torch.allclose(pts[v, r * W + c], world, atol=1e-12)
    # zero depth lands on the camera centre
    pts0 = backproject(torch.zeros(H, W, dtype=torch.float64), Ks[0], vms[0])
    assert torch.allclose(pts0, camera_centers(vms[0]).expand(H * W, 3), atol=1e-12)


def test_shape_errors():
    with pytest.raises(ValueError, match="depth"):
        backproject(torch.zeros(5), torch.eye(3), torch.eye(4))
    with pytest.raises(ValueError, match="K"):
        backproject(torch.zeros(2, 2), torch.eye(4), torch.eye(4))
    with pytest.raises(ValueError, match="points"):
        project(torch.zeros(4, 2), torch.eye(3), torch.eye(4))
    with pytest.raises(ValueError, match="viewmat"):
        project(torch.zeros(4, 3), torch.eye(3), torch.eye(3))


def test_sample_hemisphere_viewmats_ranges_and_seed():
    target = (0.1, -0.05, 0.03)
    kw = dict(radius=(0.6, 0.9), elevation=(math.radians(25), math.radians(70)), target_jitter=0.04)
    vm = sample_hemisphere_viewmats(12, target, generator=torch.Generator().manual_seed(3), **kw)
    again = sample_hemisphere_viewmats(12, target, generator=torch.Generator().manual_seed(3), **kw)
    other = sample_hemisphere_viewmats(12, target, generator=torch.Generator().manual_seed(4), **kw)
    assert torch.equal(vm, again) and not torch.equal(vm, other)
    c = camera_centers(vm.double()) - torch.tensor(target, dtype=torch.float64)
    r = c.norm(dim=-1)
    el = torch.asin(c[:, 2] / r)
    # the camera centres lie on the hemisphere around the target itself; jitter moves only the
    # look-at point, so the optical axis passes within the jitter box's diagonal of the target
    assert bool(((r > 0.6 - 1e-5) & (r < 0.9 + 1e-5)).all())
    assert bool(((el > math.radians(25) - 1e-5) & (el < math.radians(70) + 1e-5)).all())
    axis = vm.double()[:, 2, :3]  # camera z (forward) in world coordinates
    miss = torch.linalg.cross(-c, axis).norm(dim=-1)  # distance from the target to the optical axis
    assert bool((miss < 0.04 * math.sqrt(3) + 1e-5).all()) and bool((miss > 1e-4).any())
    # stratified azimuths: one camera per 30 degree sector
    az = torch.atan2(c[:, 1], c[:, 0]) % (2 * math.pi)
    gaps = torch.diff(torch.sort(az).values, append=torch.sort(az).values[:1] + 2 * math.pi)
    assert float(gaps.max()) < 2 * (2 * math.pi / 12) + 0.2
    # every camera looks at the target (within the jitter)
    K = intrinsics_from_fovy(math.radians(55), 64, 48)
    uv, z = project(torch.tensor([target]).expand(12, 1, 3).contiguous(), K.expand(12, 3, 3), vm)
    assert bool((z > 0.5).all())
    assert bool(((uv[..., 0] - 32).abs() < 8).all() and ((uv[..., 1] - 24).abs() < 8).all())
    with pytest.raises(ValueError, match="elevation"):
        sample_hemisphere_viewmats(2, elevation=(0.0, 2.0))
