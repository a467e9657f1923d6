"""Privileged-state scripted experts for LIBERO tasks.

:class:`LiberoExpert` reads a task's BDDL goal (``env.env.parsed_problem["goal_state"]``) and the
MuJoCo simulator behind a LIBERO ``ControlEnv`` / ``OffScreenRenderEnv`` and drives the Panda
with 7-D ``OSC_POSE`` delta actions (``dx, dy, dz, dax, day, daz, gripper``, each in ``[-1, 1]``;
+1 closes the gripper). No task names are involved: every goal predicate becomes a skill
(pick-and-place for ``in`` / ``on``, drawer and door motions for ``open`` / ``close``, a knob twist
for ``turnon`` / ``turnoff``), ordered by kind, and every skill plans from the simulator's geometry
(collision-geom bounding boxes, rays cast onto collision geoms, joint axes and ranges).

The module imports only the standard library and numpy at the top (``mujoco`` is imported inside
functions), and nothing from ``elasticflow``, so it can be loaded from its file path.

Units: metres, radians, world frame (z up) unless a name says otherwise.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["SUPPORTED_PREDICATES", "LiberoExpert", "expert_supported"]

Vec = npt.NDArray[np.float64]
Action = npt.NDArray[np.float32]
Grip = float | Callable[[], float]  # a gripper command, or a function of the state giving one
Orient = float | Vec  # the yaw (rad) of the downward-pointing gripper, or a 3x3 orientation

#: Goal predicates the planner has skills for (BDDL names, lower case).
SUPPORTED_PREDICATES = frozenset({"in", "on", "open", "close", "turnon", "turnoff"})

# --- controller -------------------------------------------------------------------------------
_POS_GAIN = 20.0  # action units per metre of end-effector position error (1 / 0.05 m)
_ROT_GAIN = 2.0  # action units per radian of orientation error
_OPEN, _CLOSE = -1.0, 1.0  # gripper commands

# --- gripper geometry -------------------------------------------------------------------------
_MAX_GRASP_WIDTH = 0.07  # widest object part the open Panda fingers straddle comfortably
_FINGER_REACH = 0.04  # how far below an object's top the fingertips may go before the hand hits it
_CLOSE_STEPS = 12  # control steps to close the fingers on an object
_CARRY_SPEED = 0.6  # largest translation action while holding an object (it slips when jerked)
_OPEN_STEPS = 8  # control steps to open the fingers and let go
_FULL_OPEN = 0.08  # finger opening (m) of the fully open gripper
_GRASP_SLACK = 0.045  # finger opening beyond the width of the part grasped
#: Probes of the hand (offset along the closing axis beyond half the finger opening, offset across
#: it, lowest free height above the grip site), with about 1 cm to spare: each finger's tip (from
#: 1.5 cm below the grip site), its upper part, then the palm (from 2.5 cm above the grip site,
#: 22 cm along the closing axis by 9 cm across; its offsets are from the grip site).
_FINGER_PROBES = [
    *((r, s, -0.015) for r in (0.0, 0.01, 0.02) for s in (-0.014, 0.0, 0.014)),
    *((0.032, s, 0.01) for s in (-0.014, 0.014)),
]
_PALM_PROBES = [(a, s, 0.025) for a in (-0.11, -0.055, 0.0, 0.055, 0.11) for s in (-0.045, 0.045)]


#: Sample points of a footprint, in units of its half extents: the centre, an inner ring, the rim.
_FOOTPRINT = [
    np.zeros(2),
    *(
        r * np.array([math.cos(a), math.sin(a)])
        for r in (0.5, 1.0)
        for a in np.arange(8) * math.pi / 4
    ),
]


def _rot_z(angle: float) -> Vec:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _down_mat(yaw: float) -> Vec:
    """Gripper orientation pointing down, turned by ``yaw`` about world z (0: fingers along y)."""
    return _rot_z(yaw) @ np.diag([1.0, -1.0, -1.0])


def _facing_mat(approach: Vec, closing: Vec) -> Vec:
    """Gripper orientation whose fingers point along ``approach`` and close along ``closing``."""
    z = approach / float(np.linalg.norm(approach))
    y = closing - (closing @ z) * z
    y /= float(np.linalg.norm(y))
    return np.column_stack([np.cross(y, z), y, z])


def _orientation(yaw: Orient) -> Vec:
    return _down_mat(yaw) if isinstance(yaw, float) else yaw


def _quat_xyzw_to_mat(q: Vec) -> Vec:
    x, y, z, w = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rotation_vector(rot: Vec) -> Vec:
    """Axis-angle vector (axis times angle in rad) of a 3x3 rotation matrix."""
    cos = float(np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(cos)
    axis: Vec = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if angle < 1e-6:
        return 0.5 * axis
    if angle > math.pi - 1e-3:  # near a half turn: take the axis from the symmetric part
        diag = np.sqrt(np.clip((np.diag(rot) + 1.0) / 2.0, 0.0, 1.0))
        k = int(np.argmax(diag))
        half: Vec = (rot[:, k] + np.eye(3)[:, k]) / 2.0
        return angle * half / max(float(np.linalg.norm(half)), 1e-9)
    return angle * axis / (2.0 * math.sin(angle))


def _wrap_half_turn(angle: float) -> float:
    """Wraps an angle into ``[-pi/2, pi/2)``: a parallel gripper is symmetric under a half turn."""
    return (angle + math.pi / 2) % math.pi - math.pi / 2


def _yaw_for_closing_axis(axis: Vec) -> float:
    """Gripper yaw (rad) whose fingers close along the horizontal direction ``axis``."""
    # the fingers of _down_mat(yaw) close along (sin yaw, -cos yaw, 0)
    return _wrap_half_turn(math.atan2(float(axis[0]), -float(axis[1])))


@dataclass(frozen=True)
class _Box:
    """Axis-aligned world box: ``lo`` and ``hi`` corners (3,)."""

    lo: Vec
    hi: Vec

    @property
    def center(self) -> Vec:
        return (self.lo + self.hi) / 2.0


@dataclass(frozen=True)
class _Grasp:
    """Where the end effector closes on an object: position (3,), yaw (rad), finger opening (m)."""

    pos: Vec
    yaw: float
    width: float = _FULL_OPEN


@dataclass(frozen=True)
class _Step:
    """One goal predicate as a skill: ``kind`` is the BDDL predicate name, ``args`` its operands."""

    kind: str
    args: tuple[str, ...]


@dataclass(frozen=True)
class _Joint:
    """A drawer (slide), door or knob (hinge) joint and the libero object that judges it."""

    scene: _Scene
    name: str
    owner: Any  # the libero articulated object: is_open / is_close or turn_on / turn_off
    kind: str  # "slide" or "hinge"
    body: int  # the moving body's id
    lo: float  # joint range (m or rad)
    hi: float

    def qpos(self) -> float:
        return self.scene.joint_qpos(self.name)

    @property
    def is_knob(self) -> bool:
        return hasattr(self.owner, "turn_on")

    def is_done(self, state: bool) -> bool:
        """Whether libero judges the joint open / turned on (``state``) or closed / off."""
        q = self.qpos()
        if self.is_knob:
            return bool(self.owner.turn_on(q) if state else self.owner.turn_off(q))
        return bool(self.owner.is_open(q) if state else self.owner.is_close(q))

    def target(self, state: bool) -> float:
        """A joint value (m or rad) safely inside the open / on (``state``) or the other range."""
        ranges = self.owner.object_properties["articulation"]
        names = (
            ("default_turnon_ranges", "default_turnoff_ranges")
            if self.is_knob
            else ("default_open_ranges", "default_close_ranges")
        )
        want = ranges[names[0] if state else names[1]]
        other = ranges[names[1] if state else names[0]]
        sign = 1.0 if np.mean(want) > np.mean(other) else -1.0
        near = min(want) if sign > 0 else max(want)
        # the middle of a drawer's range, 0.4 rad past the threshold for a door or knob
        depth = (max(want) - min(want)) / 2 if self.kind == "slide" else 0.4
        return float(np.clip(near + sign * depth, self.lo + 0.003, self.hi - 0.003))

    def direction(self, opening: bool) -> Vec:
        """World unit vector (3,) a slide joint's body moves along when opening (or closing)."""
        _, axis = self.scene.joint_axis(self.name)
        sign = 1.0 if self.target(True) > self.target(False) else -1.0
        return axis * sign * (1.0 if opening else -1.0)


class _Rays:
    """Vertical rays onto a fixed set of collision geoms (their boxes computed once)."""

    def __init__(self, scene: _Scene, geoms: npt.NDArray[np.int64], lo: Vec, hi: Vec) -> None:
        self._scene, self._geoms, self._lo, self._hi = scene, geoms, lo, hi

    def down(self, xy: Vec, top: float = 3.0) -> float | None:
        """Height (m) of the highest geom surface below ``top`` at ``xy`` (2,), or None."""
        mj, m, d = self._scene.mj, self._scene.model, self._scene.data
        lo, hi = self._lo, self._hi
        hit = (lo[:, 0] <= xy[0]) & (hi[:, 0] >= xy[0]) & (lo[:, 1] <= xy[1]) & (hi[:, 1] >= xy[1])
        start = np.array([xy[0], xy[1], top], dtype=np.float64)
        down = np.array([0.0, 0.0, -1.0])
        best: float | None = None
        for g in self._geoms[hit & (lo[:, 2] < top)]:
            if m.geom_type[g] == mj.mjtGeom.mjGEOM_MESH:
                dist = mj.mj_rayMesh(m, d, int(g), start, down)
            else:
                dist = mj.mju_rayGeom(
                    d.geom_xpos[g], d.geom_xmat[g], m.geom_size[g], start, down, int(m.geom_type[g])
                )
            if dist >= 0 and (best is None or dist < best):
                best = float(dist)
        return None if best is None else top - best


class _Scene:
    """Read-only geometric queries on the LIBERO simulator (privileged state)."""

    def __init__(self, env: Any) -> None:
        import mujoco

        self.mj = mujoco
        self.problem = env.env
        self.model = self.problem.sim.model._model
        self.data = self.problem.sim.data._data
        m = self.model
        robot_root = m.body_rootid[self._id(mujoco.mjtObj.mjOBJ_BODY, "robot0_base")]
        collide = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
        self._world_geoms = np.flatnonzero(collide & (m.body_rootid[m.geom_bodyid] != robot_root))
        self._geoms: dict[str, npt.NDArray[np.int64]] = {}

    def _id(self, kind: Any, name: str) -> int:
        idx = int(self.mj.mj_name2id(self.model, kind, name))
        if idx < 0:
            raise KeyError(name)
        return idx

    # --- names ---------------------------------------------------------------------------------
    def is_object(self, name: str) -> bool:
        """Whether ``name`` is a BDDL object or fixture (not a region site)."""
        return name in self.problem.objects_dict or name in self.problem.fixtures_dict

    def is_site(self, name: str) -> bool:
        return name in self.problem.object_sites_dict

    def entity(self, name: str) -> Any:
        """The libero object / fixture model or region site object named ``name``."""
        if self.is_object(name):
            return self.problem.get_object(name)
        return self.problem.object_sites_dict[name]

    def names(self) -> list[str]:
        return [*self.problem.objects_dict, *self.problem.fixtures_dict]

    # --- bodies and geoms ----------------------------------------------------------------------
    def body_pos(self, name: str) -> Vec:
        return np.array(self.data.xpos[self.problem.obj_body_id[name]])

    def body_mat(self, name: str) -> Vec:
        return np.array(self.data.xmat[self.problem.obj_body_id[name]]).reshape(3, 3)

    def geoms(self, name: str) -> npt.NDArray[np.int64]:
        """Collision geom ids of an object or fixture (all bodies below its root body)."""
        if name not in self._geoms:
            self._geoms[name] = self.subtree_geoms(self.problem.obj_body_id[name])
        return self._geoms[name]

    def geom_corners(self, geoms: npt.NDArray[np.int64]) -> Vec:
        """World corners (n, 8, 3) of the geoms' local bounding boxes."""
        m, d = self.model, self.data
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        local = m.geom_aabb[geoms, None, :3] + signs[None] * m.geom_aabb[geoms, None, 3:]
        mats = d.geom_xmat[geoms].reshape(-1, 3, 3)
        corners: Vec = np.einsum("gij,gkj->gki", mats, local) + d.geom_xpos[geoms, None, :]
        return corners

    def box(self, name: str) -> _Box:
        """World bounding box of an object's or fixture's collision geoms."""
        corners = self.geom_corners(self.geoms(name)).reshape(-1, 3)
        return _Box(corners.min(axis=0), corners.max(axis=0))

    def geom_boxes(self, geoms: npt.NDArray[np.int64]) -> tuple[Vec, Vec]:
        corners = self.geom_corners(geoms)
        return corners.min(axis=1), corners.max(axis=1)

    def local_box(self, name: str) -> tuple[Vec, Vec]:
        """Bounding box of an object in its own body frame: centre (3,), half extents (3,)."""
        corners = self.geom_corners(self.geoms(name)).reshape(-1, 3)
        local = (corners - self.body_pos(name)) @ self.body_mat(name)
        lo, hi = local.min(axis=0), local.max(axis=0)
        return (lo + hi) / 2.0, (hi - lo) / 2.0

    def robot_base(self) -> Vec:
        return np.array(self.data.xpos[self._id(self.mj.mjtObj.mjOBJ_BODY, "robot0_base")])

    def body_frame(self, body: int) -> tuple[Vec, Vec]:
        """Rotation (3, 3) and position (3,) of body id ``body`` in the world."""
        return np.array(self.data.xmat[body]).reshape(3, 3), np.array(self.data.xpos[body])

    def subtree_geoms(self, body: int) -> npt.NDArray[np.int64]:
        """Collision geoms of body id ``body`` and of every body below it."""
        m = self.model
        inside = np.zeros(m.nbody, dtype=bool)
        for b in range(m.nbody):  # parents come before children in MuJoCo's body order
            inside[b] = b == body or (b > 0 and inside[m.body_parentid[b]])
        return np.intersect1d(self._world_geoms, np.flatnonzero(inside[m.geom_bodyid]))

    def body_geoms(self, body: int) -> npt.NDArray[np.int64]:
        """Collision geoms attached to body id ``body`` itself."""
        on_body: npt.NDArray[np.int64] = self._world_geoms[
            self.model.geom_bodyid[self._world_geoms] == body
        ]
        return on_body

    # --- rays ----------------------------------------------------------------------------------
    def pool(self, exclude: tuple[str, ...] = ()) -> npt.NDArray[np.int64]:
        """Collision geoms of everything but the robot and the objects ``exclude``."""
        pool = self._world_geoms
        for name in exclude:
            pool = np.setdiff1d(pool, self.geoms(name))
        return pool

    def rays(self, geoms: npt.NDArray[np.int64]) -> _Rays:
        """Vertical ray casting onto ``geoms`` in the current state."""
        lo, hi = self.geom_boxes(geoms)
        return _Rays(self, geoms, lo, hi)

    def support_height(self, xy: Vec, exclude: str | None, half: Vec) -> float:
        """Highest surface (m) under a footprint centred at ``xy`` with half extents ``half`` (2,).

        Ignores the robot and the object ``exclude`` (the one being carried).
        """
        rays = self.rays(self.pool(() if exclude is None else (exclude,)))
        heights = [z for offset in _FOOTPRINT if (z := rays.down(xy + half * offset)) is not None]
        return max(heights) if heights else 0.0

    # --- sites and joints ---------------------------------------------------------------------
    def site_pos(self, name: str) -> Vec:
        return np.array(self.data.site_xpos[self._id(self.mj.mjtObj.mjOBJ_SITE, name)])

    def site_mat(self, name: str) -> Vec:
        sid = self._id(self.mj.mjtObj.mjOBJ_SITE, name)
        return np.array(self.data.site_xmat[sid]).reshape(3, 3)

    def region_box(self, site: str) -> _Box:
        """The world box libero's ``in`` test accepts for a region site (its ``in_box``)."""
        pos = self.site_pos(site)
        half = np.abs(self.site_mat(site) @ np.asarray(self.entity(site).size, dtype=float))
        lo = pos - half
        lo[2] -= 0.01
        return _Box(lo, pos + half)

    def on_site_point(self, site: str) -> Vec:
        """A point (3,) libero's ``on`` test accepts above a region site (its ``under``)."""
        size = np.asarray(self.entity(site).size, dtype=float)
        # libero tests mat @ (p - site) against the size, so invert that map
        lift: Vec = self.site_mat(site).T @ np.array([0.0, 0.0, size[2] + 0.03])
        return self.site_pos(site) + lift

    def articulation(self, name: str) -> _Joint:
        """The drawer / door / knob joint behind a region site or an articulated object."""
        mj, m = self.mj, self.model
        if self.is_site(name):
            site = self.entity(name)
            owner = self.problem.get_object(site.parent_name)
            joints = list(site.joints or [])
        else:
            owner = self.problem.get_object(name)
            joints = list(owner.joints)
        kinds = {int(mj.mjtJoint.mjJNT_SLIDE): "slide", int(mj.mjtJoint.mjJNT_HINGE): "hinge"}
        for joint in joints:
            jid = self.joint_id(joint)
            kind = kinds.get(int(m.jnt_type[jid]))
            if kind is not None:
                lo, hi = (float(v) for v in m.jnt_range[jid])
                return _Joint(self, joint, owner, kind, int(m.jnt_bodyid[jid]), lo, hi)
        raise ValueError(f"{name!r} has no drawer, door or knob joint")

    def handle(self, joint: _Joint) -> _Box:
        """A drawer's handle (world box): the geoms wholly in front of its front panel."""
        out = joint.direction(opening=True)
        across = np.abs(np.array([-out[1], out[0], 0.0]))
        geoms = self.body_geoms(joint.body)
        lo, hi = self.geom_boxes(geoms)
        near = np.minimum(lo * out, hi * out).sum(axis=1)
        far = np.maximum(lo * out, hi * out).sum(axis=1)
        width = (hi - lo) @ across
        wide = width > 0.6 * width.max()  # the drawer's front panel, not the handle
        face = float(far[wide].max())
        ahead = near > face - 0.002
        if not ahead.any():
            raise ValueError(f"no handle found on the drawer of {joint.name!r}")
        return _Box(lo[ahead].min(axis=0), hi[ahead].max(axis=0))

    def knob_fin(self, joint: _Joint) -> _Box:
        """The raised fin of a knob (world box): its geoms that reach its top."""
        lo, hi = self.geom_boxes(self.body_geoms(joint.body))
        top = hi[:, 2] > hi[:, 2].max() - 0.01
        return _Box(lo[top].min(axis=0), hi[top].max(axis=0))

    def joint_id(self, name: str) -> int:
        return self._id(self.mj.mjtObj.mjOBJ_JOINT, name)

    def joint_qpos(self, name: str) -> float:
        return float(self.data.qpos[self.model.jnt_qposadr[self.joint_id(name)]])

    def joint_axis(self, name: str) -> tuple[Vec, Vec]:
        """A joint's world anchor point (3,) and unit axis (3,)."""
        jid = self.joint_id(name)
        return np.array(self.data.xanchor[jid]), np.array(self.data.xaxis[jid])


class LiberoExpert:
    """Scripted privileged-state expert for one LIBERO task environment."""

    def __init__(self, env: Any, *, binary_gripper: bool = True) -> None:
        """Plans for ``env``, a libero ``ControlEnv`` / ``OffScreenRenderEnv`` wrapper.

        Reads the goal from ``env.env.parsed_problem["goal_state"]`` and the state from
        ``env.env.sim``. Raises ``ValueError`` naming a goal predicate no skill can achieve.

        ``binary_gripper`` (default): command the gripper only ever -1 (open) or +1 (close),
        as the official datasets do, approaching with the fingers fully open; ``False``: shape
        the opening to the grasp's width with holds (0), as the expert did before 2026-12-25.
        robosuite moves the fingers by the *sign* of the command, so a policy's 0.007 in place
        of the expert's hold 0 is a full closing step, and its fingers close while it
        approaches (docs/libero.md, "The gripper's hold").
        """
        self._env = env
        self._binary_gripper = bool(binary_gripper)
        self._scene = _Scene(env)
        goal = [list(p) for p in env.env.parsed_problem["goal_state"]]
        for predicate in goal:
            _check_predicate(predicate)
        self._goal = goal
        self._obs: dict[str, Any] = {}
        self._phase = "idle"
        self._plan: Iterator[Action] = iter(())
        self._rest: Vec = np.zeros(3)

    # --- public API ----------------------------------------------------------------------------
    def reset(self, obs: dict[str, Any]) -> None:
        """Starts a new episode from ``obs`` (call after ``set_init_state`` / ``reset``)."""
        self._obs = obs
        self._scene = _Scene(self._env)
        self._rest = self._eef()
        self._phase = "start"
        self._plan = self._run(_order_steps(self._goal, self._scene))

    def act(self, obs: dict[str, Any]) -> Action:
        """The next action for observation ``obs``: float32 (7,) in ``[-1, 1]``."""
        self._obs = obs
        action = next(self._plan, None)
        if action is None:
            self._phase = "done"
            action = self._servo(self._rest, 0.0, _OPEN)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    @property
    def phase(self) -> str:
        """The current skill and phase, e.g. ``"pick akita_black_bowl_1: descend"``."""
        return self._phase

    # --- state ---------------------------------------------------------------------------------
    def _eef(self) -> Vec:
        return np.asarray(self._obs["robot0_eef_pos"], dtype=np.float64)

    def _eef_mat(self) -> Vec:
        return _quat_xyzw_to_mat(np.asarray(self._obs["robot0_eef_quat"], dtype=np.float64))

    def _yaw(self) -> float:
        mat = self._eef_mat()
        return math.atan2(float(mat[1, 0]), float(mat[0, 0]))

    def _shaper(self, width: float) -> Callable[[], float]:
        """Gripper command that brings the commanded finger opening to ``width`` (m), then holds.

        Each step of +1 / -1 moves the Panda's commanded opening by about 1 cm. With
        ``binary_gripper`` it opens fully instead (-1 at every step).
        """
        if self._binary_gripper:
            return lambda: _OPEN

        def command() -> float:
            level = float(self._env.env.robots[0].gripper.current_action[-1])  # -1 open, 1 shut
            current = _FULL_OPEN * (1.0 - level) / 2.0
            if current > width + 0.006:
                return _CLOSE
            if current < width - 0.006:
                return _OPEN
            return 0.0

        return command

    def _finger_gap(self) -> float:
        q = np.asarray(self._obs["robot0_gripper_qpos"], dtype=np.float64)
        return float(q[0] - q[1])

    # --- control primitives --------------------------------------------------------------------
    def _servo(self, target: Vec, yaw: Orient, grip: Grip, speed: float = 1.0) -> Action:
        """P-control towards ``target`` (3,) and orientation ``yaw`` (see :data:`Orient`).

        ``grip`` is the gripper command (+1 closes, -1 opens, 0 holds) or a function giving it.
        """
        if callable(grip):
            grip = grip()
        move = _POS_GAIN * (target - self._eef())
        peak = float(np.max(np.abs(move)))
        if peak > speed:
            move *= speed / peak
        turn = _ROT_GAIN * _rotation_vector(_orientation(yaw) @ self._eef_mat().T)
        return np.concatenate([move, np.clip(turn, -1.0, 1.0), [grip]]).astype(np.float32)

    def _move(
        self,
        target: Vec,
        yaw: Orient,
        grip: Grip,
        *,
        tol: float = 0.01,
        speed: float = 1.0,
        max_steps: int = 80,
    ) -> Iterator[Action]:
        """Servos until the end effector is within ``tol`` (m) of ``target`` and at ``yaw``.

        Gives up after ``max_steps`` control steps, or once it has stalled (blocked by contact).
        """
        trail: list[Vec] = []
        for _ in range(max_steps):
            here = self._eef()
            turn = float(np.linalg.norm(_rotation_vector(_orientation(yaw) @ self._eef_mat().T)))
            if float(np.linalg.norm(target - here)) < tol and turn < 0.08:
                return
            trail = [*trail, here] if turn < 0.15 else []  # stalled only once it has turned
            if len(trail) > 6 and float(np.linalg.norm(trail[-1] - trail[-7])) < 0.002:
                return
            yield self._servo(target, yaw, grip, speed)

    def _hold(self, target: Vec, yaw: Orient, grip: Grip, steps: int) -> Iterator[Action]:
        for _ in range(steps):
            yield self._servo(target, yaw, grip)

    def _travel(
        self, target: Vec, yaw: Orient, grip: Grip, carried: str | None = None
    ) -> Iterator[Action]:
        """Moves to ``target`` (3,) over the obstacles between here and there: up, across, down."""
        hang = 0.0
        if carried is not None:
            yield from self._escape(carried, yaw, grip)
            hang = self._eef()[2] - self._scene.box(carried).lo[2]
        start = self._eef()
        exclude = {carried} if carried else set()
        clear = self._clearance(start[:2], target[:2], exclude) + hang + 0.03
        cruise = max(clear, target[2], start[2] if carried is None else clear)
        speed = 1.0 if carried is None else _CARRY_SPEED
        if start[2] < cruise - 0.01:
            up = np.array([start[0], start[1], cruise])
            yield from self._move(up, self._yaw() if carried else yaw, grip, tol=0.02, speed=speed)
        across = np.array([target[0], target[1], cruise])
        yield from self._move(across, yaw, grip, tol=0.015, speed=speed)
        yield from self._move(target, yaw, grip, tol=0.01, speed=speed)

    def _escape(self, carried: str, yaw: Orient, grip: Grip) -> Iterator[Action]:
        """Slides the held object sideways out from under an overhang (an open drawer above it)."""
        scene = self._scene
        box = scene.box(carried)
        half = (box.hi[:2] - box.lo[:2]) / 2
        centre = box.center[:2]
        if scene.support_height(centre, carried, half) < box.lo[2] + 0.01:
            return
        for reach in (0.04, 0.08, 0.12, 0.16):
            for k in range(16):
                step = reach * np.array([math.cos(k * math.pi / 8), math.sin(k * math.pi / 8)])
                if scene.support_height(centre + step, carried, half) < box.lo[2] + 0.005:
                    self._phase = f"carry {carried}: clear overhang"
                    goal = self._eef() + np.array([step[0], step[1], 0.0])
                    yield from self._move(goal, yaw, grip, tol=0.015, speed=_CARRY_SPEED)
                    return

    def _clearance(self, a: Vec, b: Vec, exclude: set[str], radius: float = 0.06) -> float:
        """Top (m) of the tallest object or fixture within ``radius`` of the segment ``a``-``b``."""
        top = 0.0
        for name in self._scene.names():
            if name in exclude:
                continue
            box = self._scene.box(name)
            if _segment_box_distance(a, b, box) < radius:
                top = max(top, float(box.hi[2]))
        return top

    # --- plan ------------------------------------------------------------------------------------
    def _run(self, steps: list[_Step]) -> Iterator[Action]:
        for step in steps:
            if step.kind in ("in", "on"):
                yield from self._pick_place(step.args[0], step.args[1], step.kind)
            elif step.kind in ("open", "close"):
                yield from self._articulate(step.args[0], opening=step.kind == "open")
            else:
                yield from self._twist(step.args[0], on=step.kind == "turnon")

    # --- pick and place ------------------------------------------------------------------------
    def _pick_place(self, obj: str, target: str, kind: str) -> Iterator[Action]:
        """Achieves ``kind obj target``: a pick and place, or a push for an ungraspable object."""
        if self._grasp(obj) is None:
            yield from self._push(obj, self._destination(obj, target, kind))
            return
        for _ in range(3):
            grasped = yield from self._pick(obj)
            if grasped:
                yield from self._place(obj, target, kind)
                return

    def _pick(self, obj: str) -> Generator[Action, None, bool]:
        """Grasps ``obj`` and lifts it; the generator's return value says whether it holds it."""
        grasp = self._grasp(obj)
        if grasp is None:
            return False
        if self._binary_gripper:  # the fingers come down fully open
            grasp = dataclasses.replace(grasp, width=_FULL_OPEN)
        above = grasp.pos + np.array([0.0, 0.0, 0.08])
        shape = self._shaper(grasp.width)
        self._phase = f"pick {obj}: approach"
        yield from self._travel(above, grasp.yaw, shape)
        yield from self._move(above, grasp.yaw, shape, tol=0.005, max_steps=15)
        self._phase = f"pick {obj}: descend"
        yield from self._move(grasp.pos, grasp.yaw, shape, tol=0.006, speed=0.5, max_steps=40)
        self._phase = f"pick {obj}: close"
        yield from self._hold(grasp.pos, grasp.yaw, _CLOSE, _CLOSE_STEPS)
        bottom = self._scene.box(obj).lo[2]
        yield from self._escape(obj, grasp.yaw, _CLOSE)
        self._phase = f"pick {obj}: lift"
        lift = self._eef() + np.array([0.0, 0.0, 0.06])
        yield from self._move(lift, grasp.yaw, _CLOSE, tol=0.01, speed=_CARRY_SPEED)
        held = self._finger_gap() > 0.004 and self._scene.box(obj).lo[2] > bottom + 0.03
        if not held:
            self._phase = f"pick {obj}: regrasp"
            yield from self._hold(self._eef(), grasp.yaw, _OPEN, _OPEN_STEPS)
        return held

    def _grasp(self, obj: str) -> _Grasp | None:
        """Grasp pose for ``obj``: across a narrow side, else on its rim, else across a narrow top
        part; None if nothing fits (the object is then pushed)."""
        scene = self._scene
        centre, half = scene.local_box(obj)
        mat = scene.body_mat(obj)
        box = scene.box(obj)
        up_axis = int(np.argmax(np.abs(mat[2])))
        world_centre = scene.body_pos(obj) + mat @ centre
        height = float(box.hi[2] - box.lo[2])
        z = max(box.hi[2] - min(_FINGER_REACH, 0.5 * height), box.lo[2] + 0.008)
        pos = np.array([world_centre[0], world_centre[1], z])
        sides = sorted((i for i in range(3) if i != up_axis), key=lambda i: half[i])
        options = [
            _Grasp(
                pos, _yaw_for_closing_axis(mat[:, i]), min(2 * half[i] + _GRASP_SLACK, _FULL_OPEN)
            )
            for i in sides
            if 2 * half[i] <= _MAX_GRASP_WIDTH
        ]
        if options:  # the narrow side first, the other one if only it leaves the hand free
            rays = scene.rays(scene.pool(exclude=(obj,)))
            hits = [max(self._hand_collision(g, rays), 0.0) for g in options]
            return options[int(np.argmin(np.round(hits, 3)))]
        rim = self._rim_grasp(obj, world_centre, box)
        if rim is not None:
            return rim
        return self._top_grasp(obj, world_centre, [mat[:, i] for i in sides], box)

    def _top_grasp(self, obj: str, centre: Vec, axes: list[Vec], box: _Box) -> _Grasp | None:
        """Grasp across a narrow top part (a lid, a knob) of an object too wide to grasp whole.

        For each horizontal body axis, finds the deepest height (within finger reach of the top)
        above which the object is narrow enough along that axis, from vertical rays.
        """
        own = self._scene.rays(self._scene.geoms(obj))
        reach = float(np.linalg.norm(box.hi[:2] - box.lo[:2])) / 2.0
        top = float(box.hi[2])
        best: tuple[float, _Grasp] | None = None
        for axis in axes:
            u = axis[:2] / max(float(np.linalg.norm(axis[:2])), 1e-9)
            steps = np.arange(-reach, reach, 0.003)
            heights = np.array([own.down(centre[:2] + t * u) or -1.0 for t in steps])
            for depth in np.arange(_FINGER_REACH, 0.01, -0.005):
                above = steps[heights >= top - depth]
                if above.size == 0 or above[-1] - above[0] > _MAX_GRASP_WIDTH:
                    continue
                mid = centre[:2] + (above[0] + above[-1]) / 2 * u
                width = min(float(above[-1] - above[0]) + _GRASP_SLACK, _FULL_OPEN)
                yaw = _yaw_for_closing_axis(np.array([u[0], u[1], 0.0]))
                grasp = _Grasp(np.array([mid[0], mid[1], top - depth + 0.008]), yaw, width)
                if best is None or depth > best[0]:
                    best = (float(depth), grasp)
                break
        return None if best is None else best[1]

    def _rim_grasp(self, obj: str, centre: Vec, box: _Box) -> _Grasp | None:
        """Grasp on the wall of a wide open object (bowl, mug): fingers straddle the rim."""
        scene = self._scene
        own = scene.rays(scene.geoms(obj))
        rays = scene.rays(scene.pool(exclude=(obj,)))
        reach = float(np.linalg.norm(box.hi[:2] - box.lo[:2])) / 2.0 + 0.01
        rim_z = float(box.hi[2])
        home = self._scene.robot_base()[:2] - centre[:2]
        home /= max(float(np.linalg.norm(home)), 1e-9)
        best: tuple[float, _Grasp] | None = None
        for k in range(24):
            angle = 2 * math.pi * k / 24
            u = np.array([math.cos(angle), math.sin(angle)])
            wall = _scan_wall(own, centre[:2], u, reach, rim_z)
            if wall is None:
                continue
            r, top, thickness = wall
            point = centre[:2] + r * u
            yaw = _yaw_for_closing_axis(np.array([u[0], u[1], 0.0]))
            options = [
                _Grasp(np.array([point[0], point[1], top - depth]), yaw, thickness + _GRASP_SLACK)
                for depth in (0.024, 0.016)  # shallower only where that frees the hand
            ]
            hits = [self._hand_collision(g, rays) for g in options]
            pick = 1 if hits[0] > 0.0 >= hits[1] else 0
            grasp, hit, depth = options[pick], hits[pick], (0.024, 0.016)[pick]
            # free first, then deep, then on the side facing the robot
            score = 10.0 * max(hit, 0.0) - depth - 0.01 * float(u @ home)
            if best is None or score < best[0]:
                best = (score, grasp)
        return None if best is None else best[1]

    @staticmethod
    def _hand_collision(grasp: _Grasp, rays: _Rays) -> float:
        """How deep (m) the open hand at ``grasp`` cuts into the geoms of ``rays`` (<0: free)."""
        yaw = grasp.yaw
        closing = np.array([math.sin(yaw), -math.cos(yaw)])
        across = np.array([math.cos(yaw), math.sin(yaw)])
        probes = [
            (sign * (grasp.width / 2 + r), s, f) for r, s, f in _FINGER_PROBES for sign in (-1, 1)
        ]
        worst = -1.0
        for along, side, floor in probes + _PALM_PROBES:
            z = rays.down(grasp.pos[:2] + along * closing + side * across)
            if z is not None:
                worst = max(worst, z - (grasp.pos[2] + floor))
        return worst

    def _place(self, obj: str, target: str, kind: str) -> Iterator[Action]:
        """Carries the held ``obj`` over ``target`` and lets go so that ``kind`` holds."""
        scene = self._scene
        turn = self._alignment(obj, target, kind)
        spin = _rot_z(turn)
        offset = spin @ (scene.body_pos(obj) - self._eef())
        box = scene.box(obj)
        half = np.abs(spin[:2, :2]) @ ((box.hi[:2] - box.lo[:2]) / 2.0)
        hang = self._eef()[2] - box.lo[2]
        dest = self._destination(obj, target, kind)
        support = scene.support_height(dest, obj, half)
        drop = 0.025 if kind == "in" else 0.012
        release = np.array([dest[0] - offset[0], dest[1] - offset[1], support + drop + hang])
        yaw = self._yaw() + turn
        self._phase = f"place {obj}: carry"
        yield from self._travel(release, yaw, _CLOSE, carried=obj)
        self._phase = f"place {obj}: release"
        yield from self._hold(release, yaw, _OPEN, _OPEN_STEPS)
        self._phase = f"place {obj}: retreat"
        yield from self._move(release + np.array([0.0, 0.0, 0.08]), yaw, _OPEN, tol=0.02)

    def _alignment(self, obj: str, target: str, kind: str) -> float:
        """Yaw turn (rad) that lines a held object's long side up with an oblong target area."""
        scene = self._scene
        area = self._area(obj, target, kind)
        if area is None:
            return 0.0
        extent = area.hi[:2] - area.lo[:2]
        if abs(float(extent[0] - extent[1])) < 0.02:
            return 0.0
        _, half = scene.local_box(obj)
        mat = scene.body_mat(obj)
        up = int(np.argmax(np.abs(mat[2])))
        short, long = sorted((i for i in range(3) if i != up), key=lambda i: half[i])
        if 2 * half[long] < min(extent) or half[long] < 1.3 * half[short]:
            return 0.0  # fits either way, or is round
        heading = math.atan2(float(mat[1, long]), float(mat[0, long]))
        wanted = 0.0 if extent[0] > extent[1] else math.pi / 2
        return _wrap_half_turn(wanted - heading)

    def _area(self, obj: str, target: str, kind: str) -> _Box | None:
        """The part of a target region set aside for ``obj`` (None for an object target).

        A region the goal fills with several objects is split into equal slots along its longer
        side, one per object in the goal's order.
        """
        scene = self._scene
        if scene.is_object(target):
            return None
        if kind == "in":
            region = scene.region_box(target)
        else:
            half = np.abs(scene.site_mat(target).T @ np.asarray(scene.entity(target).size, float))
            centre = scene.on_site_point(target)
            region = _Box(centre - half, centre + half)
        sharing = [p[1] for p in self._goal if p[0].lower() == kind and p[2] == target]
        if len(sharing) < 2 or obj not in sharing:
            return region
        axis = 0 if region.hi[0] - region.lo[0] >= region.hi[1] - region.lo[1] else 1
        step = (region.hi[axis] - region.lo[axis]) / len(sharing)
        lo, hi = region.lo.copy(), region.hi.copy()
        lo[axis] = region.lo[axis] + sharing.index(obj) * step
        hi[axis] = lo[axis] + step
        return _Box(lo, hi)

    def _destination(self, obj: str, target: str, kind: str) -> Vec:
        """Where the object's body origin should end up, in the horizontal plane (2,)."""
        scene = self._scene
        area = self._area(obj, target, kind)
        if area is None:
            return scene.body_pos(target)[:2]
        if kind == "in":
            return self._free_spot(obj, area)
        return area.center[:2]

    def _free_spot(self, obj: str, region: _Box) -> Vec:
        """A point (2,) of a region away from the objects already in it (its centre if empty)."""
        scene = self._scene
        others = [
            scene.body_pos(name)[:2]
            for name in scene.problem.objects_dict
            if name != obj
            and bool(np.all(scene.body_pos(name) > region.lo))
            and bool(np.all(scene.body_pos(name) < region.hi))
        ]
        centre = region.center[:2]
        if not others:
            return centre
        box = scene.box(obj)
        room = (region.hi - region.lo)[:2] / 2 - (box.hi - box.lo)[:2] / 2 - 0.01
        slack = np.maximum(room, 0.0)
        best, spot = -math.inf, centre
        for fx in np.linspace(-1.0, 1.0, 5):
            for fy in np.linspace(-1.0, 1.0, 5):
                point = centre + slack * np.array([fx, fy])
                gap = min(float(np.linalg.norm(point - o)) for o in others)
                score = gap - 0.1 * float(np.linalg.norm(point - centre))
                if score > best:
                    best, spot = score, point
        return spot

    def _push(self, obj: str, dest: Vec) -> Iterator[Action]:
        """Slides ``obj`` over its support until its body origin is at ``dest`` (2,).

        A dish (a floor below a low rim) is dragged: the fingers pinch the rim on the side facing
        ``dest``, which keeps the hand clear of whatever stands behind it. Anything else is pushed
        from behind with the closed fingers.
        """
        scene = self._scene
        for _ in range(3):
            here = scene.body_pos(obj)[:2]
            error = dest - here
            if float(np.linalg.norm(error)) < 0.012:
                return
            u = error / float(np.linalg.norm(error))
            box = scene.box(obj)
            own = scene.rays(scene.geoms(obj))
            floor = own.down(box.center[:2])
            if floor is not None and floor < box.hi[2] - 0.008:
                yield from self._drag(obj, dest, u, own)
                continue
            lead = _box_reach(box, here, -u) - 0.02
            z = box.lo[2] + 0.015
            start = here - (lead + 0.055) * u
            yaw = _yaw_for_closing_axis(np.array([-u[1], u[0], 0.0]))
            self._phase = f"push {obj}: approach"
            yield from self._travel(np.array([start[0], start[1], z]), yaw, _CLOSE)
            self._phase = f"push {obj}: push"
            for _ in range(120):
                here = scene.body_pos(obj)[:2]
                error = dest - here
                if float(np.linalg.norm(error)) < 0.01:
                    break
                u = error / float(np.linalg.norm(error))
                pusher = here - lead * u
                yield self._servo(np.array([pusher[0], pusher[1], z]), yaw, _CLOSE, speed=0.4)
            self._phase = f"push {obj}: retreat"
            yield from self._move(self._eef() + np.array([0.0, 0.0, 0.06]), yaw, _CLOSE, tol=0.02)

    def _drag(self, obj: str, dest: Vec, u: Vec, own: _Rays) -> Iterator[Action]:
        """Pinches a dish's rim on the side ``u`` (2,) faces and drags the dish to ``dest`` (2,)."""
        scene = self._scene
        here = scene.body_pos(obj)[:2]
        edge = next(
            (float(r) for r in np.arange(0.2, 0.0, -0.003) if own.down(here + r * u) is not None),
            0.0,
        )
        table = scene.support_height(here + (edge + 0.03) * u, obj, np.zeros(2))
        point = here + (edge - 0.012) * u
        grip = np.array([point[0], point[1], table + 0.014])
        yaw = _yaw_for_closing_axis(np.array([u[0], u[1], 0.0]))
        shape = self._shaper(0.05)
        self._phase = f"push {obj}: approach"
        yield from self._travel(grip + np.array([0.0, 0.0, 0.06]), yaw, shape)
        self._phase = f"push {obj}: descend"
        yield from self._move(grip, yaw, shape, tol=0.006, speed=0.4, max_steps=30)
        self._phase = f"push {obj}: pinch"
        yield from self._hold(grip, yaw, _CLOSE, _CLOSE_STEPS)
        self._phase = f"push {obj}: drag"
        for waypoint in self._slide_path(obj, dest):
            for _ in range(100):
                error = waypoint - scene.body_pos(obj)[:2]
                if float(np.linalg.norm(error)) < 0.008:
                    break
                goal = self._eef() + np.array([error[0], error[1], 0.0])
                goal[2] = grip[2]
                yield self._servo(goal, yaw, _CLOSE, speed=0.4)
        self._phase = f"push {obj}: release"
        yield from self._hold(self._eef(), yaw, _OPEN, _OPEN_STEPS)
        yield from self._move(self._eef() + np.array([0.0, 0.0, 0.06]), yaw, _OPEN, tol=0.02)

    def _slide_path(self, obj: str, dest: Vec) -> list[Vec]:
        """Waypoints (2,) for sliding ``obj`` to ``dest`` around the objects standing in the way.

        The straight line if it is clear, else the shortest path through one detour point of a
        2.5 cm grid around the object.
        """
        scene = self._scene
        box = scene.box(obj)
        radius = float(np.max(box.hi[:2] - box.lo[:2])) / 2 + 0.003
        here = scene.body_pos(obj)[:2]
        boxes = [scene.box(n) for n in scene.names() if n != obj]
        lows = np.array([b.lo[:2] for b in boxes if b.lo[2] < box.hi[2]]).reshape(-1, 2)
        highs = np.array([b.hi[:2] for b in boxes if b.lo[2] < box.hi[2]]).reshape(-1, 2)

        def clear(a: Vec, b: Vec) -> bool:
            points = a + np.linspace(0.0, 1.0, 21)[:, None] * (b - a)
            gap = np.maximum(
                np.maximum(lows[None] - points[:, None], points[:, None] - highs[None]), 0
            )
            return bool(np.all(np.linalg.norm(gap, axis=2) > radius))

        if clear(here, dest):
            return [dest]
        best: tuple[float, Vec] | None = None
        grid = np.arange(-0.25, 0.2501, 0.025)
        for dx in grid:
            for dy in grid:
                via = here + np.array([dx, dy])
                length = float(np.linalg.norm(via - here) + np.linalg.norm(dest - via))
                if (best is None or length < best[0]) and clear(here, via) and clear(via, dest):
                    best = (length, via)
        return [dest] if best is None else [best[1], dest]

    # --- articulated fixtures ------------------------------------------------------------------
    def _articulate(self, name: str, opening: bool) -> Iterator[Action]:
        """Opens or closes the drawer (slide) or door (hinge) behind region / object ``name``."""
        joint = self._scene.articulation(name)
        if joint.is_done(opening):
            return
        if joint.kind == "slide":
            if opening:
                yield from self._pull_drawer(joint)
            else:
                yield from self._push_drawer(joint)
        elif opening:
            raise ValueError(f"no skill for opening the door of {name!r}")
        else:
            yield from self._close_door(joint)

    def _pull_drawer(self, joint: _Joint) -> Iterator[Action]:
        """Grips the drawer's handle bar from the front, fingers pointing in, and pulls it out."""
        scene = self._scene
        out = joint.direction(opening=True)
        facing = _facing_mat(-out, np.array([0.0, 0.0, 1.0]))  # fingers above and below the bar
        for _ in range(2):
            bar = scene.handle(joint)
            grip = bar.center.copy()
            self._phase = f"open {joint.name}: approach"
            yield from self._face(grip + 0.1 * out, facing)
            yield from self._move(grip, facing, _OPEN, tol=0.006, speed=0.5, max_steps=40)
            self._phase = f"open {joint.name}: grip"
            yield from self._hold(grip, facing, _CLOSE, _CLOSE_STEPS)
            self._phase = f"open {joint.name}: pull"
            goal = grip + (abs(joint.target(True) - joint.qpos()) + 0.02) * out
            for _ in range(100):
                if joint.is_done(True) and abs(joint.qpos() - joint.target(True)) < 0.01:
                    break
                yield self._servo(goal, facing, _CLOSE, speed=0.5)
            self._phase = f"open {joint.name}: release"
            yield from self._hold(goal, facing, _OPEN, _OPEN_STEPS)  # still pulling: no spring-back
            yield from self._move(self._eef() + 0.08 * out, facing, _OPEN, tol=0.02, max_steps=30)
            yield from self._upright(_OPEN)
            if joint.is_done(True):
                return

    def _push_drawer(self, joint: _Joint) -> Iterator[Action]:
        """Pushes the drawer shut on its handle with the closed fingertips, pointing in."""
        scene = self._scene
        out = joint.direction(opening=True)
        # fingertips pitched 45 degrees towards the drawer: the palm stays clear of the ones above
        facing = _facing_mat(np.array([0.0, 0.0, -1.0]) - out, np.array([-out[1], out[0], 0.0]))
        for _ in range(2):
            bar = scene.handle(joint)
            reach = (bar.hi - bar.lo) @ np.abs(out) / 2
            start = bar.center + (reach + 0.03) * out
            self._phase = f"close {joint.name}: approach"
            yield from self._face(start, facing, _CLOSE)
            self._phase = f"close {joint.name}: push"
            goal = start - (abs(joint.qpos() - joint.target(False)) + 0.05) * out
            for _ in range(100):
                if joint.is_done(False):
                    break
                yield self._servo(goal, facing, _CLOSE, speed=0.6)
            self._phase = f"close {joint.name}: retreat"
            yield from self._move(self._eef() + 0.06 * out, facing, _CLOSE, tol=0.02, max_steps=20)
            yield from self._upright(_CLOSE)
            if joint.is_done(False):
                return

    def _upright(self, grip: Grip) -> Iterator[Action]:
        """Turns the hand back to pointing down (yaw 0) where it is, 5 cm higher."""
        yield from self._move(self._eef() + np.array([0.0, 0.0, 0.05]), 0.0, grip, max_steps=30)

    def _face(self, target: Vec, facing: Vec, grip: Grip = _OPEN) -> Iterator[Action]:
        """Moves to ``target`` (3,) with the hand turned to ``facing`` (3, 3) before it gets there.

        Turns first where the hand is (after rising clear of what is around), then travels.
        """
        start = self._eef()
        clear = max(self._clearance(start[:2], target[:2], set()) + 0.08, start[2], target[2])
        yield from self._move(np.array([start[0], start[1], clear]), facing, grip, tol=0.03)
        yield from self._move(np.array([target[0], target[1], clear]), facing, grip, tol=0.02)
        yield from self._move(target, facing, grip, tol=0.01)

    def _close_door(self, joint: _Joint) -> Iterator[Action]:
        """Pushes a hinged door shut along its arc with the closed fingers near its top edge."""
        scene = self._scene
        anchor, axis = scene.joint_axis(joint.name)
        shut = 1.0 if joint.target(False) > joint.target(True) else -1.0  # q's closing sign
        for _ in range(2):
            contact = self._door_contact(joint, anchor, axis * shut)
            mat, pos = scene.body_frame(joint.body)
            local = mat.T @ (contact - pos)
            yaw = self._yaw()
            self._phase = f"close {joint.name}: approach"
            yield from self._travel(contact, yaw, _CLOSE)
            self._phase = f"close {joint.name}: push"
            for _ in range(150):
                if joint.is_done(False):
                    break
                mat, pos = scene.body_frame(joint.body)
                ahead = _rotate_about(pos + mat @ local, anchor, axis * shut, 0.3)
                yield self._servo(ahead, yaw, _CLOSE, speed=0.6)
            self._phase = f"close {joint.name}: retreat"
            back = self._eef() + np.array([0.0, 0.0, 0.08])
            yield from self._move(back, yaw, _CLOSE, tol=0.02, max_steps=30)
            if joint.is_done(False):
                return

    def _door_contact(self, joint: _Joint, anchor: Vec, spin: Vec) -> Vec:
        """Where the fingers push a door (3,): behind its outer part, just below its top edge.

        ``spin`` is the hinge axis signed so that a positive turn about it closes the door.
        """
        scene = self._scene
        corners = scene.geom_corners(scene.subtree_geoms(joint.body)).reshape(-1, 3)
        radial = corners - anchor
        radial -= np.outer(radial @ spin, spin)
        reach = np.linalg.norm(radial, axis=1)
        far = radial[int(np.argmax(reach))]
        point = anchor + 0.75 * far
        point[2] = corners[:, 2].max() - 0.035
        motion = np.cross(spin, far)
        motion /= float(np.linalg.norm(motion))
        behind = float(((corners - point) @ motion).min())  # the door's trailing face
        contact: Vec = point + (behind - 0.02) * motion
        return contact

    # --- knobs ---------------------------------------------------------------------------------
    def _twist(self, name: str, on: bool) -> Iterator[Action]:
        """Grips the knob of ``name`` (a stove) across its fin and turns the wrist."""
        scene = self._scene
        joint = scene.articulation(name)
        for _ in range(2):
            if joint.is_done(on):
                return
            fin = scene.knob_fin(joint)
            anchor, axis = scene.joint_axis(joint.name)
            length = fin.hi[:2] - fin.lo[:2]
            across = np.array([0.0, 1.0, 0.0]) if length[0] > length[1] else np.array([1.0, 0, 0])
            yaw0 = _yaw_for_closing_axis(across)
            grip = np.array([anchor[0], anchor[1], fin.hi[2] - 0.015])
            self._phase = f"turn {name}: approach"
            yield from self._travel(grip + np.array([0.0, 0.0, 0.06]), yaw0, _OPEN)
            self._phase = f"turn {name}: descend"
            yield from self._move(grip, yaw0, _OPEN, tol=0.006, speed=0.4, max_steps=40)
            self._phase = f"turn {name}: grip"
            yield from self._hold(grip, yaw0, _CLOSE, _CLOSE_STEPS)
            self._phase = f"turn {name}: twist"
            turn = (joint.target(on) - joint.qpos()) * float(np.sign(axis[2]))
            for _ in range(60):
                if joint.is_done(on):
                    break
                yield self._servo(grip, yaw0 + turn, _CLOSE)
            self._phase = f"turn {name}: release"
            yield from self._hold(grip, self._yaw(), _OPEN, _OPEN_STEPS)
            yield from self._move(grip + np.array([0.0, 0.0, 0.08]), self._yaw(), _OPEN, tol=0.02)


def _scan_wall(
    rays: _Rays, centre: Vec, u: Vec, reach: float, rim_z: float
) -> tuple[float, float, float] | None:
    """Finds the rim wall of an open object along direction ``u`` (2,) from ``centre`` (2,).

    Casts vertical rays inwards from ``reach``; returns the radius of the wall's middle, its top
    height and its thickness (m) when the first surface met is near the rim height and the inside
    drops away behind it.
    """
    outer: float | None = None
    top = 0.0
    for r in np.arange(reach, 0.0, -0.003):
        z = rays.down(centre + r * u)
        if outer is None:
            if z is None:
                continue
            if z < rim_z - 0.012:
                return None  # met a handle or a low part first
            outer, top = float(r), z
        elif z is None or z < top - 0.02:
            inner = float(r)
            if outer - inner > 0.03:
                return None
            return (outer + inner) / 2.0, top, outer - inner
        else:
            top = max(top, z)
    return None


def _rotate_about(point: Vec, anchor: Vec, axis: Vec, angle: float) -> Vec:
    """``point`` (3,) turned by ``angle`` (rad) about the line through ``anchor`` along ``axis``."""
    k = axis / float(np.linalg.norm(axis))
    v = point - anchor
    turned: Vec = (
        v * math.cos(angle) + np.cross(k, v) * math.sin(angle) + k * (k @ v) * (1 - math.cos(angle))
    )
    return anchor + turned


def _box_reach(box: _Box, centre: Vec, direction: Vec) -> float:
    """How far (m) a box reaches from ``centre`` (2,) along the horizontal ``direction`` (2,)."""
    lo, hi = box.lo[:2] - centre, box.hi[:2] - centre
    return float(np.maximum(lo * direction, hi * direction).sum())


def _point_box_distance(xy: Vec, box: _Box) -> float:
    d = np.maximum(np.maximum(box.lo[:2] - xy, xy - box.hi[:2]), 0.0)
    return float(np.linalg.norm(d))


def _segment_box_distance(a: Vec, b: Vec, box: _Box) -> float:
    """Approximate horizontal distance (m) between segment ``a``-``b`` (2,) and a box."""
    return min(_point_box_distance(a + t * (b - a), box) for t in np.linspace(0.0, 1.0, 21))


def _check_predicate(predicate: list[str]) -> None:
    kind = predicate[0].lower()
    arity = {"in": 3, "on": 3, "open": 2, "close": 2, "turnon": 2, "turnoff": 2}
    if kind not in SUPPORTED_PREDICATES or len(predicate) != arity[kind]:
        raise ValueError(f"no skill for goal predicate {predicate!r}")


def expert_supported(goal_state: list[list[str]]) -> bool:
    """Whether the planner has a skill for every predicate of a BDDL goal (list of predicates)."""
    try:
        for predicate in goal_state:
            _check_predicate(predicate)
    except ValueError:
        return False
    return True


def _order_steps(goal: list[list[str]], scene: _Scene) -> list[_Step]:
    """Orders the goal predicates into skills: knobs, opening, placing, closing."""
    steps = [_Step(p[0].lower(), tuple(p[1:])) for p in goal]
    explicit = {(s.kind, s.args[0]) for s in steps}
    for step in list(steps):
        region = step.args[-1]
        if step.kind != "in" or not scene.is_site(region) or not scene.entity(region).joints:
            continue
        if ("open", region) not in explicit and not scene.articulation(region).is_done(True):
            steps.append(_Step("open", (region,)))  # a closed drawer must open before filling
            explicit.add(("open", region))
    rank = {"turnon": 0, "turnoff": 0, "open": 1, "in": 2, "on": 2, "close": 3}
    return sorted(steps, key=lambda s: rank[s.kind])
