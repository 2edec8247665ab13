"""USD scene generation, Newton simulation and SensorCamera rendering, checked against geometry.

One small generated scene (five objects, one of them a trimesh mug) is simulated once per module
through three frames (drop, push, re-drop) and rendered at 64x48 from four views.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from splatkit.cameras import backproject, camera_centers, project, sample_hemisphere_viewmats
from splatkit.scenes import generate
from splatkit.scenes.generate import FLOOR_Z, TABLE_THICKNESS, sample_scene, write_scene_usd

W, H, V = 64, 48, 4
SPEC = sample_scene(5, name="small", num_objects=5, kinds=("box", "sphere", "capsule", "cylinder", "mug"))


def _quat_xyzw_to_matrix(q):
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    import warp as wp

    from splatkit.scenes.render import SceneRenderer
    from splatkit.scenes.simulate import TabletopSim

    wp.config.quiet = True
    path = write_scene_usd(SPEC, tmp_path_factory.mktemp("scene") / "small.usda")
    sim = TabletopSim(path, device="cpu", seed=3)
    renderer = SceneRenderer(sim.model, W, H, shadows=True)
    frames = []
    for k in range(3):
        info = sim.advance_to_frame(k)
        vm = sample_hemisphere_viewmats(V, (0.0, 0.0, 0.03), generator=torch.Generator().manual_seed(k))
        q, qd = sim.body_state()
        frames.append(
            dict(info, body_q=q, body_qd=qd, penetration=sim.max_penetration(), speeds=sim.speeds(), views=renderer.render(sim.state_0, vm))
        )
    return dict(path=path, sim=sim, frames=frames)


# ------------------------------------------------------------------------------------------------
# generator


def test_sample_scene_is_seeded_and_objects_start_apart():
    a, b = sample_scene(7), sample_scene(7)
    assert a == b and sample_scene(8) != a
    assert 4 <= len(a.objects) <= 7
    spec = sample_scene(3, num_objects=6)
    assert len({o.kind for o in spec.objects}) == 6  # each kind before repeats
    for i, o in enumerate(spec.objects):
        r = generate.bounding_radius(o.kind, o.dims)
        assert o.position[2] > 0.0  # above the table top (z = 0)
        assert abs(o.position[0]) < 0.5 * spec.table_size[0] and abs(o.position[1]) < 0.5 * spec.table_size[1]
        for p in spec.objects[i + 1 :]:
            rp = generate.bounding_radius(p.kind, p.dims)
            gap = np.linalg.norm(np.subtract(o.position, p.position)) - r - rp
            assert gap > 0.0, (o.name, p.name)
    with pytest.raises(ValueError, match="kinds"):
        sample_scene(0, kinds=("teapot",))


def test_trimesh_objects_are_sized_and_closed():
    for kind, dims in (("mug", (0.04, 0.09)), ("bowl", (0.07, 0.05)), ("bottle", (0.03, 0.18))):
        m = generate.object_mesh(kind, dims)
        lo, hi = m.bounds
        assert abs(lo[2]) < 1e-9 and abs(hi[2] - dims[1]) < 1e-6  # base on z = 0, height as asked
        assert abs(hi[1] - dims[0]) < 0.01 * dims[0] + 1e-4  # radius (the mug handle sticks out in +x)
        if kind != "mug":  # mug = cup + overlapping handle, deliberately not fused
            assert m.is_watertight and m.volume > 0


def test_usd_has_physics_apis_colors_and_cameras(sim_run):
    from pxr import Usd, UsdGeom, UsdPhysics

    stage = Usd.Stage.Open(str(sim_run["path"]))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    objs = [stage.GetPrimAtPath(f"/World/Objects/{o.name}") for o in SPEC.objects]
    for o, prim in zip(SPEC.objects, objs):
        assert prim.HasAPI(UsdPhysics.RigidBodyAPI) and prim.HasAPI(UsdPhysics.MassAPI)
        assert UsdPhysics.MassAPI(prim).GetMassAttr().Get() == pytest.approx(o.mass)
        assert prim.GetCustomDataByKey("splatkit:class") == o.kind
        geom = stage.GetPrimAtPath(f"{prim.GetPath()}/geom")
        assert UsdGeom.Gprim(geom).GetDisplayColorAttr().Get()[0] == pytest.approx(o.color, abs=1e-6)
        if o.kind in generate.MESH_KINDS:
            col = stage.GetPrimAtPath(f"{prim.GetPath()}/collision")
            assert col.HasAPI(UsdPhysics.CollisionAPI) and col.HasAPI(UsdPhysics.MeshCollisionAPI)
            assert UsdGeom.Imageable(col).ComputePurpose() == UsdGeom.Tokens.guide
        else:
            assert geom.HasAPI(UsdPhysics.CollisionAPI)
    cams = [p for p in stage.Traverse() if p.IsA(UsdGeom.Camera)]
    assert len(cams) == len(SPEC.camera_eyes)


_NUMBER = re.compile(r"[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?")


def _split_numbers(text: str) -> tuple[list[str], np.ndarray]:
    return _NUMBER.split(text), np.array([float(x) for x in _NUMBER.findall(text)])


def test_bundled_scenes_are_small_and_reproducible(tmp_path):
    paths = generate.bundled_scene_paths()
    assert len(paths) >= 2
    fresh = generate.regenerate_bundled(tmp_path)
    for (name, p), q in zip(paths.items(), fresh):
        assert p.is_file() and p.stat().st_size < 1_000_000, name
        # Every number is written rounded (byte-stable across machines); a last-bit libm difference
        # that lands on a rounding boundary moves one number by one unit of the last decimal.
        text_c, num_c = _split_numbers(p.read_text())
        text_f, num_f = _split_numbers(q.read_text())
        assert text_c == text_f, f"{name}: committed file differs from the generator's output"
        assert num_c.shape == num_f.shape, name
        np.testing.assert_allclose(num_f, num_c, rtol=0, atol=1.5 * 10.0 ** -generate.DECIMALS, err_msg=name)


def test_generator_rounds_what_it_writes(tmp_path):
    # a generated scene carries no float digits beyond the documented decimals (points and the
    # camera matrices carry a few more, as written by the generator)
    text = write_scene_usd(SPEC, tmp_path / "s.usda").read_text()
    for line in text.splitlines():
        if "points =" in line or "matrix4d" in line:
            continue
        for x in _NUMBER.findall(line):
            if "." in x and "e" not in x.lower():
                assert len(x.split(".")[1]) <= generate.DECIMALS, line


def test_usd_camera_rig_converts_to_opencv(sim_run):
    from splatkit.scenes.render import usd_camera_viewmats

    vms, Ks, paths = usd_camera_viewmats(sim_run["path"], W, H)
    assert len(paths) == len(SPEC.camera_eyes)
    centres = camera_centers(torch.from_numpy(vms).double()).numpy()
    assert np.allclose(centres, np.asarray(SPEC.camera_eyes), atol=1e-5)
    uv, z = project(torch.tensor([SPEC.camera_target], dtype=torch.float32).expand(len(paths), 1, 3).contiguous(), torch.from_numpy(Ks), torch.from_numpy(vms))
    assert np.allclose(uv.numpy(), [[W / 2, H / 2]], atol=1e-3) and bool((z > 0).all())
    assert np.allclose(Ks[:, 1, 1], H / (2 * math.tan(0.5 * SPEC.camera_fovy)), rtol=1e-5)


# ------------------------------------------------------------------------------------------------
# simulation


def _lowest_z(kind, dims, pos, R) -> float:
    """Lowest world z of an object's collision geometry (closed forms; mesh: its convex hull)."""
    a = R[:, 2]  # local z axis in world
    if kind == "box":
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * dims
        return float((corners @ R.T + pos)[:, 2].min())
    if kind == "sphere":
        return float(pos[2] - dims[0])
    if kind == "capsule":
        return float(pos[2] - dims[1] * abs(a[2]) - dims[0])
    if kind == "cylinder":
        return float(pos[2] - dims[1] * abs(a[2]) - dims[0] * math.sqrt(max(0.0, 1 - a[2] ** 2)))
    import trimesh

    hull = trimesh.convex.convex_hull(generate.object_mesh(kind, dims))
    return float((hull.vertices @ R.T + pos)[:, 2].min())


def test_instances_follow_the_scene(sim_run):
    sim = sim_run["sim"]
    inst = sim.instances
    assert [i.cls for i in inst] == ["table", "floor"] + [o.kind for o in SPEC.objects]
    assert [i.name for i in inst[2:]] == [o.name for o in SPEC.objects]
    assert inst[0].body == inst[1].body == -1
    bodies = [i.body for i in inst[2:]]
    assert len(set(bodies)) == len(bodies) and min(bodies) >= 0 and sim.pusher_body not in bodies
    assert len(inst[0].shapes) == 5  # top + four legs
    mug = next(i for i in inst if i.cls == "mug")
    assert len(mug.shapes) == 2  # visual mesh + hull collider


def test_objects_come_to_rest_on_the_table(sim_run):
    sim = sim_run["sim"]
    half = 0.5 * np.asarray(SPEC.table_size)
    for f in sim_run["frames"]:
        assert f["settled"], f["frame"]
        lin, ang = f["speeds"]
        assert lin.max() < 0.01 and ang.max() < 0.2, (f["frame"], lin, ang)
        assert f["penetration"] < 0.003, f["frame"]  # contact penetration, any pair
        for o, inst in zip(SPEC.objects, sim.instances[2:]):
            q = f["body_q"][inst.body]
            pos, R = q[:3].astype(np.float64), _quat_xyzw_to_matrix(q[3:].astype(np.float64))
            low = _lowest_z(o.kind, o.dims, pos, R)
            assert low > -0.003, (f["frame"], o.name, low)  # not sunk into the table top
            assert abs(pos[0]) < half[0] and abs(pos[1]) < half[1], (f["frame"], o.name)
            if f["frame"] == 0:  # dropped apart: each one lies on the table
                assert low < 0.003, (o.name, low)
    # the disturbances give distinct frames
    for a, b in zip(sim_run["frames"], sim_run["frames"][1:]):
        bodies = sim.object_bodies
        moved = np.linalg.norm(a["body_q"][bodies, :3] - b["body_q"][bodies, :3], axis=1)
        assert moved.max() > 0.01, (a["frame"], b["frame"])
    assert [f["disturbance"] for f in sim_run["frames"]] == ["drop", "push", "redrop"]


def test_captured_step_loop_matches_plain_steps(sim_run):
    from splatkit.scenes.simulate import TabletopSim

    plain = TabletopSim(sim_run["path"], device="cpu", seed=3, capture=False)
    plain.advance_to_frame(0)
    q, _ = plain.body_state()
    assert np.array_equal(q, sim_run["frames"][0]["body_q"])


def test_restore_continues_identically(sim_run):
    from splatkit.scenes.simulate import TabletopSim

    f1 = sim_run["frames"][1]
    sim = TabletopSim(sim_run["path"], device="cpu", seed=3)
    sim.restore(1, f1["body_q"], f1["body_qd"], f1["time"])
    sim.advance_to_frame(2)
    q, _ = sim.body_state()
    assert np.array_equal(q, sim_run["frames"][2]["body_q"])
    with pytest.raises(ValueError, match="frame"):
        sim.advance_to_frame(1)


# ------------------------------------------------------------------------------------------------
# rendering


def _box_sdf(p, c, h):
    q = np.abs(p - c) - h
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def _object_sdf(kind, dims, p):
    if kind == "box":
        return _box_sdf(p, 0, np.asarray(dims))
    if kind == "sphere":
        return np.linalg.norm(p, axis=-1) - dims[0]
    if kind == "capsule":
        z = np.clip(p[:, 2], -dims[1], dims[1])
        return np.linalg.norm(p - np.stack([0 * z, 0 * z, z], -1), axis=-1) - dims[0]
    if kind == "cylinder":
        d = np.stack([np.linalg.norm(p[:, :2], axis=-1) - dims[0], np.abs(p[:, 2]) - dims[1]], -1)
        return np.minimum(d.max(-1), 0) + np.linalg.norm(np.maximum(d, 0), axis=-1)
    raise ValueError(kind)


def _table_sdf(p):
    sx, sy = SPEC.table_size
    d = _box_sdf(p, np.array([0, 0, -0.5 * TABLE_THICKNESS]), np.array([0.5 * sx, 0.5 * sy, 0.5 * TABLE_THICKNESS]))
    leg_h = -FLOOR_Z - TABLE_THICKNESS
    for ux, uy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        c = np.array([ux * (0.5 * sx - 0.05), uy * (0.5 * sy - 0.05), -TABLE_THICKNESS - 0.5 * leg_h])
        d = np.minimum(d, _box_sdf(p, c, np.array([0.025, 0.025, 0.5 * leg_h])))
    return d


def test_segmentation_maps_to_the_right_bodies(sim_run):
    """Pixels labelled with an instance back-project onto that instance's own geometry."""
    from scipy.spatial import ConvexHull

    sim = sim_run["sim"]
    lut = sim.shape_to_instance()
    inst_body = np.array([i.body for i in sim.instances])
    checked = 0
    for f in sim_run["frames"]:
        views = f["views"]
        seg = np.where(views.shape >= 0, lut[np.clip(views.shape, 0, None)], -1)
        # the body segmentation agrees with the instance of the shape
        assert np.array_equal(views.body[seg >= 0], inst_body[seg[seg >= 0]])
        assert np.all(views.body[seg < 0] == -1) and np.all(views.depth[seg < 0] == 0)
        pts = backproject(torch.from_numpy(views.depth).double(), torch.from_numpy(views.Ks).double(), torch.from_numpy(views.viewmats).double()).numpy()
        pts, seg_f = pts.reshape(-1, 3), seg.reshape(-1)
        table = pts[seg_f == 0]
        assert np.abs(_table_sdf(table)).max() < 2e-3
        floor = pts[seg_f == 1]
        if len(floor):
            assert np.abs(floor[:, 2] - FLOOR_Z).max() < 2e-3
        for o, inst in zip(SPEC.objects, sim.instances[2:]):
            p = pts[seg_f == inst.id]
            if not len(p):
                continue
            q = f["body_q"][inst.body].astype(np.float64)
            local = (p - q[:3]) @ _quat_xyzw_to_matrix(q[3:])  # world -> body frame
            if o.kind in generate.MESH_KINDS:
                hull = ConvexHull(np.asarray(generate.object_mesh(o.kind, o.dims).vertices))
                inside = local @ hull.equations[:, :3].T + hull.equations[:, 3]
                assert inside.max() < 2e-3, o.name  # within the object's hull
            else:
                assert np.abs(_object_sdf(o.kind, o.dims, local)).max() < 2e-3, o.name
            checked += 1
    assert checked >= 8


def test_every_view_sees_the_table_and_planar_depth_is_exact(sim_run):
    """Table-top pixels: rendered planar depth equals the closed-form ray / plane z = 0 distance."""
    sx, sy = SPEC.table_size
    lut = sim_run["sim"].shape_to_instance()
    for f in sim_run["frames"]:
        views = f["views"]
        seg = np.where(views.shape >= 0, lut[np.clip(views.shape, 0, None)], -1)
        for v in range(V):
            assert (seg[v] == 0).mean() > 0.1, (f["frame"], v)
            K, M = views.Ks[v].astype(np.float64), views.viewmats[v].astype(np.float64)
            uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
            rays_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1)
            R, t = M[:3, :3], M[:3, 3]
            C = -R.T @ t
            d = rays_cam @ R  # world direction with unit camera z
            z = -C[2] / d[..., 2]  # planar depth of the plane z = 0 along each ray
            hit = C + z[..., None] * d
            top = (seg[v] == 0) & (np.abs(hit[..., 0]) < 0.5 * sx - 0.01) & (np.abs(hit[..., 1]) < 0.5 * sy - 0.01) & (z > 0)
            assert top.sum() > 0.05 * W * H
            err = np.abs(views.depth[v][top] - z[top])
            assert err.max() < 1e-3, (f["frame"], v, err.max())
            assert views.rgb[v][seg[v] >= 0].mean() > 10  # lit, not black


def test_newton_camera_transforms_roundtrip():
    """Newton camera poses of known look-at cameras: position, OpenGL forward (-z) and up (+y)."""
    from splatkit.cameras import look_at
    from splatkit.scenes.render import viewmats_to_newton_transforms

    eyes = torch.tensor([[1.0, 0.5, 0.8], [-0.7, 0.2, 0.4], [0.1, -1.2, 1.5], [0.6, 0.6, 0.3]], dtype=torch.float64)
    target = torch.tensor([0.05, -0.1, 0.02], dtype=torch.float64)
    tf = viewmats_to_newton_transforms(look_at(eyes, target).numpy())
    np.testing.assert_allclose(tf[:, :3], eyes.numpy(), atol=1e-9)
    fwd = (target - eyes) / (target - eyes).norm(dim=1, keepdim=True)
    for i in range(len(eyes)):
        rot = _quat_xyzw_to_matrix(tf[i, 3:])
        np.testing.assert_allclose(rot @ np.array([0.0, 0.0, -1.0]), fwd[i].numpy(), atol=1e-9)
        up = rot @ np.array([0.0, 1.0, 0.0])
        assert up[2] > 0 and abs(up @ fwd[i].numpy()) < 1e-9  # image up is world up, square to the view
    with pytest.raises(ValueError, match="viewmats"):
        viewmats_to_newton_transforms(np.eye(4))


def test_contact_sheet_layout(sim_run):
    from splatkit.scenes.render import contact_sheet

    views = sim_run["frames"][0]["views"]
    seg = views.body.copy()
    sheet = contact_sheet(views.rgb, views.depth, seg)
    assert sheet.shape == (3 * H, V * W, 3) and sheet.dtype == np.uint8
    assert np.array_equal(sheet[:H, :W], views.rgb[0])
    assert np.all(sheet[H : 2 * H][np.concatenate(list(views.depth == 0), axis=1)] == 0)


def test_generated_scenes_are_seeded_and_kept(tmp_path):
    from splatkit.scenes.dataset import generated_scenes

    a = generated_scenes(tmp_path / "a", 2, seed=5)
    b = generated_scenes(tmp_path / "b", 2, seed=5)
    assert [p.name for p in a] == ["gen_0000.usda", "gen_0001.usda"]
    assert [p.read_text() for p in a] == [p.read_text() for p in b]
    assert a[0].read_text() != a[1].read_text()
    assert generated_scenes(tmp_path / "c", 1, seed=6)[0].read_text() != a[0].read_text()
    mtime = a[0].stat().st_mtime_ns
    assert generated_scenes(tmp_path / "a", 2, seed=5) == a and a[0].stat().st_mtime_ns == mtime  # kept
    with pytest.raises(ValueError, match="count"):
        generated_scenes(tmp_path, 0)
