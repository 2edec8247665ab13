"""A planar push task simulated with Newton: a kinematic paddle pushes one object into a goal disc.

The scene (written once as USD with :mod:`splatkit.scenes.generate`) is a table, a floor and two
rigid objects, a box and an upright cylinder; each episode uses one of them (the *active* object,
drawn from the seed) and parks the other on the floor far outside the cameras' workspace. The
simulation is :class:`splatkit.scenes.simulate.TabletopSim` (XPBD + collision pipeline, captured
frame graph) and its invisible kinematic pusher paddle, driven through the sim's drive arrays.

Episode (all randomness from ``reset(seed)``):
    - active object class (box or cylinder), its position on the table and its yaw;
    - push direction d (the paddle faces d for the whole episode) and a goal ``obj + d * dist``;
    - the paddle starts behind the object with a random gap and lateral offset.

Action: the planar paddle displacement (dx, dy) [m] of one policy step (clipped to
``TaskConfig.max_step``), executed at constant velocity over ``frames_per_step`` sim frames.
Observation: multi-view RGB-D rendered with :class:`SceneRenderer` at low resolution, fused into
``P_raw`` with :func:`splatkit.data.fuse_views`, plus proprioception (paddle x, y [m], cos/sin yaw).
The goal is shown only visually: table-top pixels within ``marker_radius`` of it are painted
``marker_color`` in every view before fusion (a projected marker; it does not exist in the
simulation). ``Observation.goal`` carries the goal's coordinates for experts and analysis; the
policies of :mod:`splatkit.downstream` do not read it. Success: the active object's centre ends
within ``success_radius`` of the goal. :meth:`PushTask.expert_action` is a scripted expert that
reads the simulator state.

World frame: Z up, metres, table top at z = 0 (see :mod:`splatkit.scenes.generate`).
"""

from __future__ import annotations

import hashlib
import math
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from splatkit.scenes.generate import FLOOR_Z, ObjectSpec, SceneSpec, yaw_quat_wxyz, write_scene_usd
from splatkit.scenes.simulate import PUSHER_HALF, SimConfig, TabletopSim

#: Classes of the active object, in task-class order (task class k is ``TASK_CLASSES[k]``).
TASK_CLASSES: tuple[str, ...] = ("box", "cylinder")
BOX_HALF = (0.03, 0.03, 0.03)  # [m]
CYL_RADIUS, CYL_HALF_HEIGHT = 0.03, 0.03  # [m]
TABLE_SIZE = (0.6, 0.5)  # [m]
_PARKED = {"box": (1.3, 1.3), "cylinder": (-1.3, 1.3)}  # floor positions of the unused object [m]
_BIG = 1 << 30


@dataclass
class TaskConfig:
    """Push task settings.

    Attributes:
        width, height: image size [px] of every view.
        num_views: cameras on a ring around the table (elevation ``cam_elevation``).
        cam_distance: camera distance from the table centre [m]; cam_elevation [deg].
        fovy_deg: vertical field of view [deg].
        voxel_size: P_raw voxel edge [m].
        horizon: policy steps per episode.
        frames_per_step: sim frames (of ``sim.substeps`` solver steps each) per policy step.
        max_step: largest paddle displacement per policy step [m].
        success_radius: goal disc radius [m].
        goal_dist: (min, max) distance from the object's start to the goal [m].
        start_half: half extent of the square the object starts in [m].
        goal_half: (x, y) half extents of the box the goal must lie in [m].
        gap: (min, max) free distance between the paddle face and the object at reset [m].
        lateral: largest lateral offset of the paddle centre at reset [m].
        settle_frames: frames stepped after reset before the first observation.
        marker_radius: radius [m] of the goal marker painted on the table in every view (0: none).
        marker_color: its linear RGB in [0, 1].
        fps, substeps, iterations: simulation settings (see ``SimConfig``).
    """

    width: int = 64
    height: int = 48
    num_views: int = 3
    cam_distance: float = 0.75
    cam_elevation: float = 50.0
    fovy_deg: float = 50.0
    voxel_size: float = 0.015
    horizon: int = 16
    frames_per_step: int = 6
    max_step: float = 0.02
    success_radius: float = 0.03
    goal_dist: tuple[float, float] = (0.08, 0.15)
    start_half: float = 0.1
    goal_half: tuple[float, float] = (0.2, 0.16)
    gap: tuple[float, float] = (0.02, 0.06)
    lateral: float = 0.03
    settle_frames: int = 6
    marker_radius: float = 0.04
    marker_color: tuple[float, float, float] = (0.1, 0.9, 0.2)
    fps: float = 60.0
    substeps: int = 8
    iterations: int = 8


def task_scene_spec() -> SceneSpec:
    """The fixed task scene: table, floor, a red box and a blue cylinder (both parked at first)."""
    objs = [
        ObjectSpec("box", "box", BOX_HALF, (0.8, 0.15, 0.1), 0.25,
                   (*_PARKED["box"], FLOOR_Z + BOX_HALF[2]), (1.0, 0.0, 0.0, 0.0)),
        ObjectSpec("cylinder", "cylinder", (CYL_RADIUS, CYL_HALF_HEIGHT), (0.1, 0.3, 0.85), 0.2,
                   (*_PARKED["cylinder"], FLOOR_Z + CYL_HALF_HEIGHT), (1.0, 0.0, 0.0, 0.0)),
    ]
    return SceneSpec(name="push_task", seed=0, table_size=TABLE_SIZE, table_color=(0.55, 0.45, 0.3),
                     floor_color=(0.35, 0.35, 0.38), objects=objs, camera_eyes=[(0.0, -0.6, 0.6)])


def task_scene_path(directory: str | Path | None = None) -> Path:
    """Write (once) the task scene's ``.usda`` and return its path (default: the temp folder)."""
    spec = task_scene_spec()
    key = hashlib.sha1(repr(asdict(spec)).encode()).hexdigest()[:10]
    path = Path(directory or tempfile.gettempdir()) / f"splatkit_push_task_{key}.usda"
    if not path.is_file():
        write_scene_usd(spec, path)
    return path


def task_viewmats(cfg: TaskConfig) -> torch.Tensor:
    """[V, 4, 4] OpenCV viewmats of the task's camera ring (float32)."""
    from splatkit.cameras import look_at

    el = math.radians(cfg.cam_elevation)
    eyes = []
    for k in range(cfg.num_views):
        az = -0.5 * math.pi + 2.0 * math.pi * k / cfg.num_views
        eyes.append([cfg.cam_distance * math.cos(el) * math.cos(az), cfg.cam_distance * math.cos(el) * math.sin(az),
                     cfg.cam_distance * math.sin(el)])
    eye = torch.tensor(eyes, dtype=torch.float64)
    return look_at(eye, torch.zeros_like(eye)).float()


@dataclass
class Observation:
    """One observation.

    Attributes:
        points: [N, 3] float32 fused world points (P_raw) [m].
        colors: [N, 3] float32 in [0, 1].
        proprio: [4] float32 paddle (x, y) [m], cos(yaw), sin(yaw).
        goal: [2] float32 goal centre (x, y) [m].
    """

    points: torch.Tensor
    colors: torch.Tensor
    proprio: torch.Tensor
    goal: torch.Tensor


class PushTask:
    """The push task (see the module docstring).

    Args:
        config: task settings.
        device: Warp device (``"cpu"``).
        scene_dir: where the scene's ``.usda`` is written (default: the temp folder).
    """

    def __init__(self, config: TaskConfig | None = None, device: str = "cpu", scene_dir: str | Path | None = None):
        from splatkit.scenes.render import SceneRenderer

        self.cfg = cfg = config or TaskConfig()
        if cfg.horizon < 1 or cfg.frames_per_step < 1 or cfg.max_step <= 0:
            raise ValueError(f"config: expected horizon, frames_per_step >= 1 and max_step > 0, got {cfg}")
        sim_cfg = SimConfig(fps=cfg.fps, substeps=cfg.substeps, iterations=cfg.iterations)
        self.sim = TabletopSim(task_scene_path(scene_dir), device=device, config=sim_cfg, seed=0, capture=True)
        self.renderer = SceneRenderer(self.sim.model, cfg.width, cfg.height, fovy=math.radians(cfg.fovy_deg), shadows=False)
        self.viewmats = task_viewmats(cfg)
        self.Ks = torch.from_numpy(self.renderer.K).float().expand(cfg.num_views, 3, 3).contiguous()
        hx, hy = 0.5 * TABLE_SIZE[0] - 0.02, 0.5 * TABLE_SIZE[1] - 0.02
        self.workspace = torch.tensor([[-hx, -hy, -0.005], [hx, hy, 0.25]])
        self.bodies = {inst.cls: inst.body for inst in self.sim.instances if inst.cls in TASK_CLASSES}
        if set(self.bodies) != set(TASK_CLASSES):
            raise RuntimeError(f"task scene: expected bodies of classes {TASK_CLASSES}, found {sorted(self.bodies)}")
        self._q0, _ = self.sim.body_state()
        self.steps_per_frame = cfg.substeps
        self.obj_cls = 0
        self.goal = np.zeros(2)
        self.push_dir = np.array([1.0, 0.0])
        self.pusher_xy = np.zeros(2)
        self.t = 0

    # ------------------------------------------------------------------------------ state

    @property
    def active_body(self) -> int:
        return self.bodies[TASK_CLASSES[self.obj_cls]]

    @property
    def yaw(self) -> float:
        return math.atan2(self.push_dir[1], self.push_dir[0])

    def object_pose(self) -> tuple[np.ndarray, float]:
        """The active object's position [3] [m] and yaw [rad] (about +Z, from its quaternion)."""
        q = self.sim.state_0.body_q.numpy()[self.active_body]
        x, y, z, w = (float(v) for v in q[3:])
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return q[:3].astype(np.float64), yaw

    def object_radius(self) -> float:
        """Extent [m] of the active object along the push direction, from its centre."""
        if TASK_CLASSES[self.obj_cls] == "cylinder":
            return CYL_RADIUS
        _, yaw = self.object_pose()
        rel = self.yaw - yaw
        return abs(BOX_HALF[0] * math.cos(rel)) + abs(BOX_HALF[1] * math.sin(rel))

    def _drive(self, start_xy: np.ndarray, velocity_xy: np.ndarray) -> None:
        """Program the pusher: pose ``start + v * t`` from the next solver step on."""
        self.sim.drive_pusher(start_xy, velocity_xy, self.yaw, _BIG, park_xy=start_xy)

    # ------------------------------------------------------------------------------ episode

    def reset(self, seed: int, obj_class: int | None = None) -> Observation:
        """Start an episode drawn from ``seed`` (same seed, same episode) and return its first observation.

        ``obj_class`` (index into :data:`TASK_CLASSES`) fixes the active object; by default the seed
        draws it.
        """
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
        if obj_class is not None and obj_class not in range(len(TASK_CLASSES)):
            raise ValueError(f"obj_class: expected None or an index in [0, {len(TASK_CLASSES)}), got {obj_class!r}")
        cfg = self.cfg
        rng = np.random.default_rng([int(seed), 8])
        drawn = int(rng.integers(len(TASK_CLASSES)))
        self.obj_cls = drawn if obj_class is None else int(obj_class)
        for _ in range(1000):
            start = rng.uniform(-cfg.start_half, cfg.start_half, size=2)
            ang = rng.uniform(0.0, 2.0 * math.pi)
            d = np.array([math.cos(ang), math.sin(ang)])
            goal = start + d * rng.uniform(*cfg.goal_dist)
            if abs(goal[0]) <= cfg.goal_half[0] and abs(goal[1]) <= cfg.goal_half[1]:
                break
        obj_yaw = rng.uniform(-math.pi, math.pi)
        gap = rng.uniform(*cfg.gap)
        lateral = rng.uniform(-cfg.lateral, cfg.lateral)
        self.goal, self.push_dir = goal, d
        q = self._q0.copy()
        qd = np.zeros((self.sim.model.body_count, 6), np.float32)
        name = TASK_CLASSES[self.obj_cls]
        body = self.bodies[name]
        hz = BOX_HALF[2] if name == "box" else CYL_HALF_HEIGHT
        w, x, y, z = yaw_quat_wxyz(obj_yaw)
        q[body, :3] = (start[0], start[1], hz + 0.0005)
        q[body, 3:] = (x, y, z, w)
        self.sim.set_body_state(q, qd)
        n = np.array([-d[1], d[0]])
        self.pusher_xy = start - d * (self.object_radius() + PUSHER_HALF[0] + gap) + n * lateral
        self._drive(self.pusher_xy, np.zeros(2))
        self.sim.step_frames(cfg.settle_frames)
        self.t = 0
        return self.observe()

    def step(self, action: np.ndarray | torch.Tensor) -> tuple[Observation, bool]:
        """Move the paddle by ``action`` (dx, dy) [m] (norm clipped to ``max_step``) over one policy step.

        Returns:
            ``(observation, done)``; done after ``horizon`` steps.
        """
        a = np.asarray(action.detach().cpu() if isinstance(action, torch.Tensor) else action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.isfinite(a).all():
            raise ValueError(f"action: expected 2 finite numbers (dx, dy) [m], got {np.asarray(action).shape}")
        norm = float(np.linalg.norm(a))
        if norm > self.cfg.max_step:
            a = a * (self.cfg.max_step / norm)
        duration = self.cfg.frames_per_step / self.cfg.fps
        self._drive(self.pusher_xy, a / duration)
        self.sim.step_frames(self.cfg.frames_per_step)
        self.pusher_xy = self.pusher_xy + a
        self.t += 1
        return self.observe(), self.t >= self.cfg.horizon

    def observe(self) -> Observation:
        """Render the views, fuse them into P_raw and read proprioception (see :class:`Observation`)."""
        from splatkit.data import fuse_views

        from splatkit.cameras import backproject

        views = self.renderer.render(self.sim.state_0, self.viewmats)
        rgb = torch.from_numpy(views.rgb).float() / 255.0
        depth = torch.from_numpy(views.depth)
        if self.cfg.marker_radius > 0:
            V, H, W = depth.shape
            world = backproject(depth, self.Ks, self.viewmats).reshape(V, H, W, 3)
            goal = torch.tensor(self.goal, dtype=world.dtype)
            on = (depth > 0) & (world[..., 2].abs() < 0.003) & ((world[..., :2] - goal).norm(dim=-1) < self.cfg.marker_radius)
            rgb[on] = torch.tensor(self.cfg.marker_color, dtype=rgb.dtype)
        cloud = fuse_views(rgb, depth, self.Ks, self.viewmats, workspace=self.workspace, voxel_size=self.cfg.voxel_size)
        proprio = torch.tensor([self.pusher_xy[0], self.pusher_xy[1], self.push_dir[0], self.push_dir[1]], dtype=torch.float32)
        return Observation(cloud.points, cloud.colors, proprio, torch.tensor(self.goal, dtype=torch.float32))

    def object_state(self) -> dict:
        """Ground truth for the probe: ``{"position" [3] m, "yaw" rad, "class" (task class index)}``."""
        p, yaw = self.object_pose()
        return {"position": p, "yaw": yaw, "class": self.obj_cls}

    def goal_distance(self) -> float:
        """Planar distance [m] of the active object's centre from the goal."""
        p, _ = self.object_pose()
        return float(np.linalg.norm(p[:2] - self.goal))

    def success(self) -> bool:
        """The active object's centre lies within ``success_radius`` of the goal, on the table."""
        p, _ = self.object_pose()
        return bool(self.goal_distance() < self.cfg.success_radius and p[2] > 0.0)

    # ------------------------------------------------------------------------------ expert

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action [2] (dx, dy) [m] from the simulator state.

        Along the push direction d the paddle closes the gap to the object and then pushes by the
        remaining object-to-goal distance; across d, once in contact, it slides sideways by the
        object's lateral offset from the goal (friction drags the object along).
        """
        p, _ = self.object_pose()
        d = self.push_dir
        n = np.array([-d[1], d[0]])
        rel = p[:2] - self.pusher_xy
        gap = float(rel @ d) - self.object_radius() - PUSHER_HALF[0]
        remaining = float((self.goal - p[:2]) @ d)
        fwd = max(gap, 0.0) + remaining if remaining > 0.002 else 0.0
        # in contact, friction drags the object sideways with the paddle: steer it onto the goal line
        lat = float((self.goal - p[:2]) @ n) if gap < 0.004 and remaining > 0.002 else 0.0
        a = d * np.clip(fwd, -self.cfg.max_step, self.cfg.max_step) + n * np.clip(lat, -0.01, 0.01)
        norm = float(np.linalg.norm(a))
        return a * (self.cfg.max_step / norm) if norm > self.cfg.max_step else a


def run_episode(task: PushTask, seed: int, policy=None, record: bool = False, obj_class: int | None = None) -> dict:
    """Roll out one episode with ``policy`` (callable ``(obs, task) -> action [2]``; default the expert).

    A policy object with a ``reset()`` method is reset first; ``obj_class`` goes to :meth:`PushTask.reset`.

    Returns:
        ``{"seed", "success", "final_distance" [m], "steps"}``, plus with ``record`` the lists
        ``observations``, ``actions`` [2] (the executed ones, float32) and ``object_states``.
    """
    obs = task.reset(seed, obj_class)
    if policy is not None and hasattr(policy, "reset"):
        policy.reset()
    out: dict = {"seed": int(seed), "observations": [], "actions": [], "object_states": []}
    done = False
    while not done:
        a = task.expert_action() if policy is None else np.asarray(policy(obs, task), dtype=np.float64)
        if record:
            out["observations"].append(obs)
            out["actions"].append(torch.tensor(a, dtype=torch.float32))
            out["object_states"].append(task.object_state())
        obs, done = task.step(a)
    out.update(success=task.success(), final_distance=task.goal_distance(), steps=task.t, obj_class=task.obj_cls)
    if not record:
        for k in ("observations", "actions", "object_states"):
            out.pop(k)
    return out
