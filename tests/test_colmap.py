"""splatkit.colmap: models written with pycolmap's own API from a known synthetic rig read back as
OpenCV cameras, the sparse points and, for distorted models, undistorted pinhole images."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pycolmap = pytest.importorskip("pycolmap")
cv2 = pytest.importorskip("cv2")

from splatkit.cameras import look_at  # noqa: E402
from splatkit.colmap import load_image, read_colmap, undistort  # noqa: E402

W, H = 64, 48
#: model -> (params in COLMAP's order, expected K, expected (k1, k2, p1, p2))
CAMERAS = {
    "SIMPLE_PINHOLE": ([70.0, 31.5, 24.5], [[70, 0, 31.5], [0, 70, 24.5]], [0, 0, 0, 0]),
    "PINHOLE": ([71.0, 73.0, 32.0, 23.0], [[71, 0, 32], [0, 73, 23]], [0, 0, 0, 0]),
    "SIMPLE_RADIAL": ([72.0, 32.5, 24.0, -0.08], [[72, 0, 32.5], [0, 72, 24]], [-0.08, 0, 0, 0]),
    "RADIAL": ([69.0, 31.0, 24.5, -0.1, 0.02], [[69, 0, 31], [0, 69, 24.5]], [-0.1, 0.02, 0, 0]),
    "OPENCV": ([70.0, 74.0, 32.2, 23.8, -0.12, 0.03, 0.001, -0.002],
               [[70, 0, 32.2], [0, 74, 23.8]], [-0.12, 0.03, 0.001, -0.002]),
}


def _rig(n: int) -> torch.Tensor:
    """n OpenCV viewmats on a tilted ring of radius 3 looking at the origin (float64)."""
    a = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
    eye = torch.stack([3 * a.cos(), 3 * a.sin(), 1.0 + 0.3 * (3 * a).sin()], -1)
    return look_at(eye, torch.zeros(n, 3, dtype=torch.float64))


def _write_model(folder, models: list[str], binary: bool, n_points: int = 30, seed: int = 0):
    """One camera per model, two images per camera (names in reverse id order), random points."""
    rec = pycolmap.Reconstruction()
    for cid, m in enumerate(models, start=1):
        cam = pycolmap.Camera.create_from_model_name(cid, m, 1.0, W, H)
        cam.params = CAMERAS[m][0]
        rec.add_camera_with_trivial_rig(cam)
    vms = _rig(2 * len(models))
    names = {}
    for k in range(vms.shape[0]):
        image_id = k + 1
        name = f"img_{vms.shape[0] - k:03d}.png"
        names[image_id] = name
        R = vms[k, :3, :3].numpy()
        pose = pycolmap.Rigid3d(np.concatenate([R, vms[k, :3, 3:].numpy()], 1))
        im = pycolmap.Image(name=name, camera_id=k // 2 + 1, image_id=image_id)
        rec.add_image_with_trivial_frame(im, pose)
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n_points, 3))
    rgb = rng.integers(0, 256, size=(n_points, 3), dtype=np.uint8)
    ids = [rec.add_point3D(xyz[i], pycolmap.Track(), rgb[i]) for i in range(n_points)]
    xyz, rgb = xyz[np.argsort(ids)], rgb[np.argsort(ids)]  # in id order
    folder.mkdir(parents=True, exist_ok=True)
    (rec.write_binary if binary else rec.write_text)(str(folder))
    return rec, vms, names, xyz, rgb


@pytest.mark.parametrize("binary", [True, False])
def test_reads_cameras_poses_and_points(tmp_path, binary):
    models = list(CAMERAS)
    rec, vms, names, xyz, rgb = _write_model(tmp_path / "sparse", models, binary)
    sc = read_colmap(tmp_path / "sparse")
    n = len(names)
    assert len(sc) == n and sc.image_paths is None
    assert sc.names == sorted(names.values())
    for i, name in enumerate(sc.names):
        image_id = next(k for k, v in names.items() if v == name)
        k = image_id - 1
        model = models[k // 2]
        assert int(sc.image_ids[i]) == image_id and int(sc.camera_ids[i]) == k // 2 + 1
        assert sc.models[i] == model
        torch.testing.assert_close(sc.viewmats[i].double(), vms[k], rtol=0, atol=1e-6)
        K = torch.tensor(CAMERAS[model][1] + [[0, 0, 1]], dtype=torch.float32)
        torch.testing.assert_close(sc.Ks[i], K, rtol=0, atol=1e-5)
        torch.testing.assert_close(sc.distortion[i], torch.tensor(CAMERAS[model][2], dtype=torch.float32))
        assert sc.sizes[i].tolist() == [W, H]
    assert sc.point_ids.tolist() == sorted(rec.points3D)
    torch.testing.assert_close(sc.points.double(), torch.from_numpy(xyz), rtol=0, atol=1e-6)
    torch.testing.assert_close(sc.point_colors, torch.from_numpy(rgb / 255.0).float())
    # camera centres and gsplat's scene extent, from the rig
    eye = -(vms[:, :3, :3].transpose(1, 2) @ vms[:, :3, 3:])[..., 0]
    assert sc.scene_scale() == pytest.approx(float((eye - eye.mean(0)).norm(dim=-1).max()), rel=1e-6)


def test_projection_matches_pycolmap(tmp_path):
    """K @ viewmat projects like pycolmap's own camera model (OpenCV axes, pixel centres at +0.5)."""
    rec, _, _, xyz, _ = _write_model(tmp_path / "sparse", ["PINHOLE", "SIMPLE_PINHOLE"], binary=True)
    sc = read_colmap(tmp_path / "sparse")
    for i in range(len(sc)):
        im = rec.images[int(sc.image_ids[i])]
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        cam_pts = np.array([pose * p for p in xyz])
        expect = rec.cameras[int(sc.camera_ids[i])].img_from_cam(cam_pts)
        X = torch.from_numpy(xyz)
        c = X @ sc.viewmats[i, :3, :3].double().T + sc.viewmats[i, :3, 3].double()
        uv = (c @ sc.Ks[i].double().T)
        torch.testing.assert_close(uv[:, :2] / uv[:, 2:], torch.from_numpy(np.asarray(expect)), rtol=0, atol=1e-4)


@pytest.mark.parametrize("model", ["SIMPLE_RADIAL", "RADIAL", "OPENCV"])
def test_undistort_against_pycolmap(model):
    """An image linear in the pixel coordinates, undistorted, equals that linear function at the
    pixel that pycolmap's distortion model sends each new pixel's ray to (bilinear sampling is exact
    on a linear image)."""
    cam = pycolmap.Camera.create_from_model_name(1, model, 1.0, W, H)
    cam.params = CAMERAS[model][0]
    K = np.array(CAMERAS[model][1] + [[0, 0, 1]], dtype=np.float64)
    dist = np.array(CAMERAS[model][2], dtype=np.float64)
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    a, b, c = 0.013, 0.021, 0.1
    img = (a * jj + b * ii + c).astype(np.float32)  # pixel (i, j) has its centre at (j + 0.5, i + 0.5)
    out, Kn = undistort(img, K, dist)
    h, w = out.shape
    assert 0.7 * W < w <= W and 0.7 * H < h <= H  # alpha = 0 crops the border only
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    pix = np.stack([jj + 0.5, ii + 0.5, np.ones_like(jj)], -1).reshape(-1, 3).astype(np.float64)
    rays = pix @ np.linalg.inv(Kn).T
    src = np.asarray(cam.img_from_cam(rays))  # COLMAP pixel coordinates in the distorted image
    assert (src[:, 0] >= 0.5 - 1e-3).all() and (src[:, 0] <= W - 0.5 + 1e-3).all()  # every pixel valid
    assert (src[:, 1] >= 0.5 - 1e-3).all() and (src[:, 1] <= H - 0.5 + 1e-3).all()
    expect = a * (src[:, 0] - 0.5) + b * (src[:, 1] - 0.5) + c
    np.testing.assert_allclose(out.reshape(-1), expect, rtol=0, atol=2e-4)
    # pinhole (zero) distortion changes nothing
    same, K0 = undistort(img, K, np.zeros(4))
    np.testing.assert_allclose(same, img, atol=1e-5)
    np.testing.assert_allclose(K0, K, atol=1e-9)


def test_load_image_and_downscale(tmp_path):
    _, _, names, _, _ = _write_model(tmp_path / "sparse", ["PINHOLE", "OPENCV"], binary=True)
    rng = np.random.default_rng(1)
    (tmp_path / "images").mkdir()
    pixels = {}
    for name in names.values():
        pixels[name] = rng.integers(0, 256, size=(H, W, 3), dtype=np.uint8)
        cv2.imwrite(str(tmp_path / "images" / name), pixels[name][..., ::-1])
    sc = read_colmap(tmp_path / "sparse", tmp_path / "images")
    for i in range(len(sc)):
        img, K = load_image(sc, i)
        raw = pixels[sc.names[i]]
        if sc.models[i] == "PINHOLE":
            assert torch.equal(img, torch.from_numpy(raw).float() / 255.0)
            assert torch.equal(K, sc.Ks[i])
            half, K2 = load_image(sc, i, downscale=2)
            assert half.shape == (H // 2, W // 2, 3)
            torch.testing.assert_close(half, torch.from_numpy(raw.reshape(H // 2, 2, W // 2, 2, 3).mean((1, 3)))
                                       .float() / 255.0, rtol=0, atol=1 / 255)
            torch.testing.assert_close(K2[:2], sc.Ks[i][:2] / 2)
        else:
            ref, Kn = undistort(raw, sc.Ks[i].double().numpy(), sc.distortion[i].double().numpy())
            assert torch.equal(img, torch.from_numpy(ref).float() / 255.0)
            torch.testing.assert_close(K, torch.from_numpy(Kn).float())


def test_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="no such folder"):
        read_colmap(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no COLMAP model"):
        read_colmap(tmp_path / "empty")
    _write_model(tmp_path / "sparse", ["PINHOLE"], binary=True)
    with pytest.raises(ValueError, match="images_dir"):
        read_colmap(tmp_path / "sparse", tmp_path / "no_images")
    sc = read_colmap(tmp_path / "sparse")
    with pytest.raises(ValueError, match="images_dir"):
        load_image(sc, 0)
    # a fisheye camera is refused, naming the model
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV_FISHEYE", 50.0, W, H)
    rec.add_camera_with_trivial_rig(cam)
    rec.add_image_with_trivial_frame(pycolmap.Image(name="a.png", camera_id=1, image_id=1),
                                     pycolmap.Rigid3d())
    (tmp_path / "fish").mkdir()
    rec.write_binary(str(tmp_path / "fish"))
    with pytest.raises(ValueError, match="OPENCV_FISHEYE"):
        read_colmap(tmp_path / "fish")
    with pytest.raises(ValueError, match="distortion"):
        undistort(np.zeros((H, W), np.float32), np.eye(3), np.zeros(5))
