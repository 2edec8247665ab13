"""Seeded procedural tabletop scenes written as USD (usd-core + trimesh).

A scene is a static table (top slab + four legs) on a floor with a handful of rigid objects held
above the table top, ready to drop: boxes, spheres, capsules, cylinders and trimesh-generated
mugs, bowls and bottles. Objects carry ``UsdPhysics`` rigid-body, collision and mass APIs and a
``displayColor``; mesh objects hold a visual mesh plus a convex-hull collider with ``guide``
purpose (drawn by neither usdview nor Newton's camera). A few ``UsdGeom.Camera`` prims on a
hemisphere around the workspace make a fixed camera rig for inspection in usdview.

World frame: Z up, metres, kilograms; the table top surface is the plane z = 0 and its centre is
the origin. The class of the table, the floor and each object lives in its prim's ``customData``
(``splatkit:class``), which the simulator reads back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

#: Object classes in a fixed order; ``CLASS_NAMES.index(name)`` is the class id written to disk.
CLASS_NAMES: tuple[str, ...] = (
    "table",
    "floor",
    "box",
    "sphere",
    "capsule",
    "cylinder",
    "mug",
    "bowl",
    "bottle",
)
OBJECT_KINDS: tuple[str, ...] = CLASS_NAMES[2:]
MESH_KINDS: frozenset[str] = frozenset({"mug", "bowl", "bottle"})

TABLE_THICKNESS = 0.04  # [m]
FLOOR_Z = -0.75  # [m] floor surface height (table top is z = 0)
FLOOR_HALF = 2.0  # [m] floor half extent
_MESH_SECTIONS = 20  # revolution segments: smooth enough at the resolutions rendered, small files
# Decimals kept of every number the generator writes. libm and numpy's trigonometry differ in the
# last float64 bits between machines; rounding makes the written scenes byte-stable across them.
DECIMALS = 6


def _round(v, decimals: int = DECIMALS):
    """``v`` (a float or a nested tuple/list/array of floats) rounded to ``decimals`` places."""
    if isinstance(v, (tuple, list, np.ndarray)):
        return tuple(_round(x, decimals) for x in v)
    return float(round(float(v), decimals)) + 0.0  # + 0.0: no "-0" in the file


@dataclass
class ObjectSpec:
    """One rigid object of a scene.

    Attributes:
        name: prim name under ``/World/Objects``.
        kind: one of :data:`OBJECT_KINDS`.
        dims: kind-specific sizes [m]: box (hx, hy, hz) half extents; sphere (r,); capsule and
            cylinder (r, half_height) along local Z (capsule half height excludes the caps);
            mug/bowl/bottle (radius, height).
        color: linear RGB in [0, 1].
        mass: [kg].
        position: initial world position of the body origin [m].
        orientation: initial orientation, quaternion wxyz.
    """

    name: str
    kind: str
    dims: tuple[float, ...]
    color: tuple[float, float, float]
    mass: float
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]


@dataclass
class SceneSpec:
    """A whole tabletop scene: table size, objects and camera rig.

    Attributes:
        name: scene name (also the default file stem).
        seed: seed it was sampled from.
        table_size: (x, y) extent of the table top [m].
        table_color, floor_color: linear RGB in [0, 1].
        objects: the rigid objects.
        camera_eyes: [R, 3] camera positions of the rig [m]; they look at ``camera_target``.
        camera_target: point the rig looks at [m].
        camera_fovy: vertical field of view of the rig [rad].
    """

    name: str
    seed: int
    table_size: tuple[float, float]
    table_color: tuple[float, float, float]
    floor_color: tuple[float, float, float]
    objects: list[ObjectSpec] = field(default_factory=list)
    camera_eyes: list[tuple[float, float, float]] = field(default_factory=list)
    camera_target: tuple[float, float, float] = (0.0, 0.0, 0.05)
    camera_fovy: float = math.radians(55.0)


# --------------------------------------------------------------------------------------------
# trimesh objects (local frame: Z up, base on z = 0, axis through the origin)


def mug_mesh(radius: float, height: float) -> trimesh.Trimesh:
    """Mug: a revolved cup (wall and bottom ~8% of the radius thick) plus a torus-arc handle.

    The two parts overlap instead of being fused (no boolean backend is needed); that is fine
    for rendering and for the convex-hull collider.
    """
    t = 0.12 * radius
    profile = [(0.0, 0.0), (radius, 0.0), (radius, height), (radius - t, height), (radius - t, t), (0.0, t)]
    cup = trimesh.creation.revolve(np.asarray(profile), sections=_MESH_SECTIONS)
    major = 0.32 * height
    handle = trimesh.creation.torus(major, 0.22 * t + 0.003, major_sections=16, minor_sections=8)
    # torus lies in XY: stand it up in the XZ plane and move it to the +X side of the wall
    handle.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))
    handle.apply_translation([radius + 0.45 * major, 0.0, 0.5 * height])
    return trimesh.util.concatenate([cup, handle])


def bowl_mesh(radius: float, height: float) -> trimesh.Trimesh:
    """Bowl: a thin revolved shell whose wall flares from a narrow foot to the rim."""
    t = max(0.004, 0.06 * radius)
    foot = 0.45 * radius
    n = 6
    outer = [(foot + (radius - foot) * math.sin(0.5 * math.pi * i / n), height * (i / n) ** 1.5) for i in range(n + 1)]
    inner = [(max(r - t, 0.0), max(z, t)) for r, z in reversed(outer)]
    profile = [(0.0, 0.0), *outer, *inner, (0.0, t)]
    # drop consecutive duplicates the clamping above can create
    pts = [profile[0]]
    for p in profile[1:]:
        if abs(p[0] - pts[-1][0]) + abs(p[1] - pts[-1][1]) > 1e-6:
            pts.append(p)
    return trimesh.creation.revolve(np.asarray(pts), sections=_MESH_SECTIONS)


def bottle_mesh(radius: float, height: float) -> trimesh.Trimesh:
    """Bottle: a solid of revolution with a body, a shoulder and a neck."""
    neck = 0.35 * radius
    profile = [
        (0.0, 0.0),
        (radius, 0.0),
        (radius, 0.62 * height),
        (0.8 * radius, 0.72 * height),
        (neck, 0.82 * height),
        (neck, height),
        (0.0, height),
    ]
    return trimesh.creation.revolve(np.asarray(profile), sections=_MESH_SECTIONS)


def object_mesh(kind: str, dims: tuple[float, ...]) -> trimesh.Trimesh:
    """The trimesh of a mesh object kind (``mug``, ``bowl`` or ``bottle``); dims = (radius, height)."""
    if kind == "mug":
        return mug_mesh(*dims)
    if kind == "bowl":
        return bowl_mesh(*dims)
    if kind == "bottle":
        return bottle_mesh(*dims)
    raise ValueError(f"kind: expected one of {sorted(MESH_KINDS)}, got {kind!r}")


def bounding_radius(kind: str, dims: tuple[float, ...]) -> float:
    """Radius [m] of a sphere around the body origin that holds the object (used for spacing)."""
    if kind == "box":
        return float(np.linalg.norm(dims))
    if kind == "sphere":
        return float(dims[0])
    if kind == "capsule":
        return float(dims[0] + dims[1])
    if kind == "cylinder":
        return float(math.hypot(dims[0], dims[1]))
    radius, height = dims
    extra = 0.5 * height if kind == "mug" else 0.0  # handle
    return float(math.hypot(radius + extra, height))


# --------------------------------------------------------------------------------------------
# random scene specification


def _random_quat(rng: np.random.Generator) -> tuple[float, float, float, float]:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return tuple(float(x) for x in q)


def yaw_quat_wxyz(yaw: float) -> tuple[float, float, float, float]:
    """wxyz unit quaternion of a rotation by ``yaw`` [rad] about +z."""
    return (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))


def _random_color(rng: np.random.Generator) -> tuple[float, float, float]:
    # saturated colours, well apart from the grey-brown table, so objects stand out
    h = rng.uniform(0.0, 1.0)
    s = rng.uniform(0.55, 0.95)
    v = rng.uniform(0.55, 0.95)
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return tuple(float(c) ** 2.2 for c in rgb)  # sRGB-ish to linear


def _sample_dims(kind: str, rng: np.random.Generator) -> tuple[float, ...]:
    u = rng.uniform
    if kind == "box":
        return (u(0.02, 0.045), u(0.02, 0.045), u(0.015, 0.035))
    if kind == "sphere":
        return (u(0.025, 0.04),)
    if kind == "capsule":
        return (u(0.015, 0.025), u(0.025, 0.045))
    if kind == "cylinder":
        return (u(0.025, 0.04), u(0.025, 0.05))
    if kind == "mug":
        return (u(0.035, 0.045), u(0.08, 0.1))
    if kind == "bowl":
        return (u(0.06, 0.08), u(0.04, 0.055))
    if kind == "bottle":
        return (u(0.028, 0.036), u(0.16, 0.2))
    raise ValueError(f"kind: expected one of {OBJECT_KINDS}, got {kind!r}")


def _density(kind: str) -> float:
    return {"box": 500.0, "sphere": 400.0, "capsule": 500.0, "cylinder": 500.0}.get(kind, 300.0)


def _approx_volume(kind: str, dims: tuple[float, ...]) -> float:
    if kind == "box":
        return 8.0 * dims[0] * dims[1] * dims[2]
    if kind == "sphere":
        return 4.0 / 3.0 * math.pi * dims[0] ** 3
    if kind == "capsule":
        return math.pi * dims[0] ** 2 * (2.0 * dims[1] + 4.0 / 3.0 * dims[0])
    if kind == "cylinder":
        return math.pi * dims[0] ** 2 * 2.0 * dims[1]
    return float(trimesh.convex.convex_hull(object_mesh(kind, dims)).volume)


def sample_scene(
    seed: int,
    name: str | None = None,
    num_objects: int | tuple[int, int] = (4, 7),
    kinds: tuple[str, ...] | None = None,
    table_size: tuple[float, float] | None = None,
    num_cameras: int = 4,
) -> SceneSpec:
    """Sample a random tabletop scene specification.

    Args:
        seed: RNG seed; the same seed gives the same scene.
        name: scene name (default ``scene_<seed>``).
        num_objects: exact count or an inclusive (min, max) range.
        kinds: object kinds to draw from (default all of :data:`OBJECT_KINDS`). When the count
            allows, each listed kind appears at least once before any repeats.
        table_size: (x, y) table-top extent [m]; default random in [0.7, 0.9] x [0.55, 0.7].
        num_cameras: cameras of the inspection rig on a hemisphere.

    Returns:
        The scene specification; objects start above the table, apart from each other.
    """
    kinds = OBJECT_KINDS if kinds is None else tuple(kinds)
    bad = [k for k in kinds if k not in OBJECT_KINDS]
    if bad or not kinds:
        raise ValueError(f"kinds: expected a non-empty subset of {OBJECT_KINDS}, got {kinds}")
    rng = np.random.default_rng(seed)
    if isinstance(num_objects, int):
        n = num_objects
    else:
        n = int(rng.integers(num_objects[0], num_objects[1] + 1))
    if n < 1:
        raise ValueError(f"num_objects: expected >= 1, got {num_objects}")
    if table_size is None:
        table_size = (float(rng.uniform(0.7, 0.9)), float(rng.uniform(0.55, 0.7)))
    order = list(rng.permutation(len(kinds)))
    chosen = [kinds[order[i % len(kinds)]] if i < len(kinds) else kinds[int(rng.integers(len(kinds)))] for i in range(n)]

    # objects are dropped inside the central 60% of the table, apart from each other
    half = 0.3 * np.asarray(table_size)
    placed: list[tuple[np.ndarray, float]] = []
    objects: list[ObjectSpec] = []
    for i, kind in enumerate(chosen):
        dims = _sample_dims(kind, rng)
        r = bounding_radius(kind, dims)
        xy = None
        for _ in range(200):
            cand = rng.uniform(-half, half)
            if all(np.linalg.norm(cand - p) > r + pr + 0.01 for p, pr in placed):
                xy = cand
                break
        if xy is None:  # crowded: stack higher instead of overlapping
            xy = rng.uniform(-half, half)
        lift = 0.02 + 0.25 * len([1 for p, pr in placed if np.linalg.norm(xy - p) <= r + pr + 0.01])
        placed.append((xy, r))
        if kind in MESH_KINDS:
            tilt = rng.normal(scale=0.15, size=2)  # mostly upright, a little tilted
            qy = yaw_quat_wxyz(float(rng.uniform(0, 2 * math.pi)))
            qt = _axis_angle_quat((tilt[0], tilt[1], 0.0))
            quat = _quat_mul(qt, qy)
            # the mesh origin is the centre of its base: tilting lowers the base rim (and handle)
            reach = dims[0] + (0.5 * dims[1] if kind == "mug" else 0.0)
            z = lift + reach * math.sin(min(float(np.linalg.norm(tilt)), 0.5 * math.pi)) + 0.005
        else:
            quat = _random_quat(rng)
            z = lift + r
        dims = _round(dims)
        objects.append(
            ObjectSpec(
                name=f"obj_{i:02d}_{kind}",
                kind=kind,
                dims=dims,
                color=_round(_random_color(rng)),
                mass=_round(_density(kind) * _approx_volume(kind, dims)),
                position=_round((xy[0], xy[1], z)),
                orientation=_round(quat),
            )
        )

    eyes = []
    for k in range(num_cameras):
        az = 2 * math.pi * (k + rng.uniform(-0.1, 0.1)) / max(num_cameras, 1) + 0.3
        el = math.radians(rng.uniform(35.0, 55.0))
        dist = rng.uniform(0.9, 1.1)
        eyes.append(_round((dist * math.cos(el) * math.cos(az), dist * math.cos(el) * math.sin(az), dist * math.sin(el))))
    wood = rng.uniform(0.85, 1.15)
    return SceneSpec(
        name=name or f"scene_{seed}",
        seed=seed,
        table_size=_round(table_size),
        table_color=_round((0.30 * wood, 0.20 * wood, 0.12 * wood)),
        floor_color=(0.35, 0.35, 0.38),
        objects=objects,
        camera_eyes=eyes,
    )


def _axis_angle_quat(v: tuple[float, float, float]) -> tuple[float, float, float, float]:
    a = math.sqrt(sum(x * x for x in v))
    if a < 1e-12:
        return (1.0, 0.0, 0.0, 0.0)
    s = math.sin(0.5 * a) / a
    return (math.cos(0.5 * a), v[0] * s, v[1] * s, v[2] * s)


def _quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


# --------------------------------------------------------------------------------------------
# USD authoring


def _set_color(gprim, rgb: tuple[float, float, float]) -> None:
    from pxr import Gf

    gprim.CreateDisplayColorAttr([Gf.Vec3f(*rgb)])


def _xform(prim_api, translate=(0.0, 0.0, 0.0), orient_wxyz=None, scale=None) -> None:
    from pxr import Gf

    x = prim_api
    x.AddTranslateOp().Set(Gf.Vec3d(*_round(translate)))
    if orient_wxyz is not None:
        w, i, j, k = _round(orient_wxyz)
        x.AddOrientOp().Set(Gf.Quatf(w, i, j, k))
    if scale is not None:
        x.AddScaleOp().Set(Gf.Vec3f(*_round(scale)))


def _author_extent(gprim) -> None:
    # usdview culls and frames by the authored extent; the schema fallback is the unit shape's
    from pxr import Usd, UsdGeom

    gprim.CreateExtentAttr(UsdGeom.Boundable.ComputeExtentFromPlugins(gprim, Usd.TimeCode.Default()))


def _static_box(stage, path: str, center, half, color) -> None:
    from pxr import UsdGeom, UsdPhysics

    cube = UsdGeom.Cube.Define(stage, path)
    cube.CreateSizeAttr(2.0)  # unit half extent, then scaled
    _author_extent(cube)
    _xform(cube, translate=center, scale=half)
    _set_color(cube, color)
    UsdPhysics.CollisionAPI.Apply(cube.GetPrim())


def _mesh_prim(stage, path: str, mesh: trimesh.Trimesh):
    from pxr import UsdGeom, Vt

    m = UsdGeom.Mesh.Define(stage, path)
    # one more decimal than the spec: vertices come from trigonometry of the (rounded) dims
    verts = np.round(np.asarray(mesh.vertices, dtype=np.float64), DECIMALS + 1) + 0.0
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(verts.astype(np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(mesh.faces), 3, dtype=np.int32)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(mesh.faces, dtype=np.int32).reshape(-1)))
    m.CreateSubdivisionSchemeAttr("none")
    scale = 10.0**DECIMALS  # the extent rounded outwards, so that it still holds every point
    lo, hi = np.floor(verts.min(0) * scale) / scale + 0.0, np.ceil(verts.max(0) * scale) / scale + 0.0
    m.CreateExtentAttr([_round(lo), _round(hi)])
    return m


def write_scene_usd(spec: SceneSpec, path: str | Path) -> Path:
    """Write a scene specification as a ``.usda`` stage (overwrites ``path``).

    Args:
        spec: the scene.
        path: output file; its suffix must be ``.usda``.

    Returns:
        The path written.
    """
    from pxr import Gf, Usd, UsdGeom, UsdPhysics

    path = Path(path)
    if path.suffix != ".usda":
        raise ValueError(f"path: expected a .usda file, got {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    world.GetPrim().SetCustomDataByKey("splatkit:seed", int(spec.seed))
    world.GetPrim().SetCustomDataByKey("splatkit:tableSize", Gf.Vec2d(*spec.table_size))
    scene = UsdPhysics.Scene.Define(stage, "/World/PhysicsScene")
    scene.CreateGravityDirectionAttr(Gf.Vec3f(0.0, 0.0, -1.0))
    scene.CreateGravityMagnitudeAttr(9.81)

    # static table: top slab whose upper surface is z = 0, four legs down to the floor
    sx, sy = spec.table_size
    table = UsdGeom.Xform.Define(stage, "/World/Table")
    table.GetPrim().SetCustomDataByKey("splatkit:class", "table")
    _static_box(stage, "/World/Table/Top", (0.0, 0.0, -0.5 * TABLE_THICKNESS), (0.5 * sx, 0.5 * sy, 0.5 * TABLE_THICKNESS), spec.table_color)
    leg_h = -FLOOR_Z - TABLE_THICKNESS
    for i, (ux, uy) in enumerate([(1, 1), (-1, 1), (-1, -1), (1, -1)]):
        c = (ux * (0.5 * sx - 0.05), uy * (0.5 * sy - 0.05), -TABLE_THICKNESS - 0.5 * leg_h)
        _static_box(stage, f"/World/Table/Leg{i}", c, (0.025, 0.025, 0.5 * leg_h), spec.table_color)
    floor = UsdGeom.Xform.Define(stage, "/World/Floor")
    floor.GetPrim().SetCustomDataByKey("splatkit:class", "floor")
    _static_box(stage, "/World/Floor/Slab", (0.0, 0.0, FLOOR_Z - 0.05), (FLOOR_HALF, FLOOR_HALF, 0.05), spec.floor_color)

    UsdGeom.Scope.Define(stage, "/World/Objects")
    for obj in spec.objects:
        root = f"/World/Objects/{obj.name}"
        body = UsdGeom.Xform.Define(stage, root)
        _xform(body, translate=obj.position, orient_wxyz=obj.orientation)
        prim = body.GetPrim()
        prim.SetCustomDataByKey("splatkit:class", obj.kind)
        UsdPhysics.RigidBodyAPI.Apply(prim)
        UsdPhysics.MassAPI.Apply(prim).CreateMassAttr(obj.mass)
        geom_path = f"{root}/geom"
        if obj.kind == "box":
            g = UsdGeom.Cube.Define(stage, geom_path)
            g.CreateSizeAttr(2.0)
            _xform(g, scale=obj.dims)
        elif obj.kind == "sphere":
            g = UsdGeom.Sphere.Define(stage, geom_path)
            g.CreateRadiusAttr(obj.dims[0])
        elif obj.kind in ("capsule", "cylinder"):
            cls = UsdGeom.Capsule if obj.kind == "capsule" else UsdGeom.Cylinder
            g = cls.Define(stage, geom_path)
            g.CreateRadiusAttr(obj.dims[0])
            g.CreateHeightAttr(2.0 * obj.dims[1])
            g.CreateAxisAttr(UsdGeom.Tokens.z)
        else:
            mesh = object_mesh(obj.kind, obj.dims)
            g = _mesh_prim(stage, geom_path, mesh)
            hull = trimesh.convex.convex_hull(mesh)
            col = _mesh_prim(stage, f"{root}/collision", hull)
            col.CreatePurposeAttr(UsdGeom.Tokens.guide)
            UsdPhysics.CollisionAPI.Apply(col.GetPrim())
            UsdPhysics.MeshCollisionAPI.Apply(col.GetPrim()).CreateApproximationAttr(UsdPhysics.Tokens.convexHull)
        _set_color(g, obj.color)
        if obj.kind not in MESH_KINDS:
            _author_extent(g)
            UsdPhysics.CollisionAPI.Apply(g.GetPrim())

    # inspection rig: USD cameras look along -Z with +Y up, like OpenGL
    UsdGeom.Scope.Define(stage, "/World/Cameras")
    target = Gf.Vec3d(*spec.camera_target)
    for k, eye in enumerate(spec.camera_eyes):
        cam = UsdGeom.Camera.Define(stage, f"/World/Cameras/cam_{k:02d}")
        vertical_aperture = 20.955
        cam.CreateVerticalApertureAttr(vertical_aperture)
        cam.CreateHorizontalApertureAttr(vertical_aperture * 4.0 / 3.0)
        cam.CreateFocalLengthAttr(_round(0.5 * vertical_aperture / math.tan(0.5 * spec.camera_fovy)))
        cam.CreateClippingRangeAttr(Gf.Vec2f(0.01, 100.0))
        look = Gf.Matrix4d().SetLookAt(Gf.Vec3d(*eye), target, Gf.Vec3d(0.0, 0.0, 1.0))  # world-to-camera
        c2w = np.round(np.array(look.GetInverse(), dtype=np.float64), DECIMALS + 3) + 0.0
        cam.AddTransformOp().Set(Gf.Matrix4d(c2w.tolist()))

    text = stage.GetRootLayer().ExportToString()
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def generate_scene(path: str | Path, seed: int, **kwargs) -> Path:
    """Sample a scene with :func:`sample_scene` (``kwargs`` forwarded) and write it to ``path``."""
    spec = sample_scene(seed, name=Path(path).stem, **kwargs)
    return write_scene_usd(spec, path)


#: The bundled scenes: file stem -> (seed, sample_scene keyword arguments).
BUNDLED: dict[str, tuple[int, dict]] = {
    "tabletop_a": (11, {"num_objects": 5, "kinds": ("box", "sphere", "capsule", "cylinder", "mug")}),
    "tabletop_b": (23, {"num_objects": 6, "kinds": ("box", "cylinder", "bowl", "bottle", "sphere", "capsule")}),
    "tabletop_c": (37, {"num_objects": 7}),
}


def bundled_scene_paths() -> dict[str, Path]:
    """Paths of the ``.usda`` scenes shipped in the ``splatkit.scenes`` package, by name."""
    here = Path(__file__).resolve().parent
    return {name: here / f"{name}.usda" for name in BUNDLED}


def regenerate_bundled(out_dir: str | Path | None = None) -> list[Path]:
    """(Re)write the bundled scenes (deterministic); default into this package's folder."""
    out = Path(out_dir) if out_dir is not None else Path(__file__).resolve().parent
    return [generate_scene(out / f"{name}.usda", seed, **kw) for name, (seed, kw) in BUNDLED.items()]


if __name__ == "__main__":
    for p in regenerate_bundled():
        print(p, p.stat().st_size, "bytes")
