"""Newton simulation of a USD tabletop scene: drop, settle, disturb, settle again.

The scene is loaded with ``ModelBuilder.add_usd``; a kinematic, invisible pusher paddle is added
programmatically (it is a tool, not part of the scene). One rendered frame is one simulation
"frame" of ``substeps`` XPBD steps with collision detection, captured once as a Warp graph and
replayed (far faster on CPU, bitwise identical). The pusher is driven from inside the graph by a
small kernel that reads its start pose, velocity and step budget from device arrays.

Frame schedule (see :meth:`TabletopSim.advance_to_frame`): frame 0 is the settled drop; every later
frame first applies one disturbance, alternating a pusher sweep (odd frames) and a re-drop of a
few objects (even frames), then settles. Disturbances draw from an RNG seeded by (seed, frame), so
a run restored from a saved state continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

from splatkit.scenes.generate import CLASS_NAMES

PUSHER_HALF = (0.012, 0.16, 0.035)  # paddle half extents [m]: thin along the push direction
_PARK = (0.0, 0.0, -50.0)  # where the pusher waits, far below the floor [m]


@dataclass
class SimConfig:
    """Simulation settings.

    Attributes:
        fps: simulation frames per second [1/s]; one frame = ``substeps`` solver steps.
        substeps: solver steps per frame (even, so the captured graph returns the state buffers).
        iterations: XPBD iterations per step.
        friction: Coulomb friction coefficient of every shape.
        rolling_friction: rolling friction [m], stops spheres and cylinders rolling forever.
        torsional_friction: torsional (spinning) friction [m].
        angular_damping: XPBD angular velocity damping [1/s].
        rest_speed: largest linear speed [m/s] counted as at rest.
        rest_angular_speed: largest angular speed [rad/s] counted as at rest.
        min_settle_time: settle at least this long after a disturbance [s].
        max_settle_time: give up waiting for rest after this long [s].
        push_speed: pusher speed [m/s].
        redrop_max: at most this many objects are lifted and dropped in a re-drop.
    """

    fps: float = 60.0
    substeps: int = 8
    iterations: int = 8
    friction: float = 0.6
    rolling_friction: float = 0.004
    torsional_friction: float = 0.01
    angular_damping: float = 0.05
    rest_speed: float = 0.01
    rest_angular_speed: float = 0.2
    min_settle_time: float = 0.5
    max_settle_time: float = 4.0
    push_speed: float = 0.4
    redrop_max: int = 2


@dataclass
class Instance:
    """A labelled thing in the scene: the table, the floor, or one rigid object.

    ``id`` is the label written to segmentation maps (the index in :attr:`TabletopSim.instances`).
    """

    id: int
    name: str
    prim_path: str
    cls: str
    class_id: int
    body: int  # Newton body index, -1 for static geometry
    shapes: list[int] = field(default_factory=list)

    def to_json(self) -> dict:
        d = asdict(self)
        d["class"] = d.pop("cls")
        return d


@wp.kernel
def _drive_kinematic(
    counters: wp.array(dtype=wp.int32),  # [step, num_moving_steps]
    motion: wp.array(dtype=wp.vec3),  # [start position, velocity, park position]
    rot: wp.array(dtype=wp.quat),  # [orientation]
    dt: float,
    body: int,
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
):
    step = counters[0]
    if step < counters[1]:
        p = motion[0] + motion[1] * (float(step) * dt)
        body_q[body] = wp.transform(p, rot[0])
        body_qd[body] = wp.spatial_vector(motion[1], wp.vec3(0.0))
    else:
        body_q[body] = wp.transform(motion[2], wp.quat_identity())
        body_qd[body] = wp.spatial_vector(wp.vec3(0.0), wp.vec3(0.0))
    counters[0] = step + 1


def _quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


class TabletopSim:
    """A USD tabletop scene in Newton, stepped with XPBD and the collision pipeline.

    Args:
        usd_path: the ``.usda`` scene (see :mod:`splatkit.scenes.generate` for what it holds).
        device: Warp device, e.g. ``"cpu"`` or ``"cuda:0"``.
        config: simulation settings.
        seed: seed of the disturbance RNG.
        capture: record the frame step loop as a Warp graph and replay it.
    """

    def __init__(
        self,
        usd_path: str | Path,
        device: str = "cpu",
        config: SimConfig | None = None,
        seed: int = 0,
        capture: bool = True,
    ):
        from splatkit._warp import init

        init()  # before Newton's first Warp call: splatkit's quiet init
        import newton
        from pxr import Usd

        self.config = config or SimConfig()
        if self.config.substeps < 2 or self.config.substeps % 2:
            raise ValueError(f"config.substeps: expected an even number >= 2, got {self.config.substeps}")
        self.usd_path = Path(usd_path)
        if not self.usd_path.is_file():
            raise ValueError(f"usd_path: no such file {self.usd_path}")
        self.seed = int(seed)
        self.device = wp.get_device(device)
        cfg = self.config

        builder = newton.ModelBuilder()
        builder.default_shape_cfg.mu = cfg.friction
        builder.default_shape_cfg.mu_rolling = cfg.rolling_friction
        builder.default_shape_cfg.mu_torsional = cfg.torsional_friction
        stage = Usd.Stage.Open(str(self.usd_path))  # parsed once, for Newton and for our custom data
        if not stage.GetDefaultPrim():
            raise ValueError(f"usd_path: {self.usd_path} has no default prim (an empty stage?); expected a "
                             "tabletop scene as splatkit.scenes.generate writes it")
        result = builder.add_usd(stage)
        size = stage.GetDefaultPrim().GetCustomDataByKey("splatkit:tableSize")
        self.table_size = (float(size[0]), float(size[1])) if size is not None else self._table_size_from_builder(builder, result)

        # kinematic pusher: collides, never drawn
        pusher_cfg = newton.ModelBuilder.ShapeConfig(mu=cfg.friction, is_visible=False)
        self.pusher_body = builder.add_body(
            xform=wp.transform(wp.vec3(*_PARK), wp.quat_identity()), is_kinematic=True, label="splatkit_pusher"
        )
        hx, hy, hz = PUSHER_HALF
        builder.add_shape_box(self.pusher_body, hx=hx, hy=hy, hz=hz, cfg=pusher_cfg)

        self.model = builder.finalize(device=self.device)
        self.instances = self._make_instances(stage, result)
        self.object_bodies = np.array([i.body for i in self.instances if i.body >= 0], dtype=np.int64)

        self.solver = newton.solvers.SolverXPBD(self.model, iterations=cfg.iterations, angular_damping=cfg.angular_damping)
        self.pipeline = newton.CollisionPipeline(self.model)
        self.contacts = self.pipeline.contacts()
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        self.dt = 1.0 / (cfg.fps * cfg.substeps)
        self.time = 0.0  # simulated seconds
        self.frames_done = -1  # index of the last frame reached by advance_to_frame

        self._counters = wp.array([0, 0], dtype=wp.int32, device=self.device)
        self._motion = wp.array([_PARK, (0.0, 0.0, 0.0), _PARK], dtype=wp.vec3, device=self.device)
        self._rot = wp.array([wp.quat_identity()], dtype=wp.quat, device=self.device)
        self._graph = None
        initial_q = self.state_0.body_q.numpy().copy()
        self._step_frame()  # first run compiles every kernel the graph will hold
        if capture:
            with wp.ScopedCapture(device=self.device) as cap:
                self._step_frame()
            self._graph = cap.graph
        # back to the authored start, whatever the warm-up and capture ran
        self.restore(-1, initial_q, np.zeros((self.model.body_count, 6), np.float32), 0.0)

    # ---------------------------------------------------------------------------------- setup

    @staticmethod
    def _table_size_from_builder(builder, result) -> tuple[float, float]:
        idx = result["path_shape_map"].get("/World/Table/Top")
        if idx is None:
            raise ValueError("usd_path: scene has neither splatkit:tableSize customData nor /World/Table/Top")
        s = builder.shape_scale[idx]
        return (2.0 * float(s[0]), 2.0 * float(s[1]))

    def _make_instances(self, stage, result) -> list[Instance]:
        """Group shapes into labelled instances: table and floor first, then one per rigid body."""
        path_body = dict(result["path_body_map"])
        shape_body = self.model.shape_body.numpy()
        groups: dict[str, Instance] = {}

        def owner(path: str) -> tuple[str, str]:
            prim = stage.GetPrimAtPath(path)
            while prim and prim.GetPath() != prim.GetPath().absoluteRootPath:
                cls = prim.GetCustomDataByKey("splatkit:class")
                if cls is not None or str(prim.GetPath()) in path_body:
                    return str(prim.GetPath()), str(cls) if cls is not None else "object"
                prim = prim.GetParent()
            return path, "static"

        for path, shape in sorted(result["path_shape_map"].items(), key=lambda kv: kv[1]):
            root, cls = owner(path)
            if root not in groups:
                body = int(path_body.get(root, shape_body[shape]))
                groups[root] = Instance(-1, root.rsplit("/", 1)[-1], root, cls, -1, body)
            groups[root].shapes.append(int(shape))

        def rank(inst: Instance):
            order = {"table": 0, "floor": 1}
            return (order.get(inst.cls, 2), inst.body if inst.body >= 0 else 1 << 30, inst.prim_path)

        out = sorted(groups.values(), key=rank)
        for i, inst in enumerate(out):
            inst.id = i
            inst.class_id = CLASS_NAMES.index(inst.cls) if inst.cls in CLASS_NAMES else -1
        return out

    def shape_to_instance(self) -> np.ndarray:
        """[shape_count] int64 instance id of every Newton shape; -1 for shapes of no instance."""
        lut = np.full(self.model.shape_count, -1, dtype=np.int64)
        for inst in self.instances:
            lut[inst.shapes] = inst.id
        return lut

    def body_to_instance(self) -> np.ndarray:
        """[body_count] int64 instance id of every Newton body; -1 for the pusher."""
        lut = np.full(self.model.body_count, -1, dtype=np.int64)
        for inst in self.instances:
            if inst.body >= 0:
                lut[inst.body] = inst.id
        return lut

    # ---------------------------------------------------------------------------------- stepping

    def _step_frame(self) -> None:
        s0, s1 = self.state_0, self.state_1
        for _ in range(self.config.substeps):
            wp.launch(
                _drive_kinematic,
                dim=1,
                inputs=[self._counters, self._motion, self._rot, self.dt, self.pusher_body],
                outputs=[s0.body_q, s0.body_qd],
                device=self.device,
            )
            s0.clear_forces()
            self.pipeline.collide(s0, self.contacts)
            self.solver.step(s0, s1, self.control, self.contacts, self.dt)
            s0, s1 = s1, s0
        # even substeps: the result is back in state_0

    def step_frames(self, n: int) -> None:
        """Advance ``n`` frames (``n * substeps`` solver steps)."""
        for _ in range(int(n)):
            if self._graph is not None:
                wp.capture_launch(self._graph)
            else:
                self._step_frame()
        self.time += n / self.config.fps

    def body_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of ``(body_q [B, 7] (p, quat xyzw), body_qd [B, 6] (linear, angular))``."""
        return self.state_0.body_q.numpy().copy(), self.state_0.body_qd.numpy().copy()

    def set_body_state(self, body_q: np.ndarray, body_qd: np.ndarray) -> None:
        """Overwrite every body's pose [B, 7] (xyzw quats) and velocity [B, 6] (linear, angular)."""
        q = np.asarray(body_q, dtype=np.float32).reshape(self.model.body_count, 7)
        qd = np.asarray(body_qd, dtype=np.float32).reshape(self.model.body_count, 6)
        for s in (self.state_0, self.state_1):
            s.body_q.assign(q)
            s.body_qd.assign(qd)

    def speeds(self) -> tuple[np.ndarray, np.ndarray]:
        """Linear [m/s] and angular [rad/s] speed of every object body, each [K]."""
        qd = self.state_0.body_qd.numpy()[self.object_bodies]
        return np.linalg.norm(qd[:, :3], axis=1), np.linalg.norm(qd[:, 3:], axis=1)

    def at_rest(self) -> bool:
        lin, ang = self.speeds()
        return bool(lin.max(initial=0.0) < self.config.rest_speed and ang.max(initial=0.0) < self.config.rest_angular_speed)

    def settle(self, min_time: float | None = None, max_time: float | None = None, check_every: int = 6) -> bool:
        """Step until every object is at rest (checked every ``check_every`` frames).

        Returns:
            True if the scene came to rest within ``max_time`` seconds.
        """
        cfg = self.config
        min_f = int(math.ceil((cfg.min_settle_time if min_time is None else min_time) * cfg.fps))
        max_f = int(math.ceil((cfg.max_settle_time if max_time is None else max_time) * cfg.fps))
        self.step_frames(min_f)
        done = min_f
        while not self.at_rest():
            if done >= max_f:
                return False
            self.step_frames(check_every)
            done += check_every
        return True

    # ---------------------------------------------------------------------------------- disturbances

    def drive_pusher(self, start_xy, velocity_xy, yaw: float, steps: int, park_xy=None) -> None:
        """Program the pusher from the next solver step on: on the table at ``start + v t`` [m, m/s],
        turned by ``yaw`` about z, for ``steps`` steps; then at ``park_xy`` (default: parked under the floor)."""
        z = PUSHER_HALF[2] + 0.004
        park = _PARK if park_xy is None else (park_xy[0], park_xy[1], z)
        self._motion.assign(np.array([[start_xy[0], start_xy[1], z], [velocity_xy[0], velocity_xy[1], 0.0], park],
                                     dtype=np.float32))
        self._rot.assign(np.array([[0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)]], dtype=np.float32))  # xyzw
        self._counters.assign(np.array([0, steps], dtype=np.int32))

    def push(self, rng: np.random.Generator) -> None:
        """Sweep the pusher across the table through a random point near the centre."""
        cfg = self.config
        ang = rng.uniform(0.0, 2.0 * math.pi)
        d = np.array([math.cos(ang), math.sin(ang), 0.0])
        through = np.array([*rng.uniform(-0.1, 0.1, size=2), 0.0])
        half = 0.5 * np.asarray(self.table_size)
        # start just outside the objects' area; stop well before the far edge
        start = through - d * (0.45 * float(half.min()) + 0.1)
        travel = 0.9 * float(half.min()) + 0.1
        steps = int(travel / cfg.push_speed / self.dt)
        self.drive_pusher(start[:2], d[:2] * cfg.push_speed, ang, steps)
        frames = int(math.ceil(steps / cfg.substeps))
        self.step_frames(frames)
        self._counters.assign(np.array([0, 0], dtype=np.int32))  # park it

    def redrop(self, rng: np.random.Generator, which: np.ndarray | None = None) -> np.ndarray:
        """Lift some objects (random ones by default) above the table with random poses; zero their speed.

        Returns:
            The instance ids dropped.
        """
        q, qd = self.body_state()
        objs = [i for i in self.instances if i.body >= 0]
        if which is None:
            k = int(rng.integers(1, max(1, min(self.config.redrop_max, len(objs))) + 1))
            which = rng.choice(len(objs), size=k, replace=False)
        half = 0.3 * np.asarray(self.table_size)
        ids = []
        for n, j in enumerate(np.asarray(which).reshape(-1)):
            inst = objs[int(j)]
            xyz = np.array([*rng.uniform(-half, half), 0.3 + 0.12 * n])
            quat = rng.normal(size=4)
            quat /= np.linalg.norm(quat)
            q[inst.body, :3] = xyz
            q[inst.body, 3:] = quat  # xyzw; any unit quaternion
            qd[inst.body] = 0.0
            ids.append(inst.id)
        self.set_body_state(q, qd)
        return np.asarray(ids, dtype=np.int64)

    def off_table(self) -> list[Instance]:
        """Objects whose body origin is off the table top (fell, or pushed over the edge)."""
        q = self.state_0.body_q.numpy()
        half = 0.5 * np.asarray(self.table_size)
        out = []
        for inst in self.instances:
            if inst.body < 0:
                continue
            p = q[inst.body, :3]
            if p[2] < -0.05 or abs(p[0]) > half[0] or abs(p[1]) > half[1]:
                out.append(inst)
        return out

    def frame_rng(self, frame: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, int(frame)])

    def advance_to_frame(self, frame: int) -> dict:
        """Run the schedule from the last frame reached to ``frame`` and return the frame's info.

        Frame 0 settles the initial drop. Frame k > 0 applies one disturbance (odd k: push, even k:
        re-drop) and settles. Objects that end off the table are dropped back onto it.

        Returns:
            ``{"frame", "disturbance", "settled", "time"}``.
        """
        if frame <= self.frames_done:
            raise ValueError(f"frame: expected > {self.frames_done} (frames run forward), got {frame}")
        info: dict = {}
        for k in range(self.frames_done + 1, frame + 1):
            rng = self.frame_rng(k)
            if k == 0:
                kind = "drop"
            elif k % 2 == 1:
                kind = "push"
                self.push(rng)
            else:
                kind = "redrop"
                self.redrop(rng)
            settled = self.settle()
            for _ in range(3):
                fallen = self.off_table()
                if not fallen:
                    break
                objs = [i for i in self.instances if i.body >= 0]
                self.redrop(rng, which=np.array([objs.index(i) for i in fallen]))
                settled = self.settle()
            info = {"frame": k, "disturbance": kind, "settled": bool(settled and not self.off_table()), "time": self.time}
            self.frames_done = k
        return info

    def restore(self, frame: int, body_q: np.ndarray, body_qd: np.ndarray, time: float) -> None:
        """Continue from a saved frame: set the state it was captured in."""
        self.set_body_state(body_q, body_qd)
        self._counters.assign(np.array([0, 0], dtype=np.int32))
        self.frames_done = int(frame)
        self.time = float(time)

    # ---------------------------------------------------------------------------------- queries

    def object_poses(self) -> list[dict]:
        """Pose of every instance: ``{"id", "position" [3], "quat_wxyz" [4]}`` (static ones: identity)."""
        q = self.state_0.body_q.numpy()
        out = []
        for inst in self.instances:
            if inst.body >= 0:
                p, x = q[inst.body, :3], q[inst.body, 3:]
                out.append({"id": inst.id, "position": p.tolist(), "quat_wxyz": [float(x[3]), *x[:3].tolist()]})
            else:
                out.append({"id": inst.id, "position": [0.0, 0.0, 0.0], "quat_wxyz": [1.0, 0.0, 0.0, 0.0]})
        return out

    def max_penetration(self) -> float:
        """Deepest penetration [m] among the current contacts (0 if none), from a fresh collide."""
        self.pipeline.collide(self.state_0, self.contacts)
        n = int(self.contacts.rigid_contact_count.numpy()[0])
        if n == 0:
            return 0.0
        c = self.contacts
        s0 = c.rigid_contact_shape0.numpy()[:n]
        s1 = c.rigid_contact_shape1.numpy()[:n]
        p0 = c.rigid_contact_point0.numpy()[:n]
        p1 = c.rigid_contact_point1.numpy()[:n]
        nrm = c.rigid_contact_normal.numpy()[:n]
        m0 = c.rigid_contact_margin0.numpy()[:n]
        m1 = c.rigid_contact_margin1.numpy()[:n]
        q = self.state_0.body_q.numpy()
        sb = self.model.shape_body.numpy()

        def to_world(points, shapes):
            out = points.astype(np.float64).copy()
            for i, s in enumerate(shapes):
                b = sb[s]
                if b >= 0:
                    x, y, z, w = q[b, 3:]
                    out[i] = _quat_wxyz_to_matrix(np.array([w, x, y, z])) @ points[i] + q[b, :3]
            return out

        sep = np.einsum("ij,ij->i", nrm, to_world(p1, s1) - to_world(p0, s0)) - (m0 + m1)
        return float(max(0.0, -sep.min()))
