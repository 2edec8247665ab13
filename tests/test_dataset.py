"""The on-disk dataset: layout, torch samples, multi-view consistency, P_raw, crash + resume.

One small generated scene (four objects incl. a trimesh bowl) is built once per module: three
frames of four 64x48 views, in this process (workers=1).
"""

from __future__ import annotations

import json
import math
import shutil
import threading

import numpy as np
import pytest
import torch

from splatkit import data
from splatkit.scenes import dataset
from splatkit.cameras import backproject, project
from splatkit.scenes.generate import sample_scene, write_scene_usd

W, H, V, FRAMES = 64, 48, 4, 3
SPEC = sample_scene(9, name="tiny", num_objects=4, kinds=("box", "cylinder", "bowl", "sphere"))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    import warp as wp

    wp.config.quiet = True
    base = tmp_path_factory.mktemp("dataset")
    usd = write_scene_usd(SPEC, base / "tiny.usda")
    root = dataset.build_dataset(
        base / "ds", scenes=[usd], frames_per_scene=FRAMES, views=V, width=W, height=H, seed=4, workers=1, progress=False
    )
    return dict(root=root, usd=usd, base=base)


def _files(folder):
    return sorted(p.name for p in folder.iterdir())


def test_layout_and_json(built):
    import cv2

    root = built["root"]
    ds_json = json.loads((root / "dataset.json").read_text())
    assert ds_json["scenes"] == ["tiny"] and ds_json["render"]["views"] == V
    scene = json.loads((root / "tiny" / "scene.json").read_text())
    assert [i["class"] for i in scene["instances"]] == ["table", "floor"] + [o.kind for o in SPEC.objects]
    assert [i["id"] for i in scene["instances"]] == list(range(len(SPEC.objects) + 2))
    assert scene["class_names"][scene["instances"][2]["class_id"]] == SPEC.objects[0].kind
    assert data.complete_frames(root / "tiny") == list(range(FRAMES))
    want = sorted([f"{k}_{v:02d}.png" for k in ("rgb", "depth", "seg", "shape", "normal") for v in range(V)] + ["meta.json"])
    for k in range(FRAMES):
        fd = root / "tiny" / f"frame_{k:04d}"
        assert _files(fd) == want
        meta = json.loads((fd / "meta.json").read_text())
        assert meta["frame"] == k and meta["settled"] and len(meta["cameras"]) == V
        assert meta["max_speed"] < 0.01
        assert [p["id"] for p in meta["poses"]] == [i["id"] for i in scene["instances"]]
        depth = cv2.imread(str(fd / "depth_00.png"), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (H, W)
        rgb = cv2.imread(str(fd / "rgb_00.png"), cv2.IMREAD_UNCHANGED)
        assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    # object poses on disk are those of the simulator state saved with them (wxyz vs xyzw)
    meta = json.loads((root / "tiny" / "frame_0002" / "meta.json").read_text())
    q = np.asarray(meta["sim_state"]["body_q"])
    for inst, pose in zip(scene["instances"][2:], meta["poses"][2:]):
        assert np.allclose(pose["position"], q[inst["body"], :3])
        assert np.allclose(pose["quat_wxyz"], [q[inst["body"], 6], *q[inst["body"], 3:6]])


def test_sample_contents(built):
    ds = data.TabletopDataset(built["root"])
    assert len(ds) == FRAMES
    s = ds[1]
    assert s["images"].shape == (V, H, W, 3) and s["images"].dtype == torch.float32
    assert float(s["images"].min()) >= 0 and float(s["images"].max()) <= 1
    assert s["depths"].shape == (V, H, W) and float(s["depths"].min()) >= 0
    assert s["segmentation"].dtype == torch.int64 and int(s["segmentation"].min()) >= -1
    assert s["Ks"].shape == (V, 3, 3) and s["viewmats"].shape == (V, 4, 4)
    assert s["input_views"].tolist() == [0, 1] and s["target_views"].tolist() == [2, 3]
    assert s["points"].dtype == torch.float32 and s["points"].shape[1] == 3 and s["points"].shape[0] > 500
    assert s["colors"].shape == s["points"].shape
    ws = s["workspace"]
    assert bool(((s["points"] >= ws[0] - 1e-6) & (s["points"] <= ws[1] + 1e-6)).all())
    assert s["instance_classes"].tolist()[:2] == [0, 1]
    assert int(s["frame_index"]) == 1 and int(s["scene_index"]) == 0
    # depth 0 exactly where nothing was hit
    assert torch.equal(s["depths"] == 0, s["segmentation"] == -1)
    # choosing views
    ds3 = data.TabletopDataset(built["root"], input_views=[3, 1], voxel_size=None, normals=True)
    s3 = ds3[0]
    assert s3["input_views"].tolist() == [1, 3] and s3["target_views"].tolist() == [0, 2]
    n = s3["normals"][s3["segmentation"] >= 0]
    assert torch.allclose(n.norm(dim=-1), torch.ones(len(n)), atol=1e-5)
    up = s3["normals"][s3["segmentation"] == 0]  # table pixels: mostly the top, facing +z
    assert float((up[:, 2] > 0.99).float().mean()) > 0.8
    with pytest.raises(ValueError, match="input_views"):
        data.TabletopDataset(built["root"], input_views=[7])[0]
    with pytest.raises(ValueError, match="root"):
        data.TabletopDataset(built["base"] / "nowhere")


def test_every_view_sees_the_table(built):
    ds = data.TabletopDataset(built["root"], voxel_size=None)
    for i in range(len(ds)):
        seg = ds[i]["segmentation"]
        for v in range(V):
            assert float((seg[v] == 0).float().mean()) > 0.1, (i, v)


def _bilinear_inverse_depth(depth, seg, normals, uv, label, normal):
    """Depth at continuous pixel coordinates, interpolating 1/z (exact on planes).

    NaN unless the four neighbour pixels all see the point's own surface: its instance ``label``
    on one smooth patch (no depth jump, normals within 15 degrees) facing like the point's
    ``normal`` (within 30 degrees). A depth map only measures a point's depth where its samples
    around the point lie on that surface; at 64x48 a sliver of an object or a crease between two
    faces can fall between pixel centres, and another face of the same object can hide it.
    """
    Hh, Ww = depth.shape
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = torch.floor(x).long(), torch.floor(y).long()
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < Ww) & (y0 + 1 < Hh)
    x0c, y0c = x0.clamp(0, Ww - 2), y0.clamp(0, Hh - 2)
    d = torch.stack([depth[y0c, x0c], depth[y0c, x0c + 1], depth[y0c + 1, x0c], depth[y0c + 1, x0c + 1]], -1)
    ok &= (d > 0).all(-1)
    lab = torch.stack([seg[y0c, x0c], seg[y0c, x0c + 1], seg[y0c + 1, x0c], seg[y0c + 1, x0c + 1]], -1)
    ok &= (lab == label[:, None]).all(-1)
    n = torch.stack([normals[y0c, x0c], normals[y0c, x0c + 1], normals[y0c + 1, x0c], normals[y0c + 1, x0c + 1]], -2)
    mean = torch.nn.functional.normalize(n.sum(-2), dim=-1)
    ok &= ((n * mean[:, None]).sum(-1) > math.cos(math.radians(7.5))).all(-1)
    ok &= (mean * normal).sum(-1) > math.cos(math.radians(30.0))
    ok &= (d.max(-1).values - d.min(-1).values) < 0.02
    fx, fy = x - x0c, y - y0c
    inv = 1.0 / d.clamp_min(1e-6)
    w = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    out = 1.0 / (inv * w).sum(-1)
    return torch.where(ok, out, torch.full_like(out, float("nan")))


def test_multiview_consistency(built):
    """Points back-projected from view i land, in view j, at view j's measured depth (1 cm),
    wherever view j sees the point's surface (see ``_bilinear_inverse_depth``)."""
    ds = data.TabletopDataset(built["root"], voxel_size=None, normals=True)
    for idx in range(len(ds)):
        s = ds[idx]
        for i in range(V):
            pts = backproject(s["depths"][i].double(), s["Ks"][i].double(), s["viewmats"][i].double())
            valid = s["depths"][i].reshape(-1) > 0
            pts, labels = pts[valid], s["segmentation"][i].reshape(-1)[valid]
            normals = s["normals"][i].reshape(-1, 3)[valid].double()
            for j in range(V):
                if i == j:
                    continue
                uv, z = project(pts, s["Ks"][j].double(), s["viewmats"][j].double())
                dj = _bilinear_inverse_depth(s["depths"][j].double(), s["segmentation"][j], s["normals"][j].double(), uv, labels, normals)
                visible = torch.isfinite(dj) & (z > 0)
                assert int(visible.sum()) > 100, (idx, i, j)  # views overlap: the check is not vacuous
                err = (z[visible] - dj[visible]).abs()
                assert float(err.max()) < 0.01, (idx, i, j, float(err.max()))


def test_praw_colours_are_the_source_pixels(built):
    ds = data.TabletopDataset(built["root"], voxel_size=None)
    s = ds[2]
    ws = s["workspace"]
    cloud = data.fuse_views(s["images"], s["depths"], s["Ks"], s["viewmats"], views=[0, 2], workspace=ws)
    v, r, c = cloud.sources.unbind(-1)
    assert set(v.unique().tolist()) == {0, 2}
    assert torch.equal(cloud.colors, s["images"][v, r, c])
    assert bool((s["depths"][v, r, c] > 0).all())
    # each point re-projects to the centre of its own pixel at its own depth
    for view in (0, 2):
        m = v == view
        uv, z = project(cloud.points[m], s["Ks"][view], s["viewmats"][view])
        assert torch.allclose(uv, torch.stack([c[m], r[m]], -1).float() + 0.5, atol=2e-3)
        assert torch.allclose(z, s["depths"][view][r[m], c[m]], atol=1e-5)
    # every valid in-workspace pixel of the chosen views is there once
    full = backproject(s["depths"][[0, 2]], s["Ks"][[0, 2]], s["viewmats"][[0, 2]])
    inside = ((full >= ws[0]) & (full <= ws[1])).all(-1) & (s["depths"][[0, 2]].reshape(2, -1) > 0)
    assert len(cloud.points) == int(inside.sum())

    # voxelised: each voxel's colour is the mean colour of the pixels that fall in it
    vs = 0.01
    vox = data.fuse_views(s["images"], s["depths"], s["Ks"], s["viewmats"], views=[0, 2], workspace=ws, voxel_size=vs)
    keys = torch.floor(cloud.points.double() / vs).long()
    uniq, inv = torch.unique(keys, dim=0, return_inverse=True)
    assert len(vox.points) == len(uniq)
    mean_col = torch.zeros(len(uniq), 3, dtype=torch.float64).index_add_(0, inv, cloud.colors.double())
    mean_col /= torch.bincount(inv).double()[:, None]
    mean_pt = torch.zeros(len(uniq), 3, dtype=torch.float64).index_add_(0, inv, cloud.points.double())
    mean_pt /= torch.bincount(inv).double()[:, None]
    # match voxels by their point means (independent of the order the function returns)
    d = torch.cdist(vox.points.double(), mean_pt)
    nearest = d.argmin(1)
    assert float(d.min(1).values.max()) < 1e-5
    assert torch.allclose(vox.colors.double(), mean_col[nearest], atol=1e-5)
    # the dataset default (5 mm voxels, cropped) is the same computation
    s5 = data.TabletopDataset(built["root"])[2]
    ref = data.fuse_views(s["images"], s["depths"], s["Ks"], s["viewmats"], views=s5["input_views"], workspace=ws, voxel_size=0.005)
    assert torch.equal(s5["points"], ref.points) and torch.equal(s5["colors"], ref.colors)
    with pytest.raises(ValueError, match="views"):
        data.fuse_views(s["images"], s["depths"], s["Ks"], s["viewmats"], views=[9])


def test_segmentation_on_disk_matches_shapes(built):
    scene = json.loads((built["root"] / "tiny" / "scene.json").read_text())
    lut = np.full(scene["shape_count"], -1)
    for inst in scene["instances"]:
        lut[inst["shapes"]] = inst["id"]
    for k in range(FRAMES):
        f = data.read_frame(built["root"] / "tiny" / f"frame_{k:04d}", shapes=True)
        shapes, seg = f["shapes"].numpy(), f["segmentation"].numpy()
        assert np.array_equal(seg, np.where(shapes >= 0, lut[np.clip(shapes, 0, None)], -1))
        assert len(np.unique(seg)) >= 4  # table, floor or sky, and objects


def test_collate(built):
    ds = data.TabletopDataset(built["root"])
    batch = data.collate_samples([ds[0], ds[1]])
    n0, n1 = len(ds[0]["points"]), len(ds[1]["points"])
    assert batch["images"].shape == (2, V, H, W, 3)
    assert batch["points"].shape == (n0 + n1, 3) and batch["offsets"].tolist() == [n0, n0 + n1]
    loader = torch.utils.data.DataLoader(ds, batch_size=3, collate_fn=data.collate_samples)
    assert next(iter(loader))["viewmats"].shape == (3, V, 4, 4)


def test_interrupted_write_resumes_without_corrupt_frames(built, monkeypatch):
    """Crash in the middle of writing frame 2's images; the rerun drops the partial frame, resumes
    from frame 1's saved state and produces the same files as the uninterrupted build."""
    ref = built["root"] / "tiny"
    out = built["base"] / "crash" / "tiny"
    kw = dict(settings=dataset.RenderSettings(views=V, width=W, height=H), seed=4)

    real = dataset._imwrite
    calls = {"n": 0}

    def flaky(path, img):
        if path.parent.name.startswith(".tmp-frame_0002"):
            calls["n"] += 1
            if calls["n"] == 5:
                raise RuntimeError("simulated crash")
        real(path, img)

    monkeypatch.setattr(dataset, "_imwrite", flaky)
    with pytest.raises(RuntimeError, match="simulated crash"):
        dataset.write_scene(built["usd"], out, FRAMES, **kw)
    monkeypatch.setattr(dataset, "_imwrite", real)

    assert data.complete_frames(out) == [0, 1]
    partial = [p for p in out.iterdir() if p.name.startswith(".tmp-")]
    assert len(partial) == 1 and not (partial[0] / "meta.json").exists()
    assert len(data.TabletopDataset(out.parent)) == 2  # readers see only complete frames

    # a crash after the images but before the rename leaves a complete-looking temp folder
    def no_commit(tmp, final):
        raise RuntimeError("crash before rename")

    monkeypatch.setattr(dataset, "_commit", no_commit)
    with pytest.raises(RuntimeError, match="before rename"):
        dataset.write_scene(built["usd"], out, FRAMES, **kw)
    monkeypatch.undo()
    assert data.complete_frames(out) == [0, 1]

    written = dataset.write_scene(built["usd"], out, FRAMES, **kw)
    assert written == [2]
    assert not [p for p in out.iterdir() if p.name.startswith(".tmp-")]
    for k in range(FRAMES):
        a, b = ref / f"frame_{k:04d}", out / f"frame_{k:04d}"
        assert _files(a) == _files(b)
        for name in _files(a):
            if name == "meta.json":
                ma, mb = json.loads((a / name).read_text()), json.loads((b / name).read_text())
                ma.pop("timing_s"), mb.pop("timing_s")
                assert ma == mb, k
            else:
                assert (a / name).read_bytes() == (b / name).read_bytes(), (k, name)
    assert dataset.write_scene(built["usd"], out, FRAMES, **kw) == []  # nothing left to do

    # resuming with other settings is refused
    with pytest.raises(ValueError, match="scene_dir"):
        dataset.write_scene(built["usd"], out, FRAMES + 1, settings=dataset.RenderSettings(views=V, width=32, height=24), seed=4)
    shutil.rmtree(out.parent)


def test_two_writers_of_one_scene_write_it_once(built):
    """Two writers of one scene folder at once (two runs building one dataset): the second waits for
    the first's lock, then finds every frame written; the files are those of a single build."""
    ref = built["root"] / "tiny"
    out = built["base"] / "two_writers" / "tiny"
    kw = dict(settings=dataset.RenderSettings(views=V, width=W, height=H), seed=4)
    start = threading.Barrier(2)
    written, errors = [None, None], []

    def writer(i):
        start.wait()
        try:
            written[i] = dataset.write_scene(built["usd"], out, FRAMES, **kw)
        except Exception as e:  # noqa: BLE001 - reported by the assertion below
            errors.append(e)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert sorted(written, key=len) == [[], list(range(FRAMES))]
    assert data.complete_frames(out) == list(range(FRAMES))
    for k in range(FRAMES):
        a, b = ref / f"frame_{k:04d}", out / f"frame_{k:04d}"
        assert _files(a) == _files(b)
        for name in _files(a):
            if name != "meta.json":
                assert (a / name).read_bytes() == (b / name).read_bytes(), (k, name)
    shutil.rmtree(out.parent)


def test_complete_dataset_starts_no_workers(built, monkeypatch):
    """A rerun over a complete dataset checks each scene's settings in the calling process and
    starts no worker processes (each would import torch, Warp and Newton to find nothing to do);
    other settings are still refused."""
    import multiprocessing

    def no_workers(*a, **k):
        raise AssertionError("a worker pool was started for a complete dataset")

    monkeypatch.setattr(multiprocessing, "get_context", no_workers)
    monkeypatch.setattr(dataset, "write_scene", no_workers)  # (one scene runs in this process)
    before = {p: p.stat().st_mtime_ns for p in built["root"].rglob("*.png")}
    root = dataset.build_dataset(built["base"] / "ds", scenes=[built["usd"]], frames_per_scene=FRAMES, views=V,
                                 width=W, height=H, seed=4, workers=2, progress=False)
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*.png")} == before
    with pytest.raises(ValueError, match="scene_dir"):
        dataset.build_dataset(built["base"] / "ds", scenes=[built["usd"]], frames_per_scene=FRAMES, views=V,
                              width=W, height=H, seed=5, workers=2, progress=False)


def test_build_dataset_argument_errors(tmp_path):
    with pytest.raises(ValueError, match="scenes"):
        dataset.build_dataset(tmp_path, scenes=["no_such_scene"], progress=False)
    with pytest.raises(ValueError, match="frames_per_scene"):
        dataset.build_dataset(tmp_path, frames_per_scene=0, progress=False)
    with pytest.raises(ValueError, match="views"):
        dataset.build_dataset(tmp_path, views=0, progress=False)


# --------------------------------------------------------------------------------------------
# the reader does not trust file contents (issue 18, items 8 and 9)


def _copy_scene(built, tmp_path, frames=(0,)):
    """A dataset root holding a copy of the scene folder with ``frames``, for corrupting."""
    src = built["root"] / "tiny"
    dst = tmp_path / "ds" / "tiny"
    dst.mkdir(parents=True)
    shutil.copy(src / "scene.json", dst / "scene.json")
    for k in frames:
        shutil.copytree(src / f"frame_{k:04d}", dst / f"frame_{k:04d}")
    return dst.parent, dst


def _png_with_size(path, width, height):
    """Rewrite a PNG's IHDR to declare another size (valid CRC; the pixel data stays small)."""
    import struct
    import zlib

    raw = bytearray(path.read_bytes())
    raw[16:24] = struct.pack(">II", width, height)
    raw[29:33] = struct.pack(">I", zlib.crc32(bytes(raw[12:29])))
    path.write_bytes(bytes(raw))


def test_png_headers_are_checked_before_decoding(built, tmp_path, monkeypatch):
    import cv2

    root, scene = _copy_scene(built, tmp_path)
    frame = scene / "frame_0000"
    _png_with_size(frame / "rgb_01.png", 20000, 20000)
    decoded = []
    real = cv2.imread

    def guarded(path, *args):
        assert "rgb_01" not in str(path), "decoded an image whose header declares 20000x20000"
        decoded.append(path)
        return real(path, *args)

    monkeypatch.setattr(cv2, "imread", guarded)
    with pytest.raises(ValueError, match=r"rgb_01\.png: image is 20000x20000, expected 64x48"):
        data.read_frame(frame)
    with pytest.raises(ValueError, match=r"rgb_01\.png: image is 20000x20000"):
        data.TabletopDataset(root)[0]


def test_images_of_another_size_or_bit_depth_are_refused(built, tmp_path):
    import cv2

    root, scene = _copy_scene(built, tmp_path)
    frame = scene / "frame_0000"
    small = cv2.resize(cv2.imread(str(frame / "seg_02.png"), cv2.IMREAD_UNCHANGED), (32, 24),
                       interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(frame / "seg_02.png"), small)
    with pytest.raises(ValueError, match=r"seg_02\.png: image is 32x24, expected 64x48"):
        data.TabletopDataset(root)[0]
    shutil.copy(built["root"] / "tiny" / "frame_0000" / "seg_02.png", frame / "seg_02.png")
    depth8 = (cv2.imread(str(frame / "depth_01.png"), cv2.IMREAD_UNCHANGED) // 256).astype(np.uint8)
    cv2.imwrite(str(frame / "depth_01.png"), depth8)
    with pytest.raises(ValueError, match=r"depth_01\.png: 8-bit PNG, expected 16-bit"):
        data.read_frame(frame)
    # every image resized together: the intrinsics (and scene.json) say 64x48
    for p in frame.glob("*.png"):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(p), cv2.resize(img, (32, 24), interpolation=cv2.INTER_NEAREST))
    (scene / "scene.json").unlink()  # no render size to go by: K's principal point implies 64x48
    with pytest.raises(ValueError, match=r"rgb_00\.png: image is 32x24, expected 64x48"):
        data.read_frame(frame)
    with pytest.raises(ValueError, match=r"meta\.json: cameras\[0\]\.K has its principal point .* implies 64x48 "
                                         r"images, but the frame's images are 32x24"):
        data.read_frame(frame, size=(32, 24))


def test_bad_cameras_in_meta_json_are_named(built, tmp_path):
    root, scene = _copy_scene(built, tmp_path)
    meta_path = scene / "frame_0000" / "meta.json"
    good = json.loads(meta_path.read_text())

    def expect(edit, pattern):
        meta = json.loads(json.dumps(good))
        edit(meta)
        meta_path.write_text(json.dumps(meta))
        with pytest.raises(ValueError, match=pattern):
            data.TabletopDataset(root)[0]

    def set_cam(v, key, value):
        return lambda m: m["cameras"][v].__setitem__(key, value)

    expect(lambda m: m["cameras"][1]["K"][0].__setitem__(0, float("nan")),
           r"meta\.json: cameras\[1\]: K and viewmat must be finite")
    expect(set_cam(2, "K", [[0.0] * 3] * 3), r"meta\.json: cameras\[2\]\.K: expected pinhole intrinsics")
    expect(set_cam(0, "viewmat", [[0.0] * 4] * 4), r"meta\.json: cameras\[0\]\.viewmat: expected a rigid")
    expect(lambda m: m["cameras"][3]["viewmat"][0].__setitem__(0, float("nan")),
           r"meta\.json: cameras\[3\]: K and viewmat must be finite")
    expect(set_cam(1, "K", [[1.0, 0.0]]), r"meta\.json: cameras\[1\]: expected K \[3, 3\]")
    expect(lambda m: m.pop("cameras"), r"meta\.json: expected 'cameras'.*no 'cameras' key")
    expect(lambda m: m.__setitem__("cameras", []), r"meta\.json: expected 'cameras', a non-empty list")
    meta_path.write_text('{"cameras": [')
    with pytest.raises(ValueError, match=r"meta\.json: not valid JSON"):
        data.TabletopDataset(root)[0]


def test_corrupt_scene_json_and_scenes_without_a_table_are_named(built, tmp_path):
    root, scene = _copy_scene(built, tmp_path)
    good = json.loads((scene / "scene.json").read_text())
    (scene / "scene.json").write_text(json.dumps(good)[:-10])
    with pytest.raises(ValueError, match=r"scene\.json: not valid JSON"):
        data.TabletopDataset(root)
    no_table = dict(good, instances=[dict(i, id=i["id"] - 1) for i in good["instances"][1:]])
    (scene / "scene.json").write_text(json.dumps(no_table))
    with pytest.raises(ValueError, match=r"scene 'tiny' must have instance 0 = table and 1 = floor"):
        data.TabletopDataset(root)
    (scene / "scene.json").write_text(json.dumps({k: v for k, v in good.items() if k != "workspace"}))
    with pytest.raises(ValueError, match=r"scene\.json: missing key\(s\) \['workspace'\]"):
        data.TabletopDataset(root)


def test_a_usd_scene_without_a_table_is_refused_by_the_writer(built, tmp_path):
    from pxr import Usd

    stage = Usd.Stage.Open(str(built["usd"]))
    table = [p for p in stage.Traverse() if p.GetCustomDataByKey("splatkit:class") == "table"]
    assert table
    stage.RemovePrim(table[0].GetPath())
    usd = tmp_path / "tableless.usda"
    stage.GetRootLayer().Export(str(usd))
    with pytest.raises(ValueError, match=r"usd_path: scene 'tableless' .* must hold a table and a floor"):
        dataset.write_scene(usd, tmp_path / "out" / "tableless", 1, dataset.RenderSettings(views=1, width=16, height=12))
    assert not (tmp_path / "out" / "tableless" / "scene.json").exists()


def test_an_empty_usd_stage_is_named(tmp_path):
    from splatkit.scenes.simulate import TabletopSim

    (tmp_path / "empty.usda").write_text("#usda 1.0\n")
    with pytest.raises(ValueError, match=r"usd_path: .*empty\.usda has no default prim"):
        TabletopSim(tmp_path / "empty.usda")


def test_an_empty_input_cloud_is_an_error(built, tmp_path):
    import cv2

    root, scene = _copy_scene(built, tmp_path)
    for v in range(V):
        p = scene / "frame_0000" / f"depth_{v:02d}.png"
        cv2.imwrite(str(p), np.zeros((H, W), np.uint16))
    with pytest.raises(ValueError, match=r"frame_0000: P_raw is empty"):
        data.TabletopDataset(root)[0]


def test_a_frame_folder_that_aliases_another_is_refused(built, tmp_path):
    root, scene = _copy_scene(built, tmp_path, frames=(0, 1))
    shutil.copytree(scene / "frame_0001", scene / "frame_00000")
    with pytest.raises(ValueError, match=r"frame_00000: not a frame folder name; frame 0 is frame_0000"):
        data.complete_frames(scene)
    with pytest.raises(ValueError, match=r"frame_00000: not a frame folder name"):
        data.TabletopDataset(root)


def test_scenes_given_as_one_string_is_a_type_error(built, tmp_path):
    with pytest.raises(TypeError, match=r"scenes: expected a sequence .*'tiny'.*\['tiny'\]"):
        data.TabletopDataset(built["root"], scenes="tiny")
    with pytest.raises(TypeError, match=r"scenes: expected a sequence .*'tabletop_b'"):
        dataset.build_dataset(tmp_path, scenes="tabletop_b", progress=False)
    assert len(data.TabletopDataset(built["root"], scenes=["tiny"])) == FRAMES
