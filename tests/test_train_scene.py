"""The scene-training example: a tiny fit of a bundled scene writes its outputs, lowers the loss and
beats the mean-colour baseline on held-out views, with either densification strategy."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("plyfile")
pytest.importorskip("tensorboard")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "train_scene.py"


def _load():
    spec = importlib.util.spec_from_file_location("train_scene", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("train_scene_data")


TINY = ["--views", "10", "--width", "64", "--height", "48", "--test-every", "5", "--voxel-size", "0.05",
        "--sh-degree-interval", "10", "--refine-start", "10", "--refine-every", "10", "--refine-stop", "40",
        "--eval-every", "25", "--no-progress"]


def test_default_strategy_fit(tmp_path, data_dir):
    ts = _load()
    out = tmp_path / "run"
    m = ts.main([*TINY, "--steps", "50", "--data-dir", str(data_dir), "--out", str(out)])
    # outputs
    saved = json.loads((out / "metrics.json").read_text())
    assert [e["step"] for e in saved["evals"]] == [25, 50]
    assert saved["test_views"] == 2 and saved["train_views"] == 8
    assert (out / "grids" / "step_000025.png").is_file() and (out / "grids" / "step_000050.png").is_file()
    assert any(p.name.startswith("events.out.tfevents") for p in (out / "tb").iterdir())
    from splatkit.ply import load_ply

    splats = load_ply(out / "point_cloud.ply")
    assert splats["means"].shape[0] == m["num_gaussians"] == saved["num_gaussians"]
    assert splats["shN"].shape[1:] == (15, 3)  # SH degree 3
    # the grid has the GT | render columns at the image width and one labelled row per held-out view
    import cv2

    grid = cv2.imread(str(out / "grids" / "step_000050.png"))
    assert grid.shape[1] == 2 * 64 and grid.shape[0] == 14 + 2 * (12 + 48)
    # learning: the loss falls and held-out views beat the mean-colour baseline by a wide margin
    losses = m["losses"]
    assert sum(losses[-10:]) / 10 < 0.75 * sum(losses[:5]) / 5, (losses[:5], losses[-10:])
    assert m["psnr"] > m["baseline_mean_color_psnr"] + 5.0, (m["psnr"], m["baseline_mean_color_psnr"])
    assert 0.0 < m["ssim"] <= 1.0
    # the baseline is the PSNR of painting the training views' mean colour, per held-out view
    from splatkit.scenes.multiview import bundled_views

    data = bundled_views(data_dir, views=10, width=64, height=48, test_every=5, voxel_size=0.05)
    mean = data.images[data.train].reshape(-1, 3).double().mean(0)
    mse = ((data.images[data.test].double() - mean) ** 2).flatten(1).mean(1)
    assert m["baseline_mean_color_psnr"] == pytest.approx(float((10 * torch.log10(1 / mse)).mean()), rel=1e-9)
    assert data.test.tolist() == [0, 5] and data.train.tolist() == [1, 2, 3, 4, 6, 7, 8, 9]


def test_mcmc_strategy_fit(tmp_path, data_dir):
    ts = _load()
    out = tmp_path / "mcmc"
    m = ts.main([*TINY, "--steps", "40", "--strategy", "mcmc", "--cap-max", "6000", "--data-dir", str(data_dir),
                 "--out", str(out)])
    # MCMC keeps the count, growing it by 5% a refinement up to the cap
    assert m["init_gaussians"] < m["num_gaussians"] <= 6000
    # MCMC starts from small, half-opaque Gaussians and fills in slower than the default strategy
    first, last = m["evals"][0]["psnr"], m["evals"][-1]["psnr"]
    assert last > first and last > m["baseline_mean_color_psnr"] + 1.0, (m["baseline_mean_color_psnr"], first, last)
    assert (out / "point_cloud.ply").is_file()


def test_visible_adam_fit(tmp_path, data_dir, monkeypatch):
    """simple_trainer's --visible-adam: SelectiveAdam steps only the Gaussians each view sees, and
    the fit still learns."""
    import splatkit

    masks = []

    class Recording(splatkit.SelectiveAdam):
        def step(self, visibility):
            masks.append(visibility.clone())
            super().step(visibility)

    monkeypatch.setattr(splatkit, "SelectiveAdam", Recording)
    ts = _load()
    m = ts.main([*TINY, "--steps", "30", "--visible-adam", "--data-dir", str(data_dir), "--out", str(tmp_path / "va")])
    assert len(masks) == 30 * 6  # every step, every parameter's optimizer
    assert all(0 < int(v.sum()) < v.numel() for v in masks[::6])  # each view sees some Gaussians, not all
    losses = m["losses"]
    assert sum(losses[-10:]) / 10 < 0.8 * sum(losses[:5]) / 5, (losses[:5], losses[-10:])
    assert m["psnr"] > m["baseline_mean_color_psnr"] + 3.0, (m["psnr"], m["baseline_mean_color_psnr"])


def test_bad_settings(tmp_path, data_dir):
    ts = _load()
    with pytest.raises(ValueError, match="--colmap and --images"):
        ts.train_scene(ts.TrainSceneConfig(colmap=str(tmp_path), out=str(tmp_path / "o")))
    with pytest.raises(ValueError, match="sh_degree"):
        ts.train_scene(ts.TrainSceneConfig(sh_degree=4, out=str(tmp_path / "o")))
    with pytest.raises(SystemExit):
        ts.parse_args(["--strategy", "nope"])
    from splatkit.scenes.multiview import split_views

    with pytest.raises(ValueError, match="test_every"):
        split_views(8, 1)
    tr, te = split_views(9, 8)
    assert te.tolist() == [0, 8] and tr.tolist() == list(range(1, 8))


def test_colmap_capture_fit(tmp_path, data_dir):
    """The --colmap --images path: the tiny bundled views written as a COLMAP model (pycolmap's API)
    and PNGs train as well as the bundled path does."""
    pycolmap = pytest.importorskip("pycolmap")
    import cv2
    import numpy as np

    from splatkit.scenes.multiview import bundled_views

    data = bundled_views(data_dir, views=10, width=64, height=48, test_every=5, voxel_size=0.05)
    rec = pycolmap.Reconstruction()
    K = data.Ks[0].double()
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 1.0, data.width, data.height)
    cam.params = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    rec.add_camera_with_trivial_rig(cam)
    (tmp_path / "images").mkdir()
    for v in range(data.images.shape[0]):
        name = f"v{v:02d}.png"
        vm = data.viewmats[v].double().numpy()
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=v + 1), pycolmap.Rigid3d(vm[:3]))
        rgb = (data.images[v].numpy() * 255 + 0.5).astype(np.uint8)
        cv2.imwrite(str(tmp_path / "images" / name), rgb[..., ::-1])
    for p, c in zip(data.points.double().numpy(), data.colors.numpy()):
        rec.add_point3D(p, pycolmap.Track(), (c * 255 + 0.5).astype(np.uint8))
    (tmp_path / "sparse").mkdir()
    rec.write_binary(str(tmp_path / "sparse"))
    ts = _load()
    out = tmp_path / "colmap_run"
    m = ts.main([*TINY, "--steps", "50", "--colmap", str(tmp_path / "sparse"), "--images", str(tmp_path / "images"),
                 "--out", str(out)])
    assert m["test_views"] == 2 and m["init_gaussians"] == data.points.shape[0]
    assert m["psnr"] > m["baseline_mean_color_psnr"] + 5.0, (m["psnr"], m["baseline_mean_color_psnr"])
    assert (out / "point_cloud.ply").is_file()
