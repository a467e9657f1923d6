"""Meta-World (v3, MuJoCo) tasks: environments, scripted experts, horizon groups, disturbances.

docs/design.md section 8. Every task is the goal-observable v3 environment, re-randomised at every
reset from its own seeded generator (object and goal positions), stepped at 80 Hz (MuJoCo
``timestep`` 2.5 ms x ``frame_skip`` 5 = 12.5 ms per control step), with 4-D actions
(end-effector delta xyz, gripper; each in ``[-1, 1]``) and the 39-D state observation.

Install with ``pip install 'elasticflow[sim]'``; images render off-screen with ``MUJOCO_GL=egl``.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import threading
import warnings
import weakref
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from elasticflow.benchmark.camera_thread import CameraThread, prepare_gl
from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS, ModeTracker
from elasticflow.benchmark.suite import StepResult
from elasticflow.config import Camera
from elasticflow.deploy.robot import Observation

#: Whether this module set ``MUJOCO_GL`` itself (then :func:`choose_gl_backend` still probes).
_GL_DEFAULTED = "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY")
if _GL_DEFAULTED:
    # headless: MuJoCo would pick GLFW, which needs a display; set before mujoco is imported
    # (our imports of it are inside functions). choose_gl_backend() probes EGL and OSMesa.
    os.environ["MUJOCO_GL"] = "egl"

__all__ = [
    "ACTION_DIM",
    "CAMERA_HZ",
    "CONTROL_HZ",
    "EXPERT_MEAN_STEPS",
    "GROUPS",
    "MAX_EPISODE_STEPS",
    "METAWORLD",
    "MT10",
    "MT50",
    "PERTURB_AT",
    "PROPRIO_DIM",
    "PROPRIO_INDEX",
    "STATE_DIM",
    "MetaWorldRobot",
    "MetaWorldSuite",
    "MetaWorldTask",
    "group_of",
    "make_renderer",
    "proprio",
    "require_metaworld",
    "resolve_tasks",
    "task_seed",
]

#: Control rate of every Meta-World task (2.5 ms MuJoCo step x frame_skip 5).
CONTROL_HZ = 80.0
ACTION_DIM = 4
STATE_DIM = 39
#: The entries of the 39-D state a real arm measures itself (docs/vision.md): the hand position
#: (m, 3) and the gripper opening (1) now, and the same four one control step earlier. The rest
#: of the state (object poses, goal position) is what a camera has to show instead.
PROPRIO_INDEX: tuple[int, ...] = (0, 1, 2, 3, 18, 19, 20, 21)
PROPRIO_DIM = len(PROPRIO_INDEX)
#: When ``elasticflow eval --perturb`` disturbs an episode: this fraction of the expert's mean
#: episode length.
PERTURB_AT = 0.4
#: Meta-World's own episode limit (``max_path_length``).
MAX_EPISODE_STEPS = 500

MT10: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)

#: Mean steps to success of the scripted expert (successful episodes only), measured by
#: ``elasticflow data metaworld --tasks mt50 --episodes-per-task 10 --seed 0`` (its summary
#: prints them; see docs/results.md). They define the horizon groups below.
EXPERT_MEAN_STEPS: dict[str, float] = {
    "assembly-v3": 89.8,
    "basketball-v3": 95.2,
    "bin-picking-v3": 126.2,
    "box-close-v3": 111.4,
    "button-press-topdown-v3": 65.2,
    "button-press-topdown-wall-v3": 57.4,
    "button-press-v3": 58.4,
    "button-press-wall-v3": 64.5,
    "coffee-button-v3": 34.8,
    "coffee-pull-v3": 83.0,
    "coffee-push-v3": 54.0,
    "dial-turn-v3": 70.4,
    "disassemble-v3": 141.3,
    "door-close-v3": 68.4,
    "door-lock-v3": 84.3,
    "door-open-v3": 83.2,
    "door-unlock-v3": 47.1,
    "drawer-close-v3": 78.2,
    "drawer-open-v3": 89.2,
    "faucet-close-v3": 65.0,
    "faucet-open-v3": 59.2,
    "hammer-v3": 64.7,
    "hand-insert-v3": 59.3,
    "handle-press-side-v3": 42.4,
    "handle-press-v3": 30.8,
    "handle-pull-side-v3": 80.4,
    "handle-pull-v3": 106.5,
    "lever-pull-v3": 75.2,
    "peg-insert-side-v3": 94.7,
    "peg-unplug-side-v3": 115.3,
    "pick-out-of-hole-v3": 115.2,
    "pick-place-v3": 54.5,
    "pick-place-wall-v3": 85.6,
    "plate-slide-back-side-v3": 44.3,
    "plate-slide-back-v3": 61.6,
    "plate-slide-side-v3": 47.0,
    "plate-slide-v3": 51.4,
    "push-back-v3": 213.4,
    "push-v3": 63.2,
    "push-wall-v3": 79.7,
    "reach-v3": 45.4,
    "reach-wall-v3": 47.2,
    "shelf-place-v3": 95.5,
    "soccer-v3": 63.9,
    "stick-pull-v3": 107.9,
    "stick-push-v3": 74.5,
    "sweep-into-v3": 54.9,
    "sweep-v3": 86.1,
    "window-close-v3": 80.9,
    "window-open-v3": 85.2,
}

MT50: tuple[str, ...] = tuple(sorted(EXPERT_MEAN_STEPS))

Group = Literal["short", "medium", "long"]
#: Horizon groups by the expert's mean steps to success, rounded to whole steps: short <= 60,
#: medium 61-100, long > 100. Measured on v3, peg-insert-side (94.7) and shelf-place (95.5) are
#: medium, not long as docs/design.md's examples guessed; push-back (213.4) is long.
GROUPS: tuple[Group, ...] = ("short", "medium", "long")


def group_of(task: str) -> Group:
    """The horizon group of ``task`` (docs/design.md section 8)."""
    steps = round(EXPERT_MEAN_STEPS[_check_task(task)])
    if steps <= 60:
        return "short"
    return "medium" if steps <= 100 else "long"


#: Names of task lists (:func:`resolve_tasks`), not of single tasks.
TASK_LISTS = ("mt10", "mt50", "multimodal")


def _check_task(task: str, *, lists: bool = False) -> str:
    """``task`` if it names one Meta-World task; a ValueError otherwise. ``lists``: the caller
    also takes :data:`TASK_LISTS` (the message then names them)."""
    if task not in EXPERT_MEAN_STEPS:
        if not lists and task.strip().lower() in TASK_LISTS:
            raise ValueError(
                f"task: {task!r} is a list of tasks (for eval and data); this takes one task: "
                "any of " + ", ".join(MT50)
            )
        valid = "mt10, mt50, multimodal, or any of " if lists else "any of "
        raise ValueError(f"task: unknown Meta-World task {task!r}; valid names: {valid}" +
                         ", ".join(MT50))  # fmt: skip
    return task


def resolve_tasks(spec: str) -> list[str]:
    """``"mt10"``, ``"mt50"``, ``"multimodal"`` or comma-separated task names -> the task
    list (validated)."""
    s = spec.strip().lower()
    if s == "multimodal":  # the tasks with scripted strategies (docs/design.md section 8b)
        from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS

        return list(MULTIMODAL_TASKS)
    if s == "mt10":
        return list(MT10)
    if s == "mt50":
        return list(MT50)
    names = [n.strip() for n in spec.split(",") if n.strip()]
    if not names:
        raise ValueError("tasks: empty task list; use mt10, mt50, multimodal or NAME[,NAME...]")
    out = []
    for n in names:
        full = n if n.endswith("-v3") else f"{n}-v3"
        out.append(_check_task(full if full in EXPERT_MEAN_STEPS else n, lists=True))
    return out


#: Off-screen OpenGL backends of MuJoCo, in the order they are tried when ``MUJOCO_GL`` is unset.
GL_BACKENDS = ("egl", "osmesa")

_GL_PROBE = (
    "import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
    "mujoco.Renderer(m, 8, 8).close()"
)


def choose_gl_backend() -> str:
    """Picks MuJoCo's off-screen rendering backend and sets ``MUJOCO_GL`` to it.

    A backend set in ``MUJOCO_GL`` is checked as given; otherwise :data:`GL_BACKENDS` are tried
    in order. Each is tried in a fresh interpreter (MuJoCo reads ``MUJOCO_GL`` once, at import,
    and a failed context can abort the process). Call it before anything imports ``mujoco``;
    worker processes inherit the choice. Raises ``RuntimeError`` naming every backend tried
    and why it failed.
    """
    import subprocess
    import sys

    given = None if _GL_DEFAULTED else os.environ.get("MUJOCO_GL")
    tried = [given] if given else list(GL_BACKENDS)
    errors = []
    for backend in tried:
        env = dict(os.environ, MUJOCO_GL=backend)
        if backend == "egl":
            env.setdefault("PYOPENGL_PLATFORM", "egl")
        try:
            r = subprocess.run([sys.executable, "-c", _GL_PROBE], env=env, capture_output=True,
                               text=True, timeout=60)  # fmt: skip
        except subprocess.TimeoutExpired:
            errors.append(f"{backend}: no answer in 60 s")
            continue
        if r.returncode == 0:
            os.environ["MUJOCO_GL"] = backend
            return backend
        last = (r.stderr.strip().splitlines() or [f"exit code {r.returncode}"])[-1]
        errors.append(f"{backend}: {last}")
    how = "MUJOCO_GL" if given else "no MUJOCO_GL set; tried"
    raise RuntimeError(
        f"images: MuJoCo cannot render off-screen ({how}: {'; '.join(errors)}). Install an "
        "off-screen OpenGL (Debian: libegl1 libgl1-mesa-dri, or libosmesa6) or set MUJOCO_GL"
    )


def require_metaworld() -> Any:
    """Imports ``metaworld``, or raises ImportError naming the extra to install."""
    try:
        import metaworld
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        del ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    except ImportError as e:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            "Meta-World is not installed: pip install 'elasticflow[sim]' "
            f"(metaworld v3 + MuJoCo); import failed with: {e}"
        ) from e
    return metaworld


def proprio(state: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """The proprioceptive part (:data:`PROPRIO_INDEX`) of states ``[..., 39]`` -> ``[..., 8]``."""
    s = np.asarray(state)
    if s.shape[-1:] != (STATE_DIM,):
        raise ValueError(f"proprio: expected states [..., {STATE_DIM}], got {s.shape}")
    out: npt.NDArray[np.float32] = s[..., list(PROPRIO_INDEX)].astype(np.float32)
    return out


#: Renderers not closed yet: closed at exit, while EGL is still loaded (MuJoCo's own __del__
#: would run after the EGL module is torn down and print a traceback).
_OPEN_RENDERERS: weakref.WeakSet[Any] = weakref.WeakSet()


def _close_renderers() -> None:
    for renderer in list(_OPEN_RENDERERS):
        with contextlib.suppress(Exception):
            renderer.close()


def make_renderer(model: Any, camera: Camera) -> Any:
    """A ``mujoco.Renderer`` of ``camera``'s size, with shadows, reflections and skybox off
    unless ``camera.scene_effects`` (its GL context belongs to the calling thread)."""
    import mujoco

    prepare_gl()
    renderer = mujoco.Renderer(model, camera.size, camera.size)
    if not _OPEN_RENDERERS:
        atexit.register(_close_renderers)
    _OPEN_RENDERERS.add(renderer)
    if not camera.scene_effects:
        for flag in ("mjRND_SHADOW", "mjRND_REFLECTION", "mjRND_SKYBOX"):
            renderer.scene.flags[getattr(mujoco.mjtRndFlag, flag)] = 0
    return renderer


def task_seed(seed: int, task: str, episode: int) -> int:
    """Deterministic per-episode seed (independent of the order tasks are run in)."""
    index = MT50.index(_check_task(task))
    return (seed * 1_000_003 + index * 10_007 + episode) % (2**31 - 1)


def _result(state: npt.NDArray[np.float64], success: bool, reward: float) -> StepResult:
    return StepResult(
        state, success, reward, {"state": state, "proprio": proprio(state).astype(np.float64)}
    )


class MetaWorldTask:
    """One Meta-World task: reset with a seed, step 4-D actions, render, disturb.

    Args:
        task: a v3 task name (``"reach-v3"``).
        camera: render frames with these settings (one ``mujoco.Renderer``, reused); ``None``:
            no renderer.
    """

    def __init__(self, task: str, *, camera: Camera | None = None) -> None:
        require_metaworld()
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE as envs

        self.task = _check_task(task)
        if camera is not None:
            os.environ.setdefault("MUJOCO_GL", "egl")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.env = envs[f"{self.task}-goal-observable"](seed=0)
        self._renderer: Any = None
        self.camera = camera
        if camera is not None:
            try:
                self._renderer = self._make_renderer(camera)
            except ValueError:  # no such camera: nothing left open
                self.env.close()
                raise
        self.env._freeze_rand_vec = False  # new object / goal positions at every reset
        self.env.seeded_rand_vec = True  # ... drawn from the env's seeded generator
        self.env.max_path_length = MAX_EPISODE_STEPS
        self.max_steps = MAX_EPISODE_STEPS  #: steps per episode before step() refuses
        self.steps = 0
        self._free_joints = self._object_free_joints()

    def _make_renderer(self, camera: Camera) -> Any:
        """One renderer for every frame, with the scene changed as ``camera`` says."""
        self.apply_camera(camera)
        return make_renderer(self.env.model, camera)

    def apply_camera(self, camera: Camera) -> None:
        """Changes the scene as ``camera`` says (field of view, goal marker, shadow maps);
        checks that the camera exists."""
        import mujoco

        m = self.env.model
        if camera.more_views:
            raise ValueError(
                f"camera: Meta-World policies see one camera, not {list(camera.views)}"
            )
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, camera.name)
        if cam < 0:
            names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
            raise ValueError(f"camera: {self.task} has no camera {camera.name!r}; it has {names}")
        if camera.fovy_deg is not None:
            m.cam_fovy[cam] = camera.fovy_deg
        goal = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "goal")
        if goal >= 0 and camera.goal_marker_m > 0:
            m.site_size[goal] = camera.goal_marker_m
        if not camera.scene_effects:
            m.vis.quality.shadowsize = 0

    def _object_free_joints(self) -> list[int]:
        import mujoco

        m = self.env.model
        return [
            int(m.jnt_qposadr[j])
            for j in range(m.njnt)
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE
        ]

    def reset(self, initial: int) -> StepResult:
        """Resets to the initial state drawn from seed ``initial``; ``state`` is the 39-D
        observation (``obs``: it as ``state`` and its ``proprio`` part)."""
        self.env.seed(initial)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obs, _ = self.env.reset()
        self.steps = 0
        return _result(np.asarray(obs, dtype=np.float64), False, 0.0)

    def step(self, action: npt.ArrayLike) -> StepResult:
        """Applies one action (clipped to ``[-1, 1]``) for one control step (12.5 ms)."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(ACTION_DIM), -1.0, 1.0)
        if self.steps >= self.max_steps:
            raise RuntimeError(f"{self.task}: episode is over ({self.max_steps} steps)")
        obs, reward, _, _, info = self.env.step(a)
        self.steps += 1
        return _result(np.asarray(obs, dtype=np.float64), bool(info["success"]), float(reward))

    def ee_position(self, result: StepResult) -> npt.NDArray[np.float64]:
        """The hand's position (m, ``[3]``): the first three entries of the state."""
        return result.state[:3]

    def render(self) -> npt.NDArray[np.uint8]:
        """RGB image ``[H, W, 3]`` uint8 of the current state, upright (needs a ``camera``)."""
        if self._renderer is None or self.camera is None:
            raise RuntimeError("render: the task was created without a camera")
        self._renderer.update_scene(self.env.data, camera=self.camera.name)
        # MuJoCo's frame has its first row at the bottom; Meta-World's corner cameras also
        # look upside down without the flip
        img: npt.NDArray[np.uint8] = np.ascontiguousarray(self._renderer.render()[::-1])
        return img

    def frames(self) -> npt.NDArray[np.uint8]:
        """The policy's views ``[1, H, W, 3]`` uint8 (Meta-World's camera is one view)."""
        return self.render()[None]

    def expert(self) -> Any:
        """The task's scripted expert (``get_action(state) -> action``)."""
        import warnings

        from metaworld.policies import ENV_POLICY_MAP

        # Meta-World's experts warn at nearly every step that their gains may be too high (the
        # environment clips the action, as it should); a user asked for none of those lines.
        warnings.filterwarnings(
            "ignore", message=r"Constant\(s\) may be too high", category=UserWarning,
            module=r"metaworld\.policies",
        )  # fmt: skip

        return ENV_POLICY_MAP[self.task]()

    def perturb(self, rng: np.random.Generator, distance_m: float = 0.04) -> str:
        """Displaces the main object once by ``distance_m`` in a random horizontal direction.

        Tasks whose object is free (a block, a puck, a peg) get the object moved on the table;
        tasks whose object is articulated (doors, drawers, buttons, faucets, windows) cannot
        have it moved, so the arm is shoved instead (the end-effector target jumps by the same
        distance). Returns what was displaced (``"object"`` or ``"arm"``).
        """
        import mujoco

        angle = rng.uniform(0.0, 2.0 * np.pi)
        delta = distance_m * np.array([np.cos(angle), np.sin(angle)])
        data = self.env.data
        if self._free_joints:
            adr = self._free_joints[0]
            data.qpos[adr : adr + 2] += delta
            dof = int(self.env.model.jnt_dofadr[self.env.model.jnt_qposadr.tolist().index(adr)])
            data.qvel[dof : dof + 6] = 0.0
            what = "object"
        else:
            data.mocap_pos[0, :2] += delta
            what = "arm"
        mujoco.mj_forward(self.env.model, data)
        return what

    def close(self) -> None:
        """Releases the renderer, if any."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()


#: MuJoCo step of every Meta-World task (s); a control step is ``frame_skip`` of them.
PHYSICS_DT_S = 0.0025
#: Default frame rate of :class:`MetaWorldRobot`'s camera (Hz): a frame every 4 control steps.
CAMERA_HZ = 20.0


class _MetaWorldScene:
    """A :class:`~elasticflow.benchmark.camera_thread.CameraScene` of one Meta-World task:
    copies positions, velocities, mocap and the goal site (Meta-World places it in data), and
    renders ``camera`` on the thread's own ``MjData``."""

    def __init__(self, task: MetaWorldTask, camera: Camera) -> None:
        self.task, self.camera = task, camera

    def snapshot(self) -> tuple[Any, int]:
        d = self.task.env.data
        snap = (d.qpos.copy(), d.qvel.copy(), d.mocap_pos.copy(), d.mocap_quat.copy(),
                d.site_xpos.copy())  # fmt: skip
        return snap, self.task.steps

    def open(self) -> Any:
        import mujoco

        m = self.task.env.model
        return make_renderer(m, self.camera), mujoco.MjData(m)

    def render(self, renderer: Any, snapshot: Any) -> dict[str, npt.NDArray[np.uint8]]:
        import mujoco

        r, data = renderer
        data.qpos[:], data.qvel[:], data.mocap_pos[:], data.mocap_quat[:], sites = snapshot
        mujoco.mj_forward(self.task.env.model, data)  # kinematics and the cameras' poses
        data.site_xpos[:] = sites
        r.update_scene(data, camera=self.camera.name)
        return {self.camera.image_key: np.ascontiguousarray(r.render()[::-1])}

    def close_renderer(self, renderer: Any) -> None:
        renderer[0].close()


class MetaWorldRobot:
    """A Meta-World task as a :class:`~elasticflow.deploy.robot.Robot` (the runner's MuJoCo
    backend).

    ``act`` applies one 4-D action (end-effector delta xyz, gripper; bounds ``[-1, 1]``) for one
    control step; ``observe`` returns the 39-D state, Meta-World's success flag, and ``done``
    when the episode has run ``episode_steps`` steps. ``reset`` draws the initial state from
    ``seed`` (then ``seed + 1``, ... on later resets).

    ``control_hz``: 80 (Meta-World's rate, 5 physics steps of 2.5 ms) or another rate whose
    period is a whole number of physics steps (400 / n Hz). Meta-World actions are per-step
    position deltas, so at another rate the arm moves faster or slower per second than in
    training.

    The simulation advances exactly one control step per ``act``: paced by the runner's clock it
    runs in real time.

    With a ``camera`` the robot is what a pixel policy sees (docs/vision.md): the state is the
    proprioceptive part of the 39-D state (:func:`proprio`, ``state_dim`` 8), and every
    observation carries the newest frame of a :class:`CameraThread` rendering at
    ``camera_hz`` (default :data:`CAMERA_HZ`), under the key ``camera.image_key``; the tick
    never waits for a render.

    On a two-route task (:data:`~elasticflow.benchmark.multimodal.MULTIMODAL_TASKS` less the
    benign controls, e.g. reach-wall-v3) a
    :class:`~elasticflow.benchmark.multimodal.ModeTracker` follows every state since the last
    reset, and :meth:`outcome` reports the route taken (the runner's report shows it).
    """

    def __init__(
        self,
        task: str,
        *,
        seed: int = 0,
        control_hz: float = CONTROL_HZ,
        episode_steps: int = MAX_EPISODE_STEPS,
        camera: Camera | None = None,
        camera_hz: float = CAMERA_HZ,
    ) -> None:
        frames = round(1.0 / (control_hz * PHYSICS_DT_S)) if control_hz > 0 else 0
        if frames < 1 or abs(frames * PHYSICS_DT_S * control_hz - 1.0) > 1e-9:
            raise ValueError(
                f"control_hz: Meta-World steps whole 2.5 ms physics steps; {control_hz} Hz is not"
                f" 400 / n Hz (80 = 400 / 5 is the trained rate)"
            )
        if episode_steps < 1:
            raise ValueError(f"episode_steps: must be >= 1, got {episode_steps}")
        if camera is not None and not 0.0 < camera_hz <= 1000.0:
            raise ValueError(f"camera_hz: must be in (0, 1000] Hz, got {camera_hz}")
        self._task = MetaWorldTask(task)
        self.camera = camera
        self._lock = threading.Lock()  # the physics step against the camera's copy of it
        self._camera: CameraThread | None = None
        if camera is not None:
            os.environ.setdefault("MUJOCO_GL", "egl")
            try:
                self._task.apply_camera(camera)
            except ValueError:
                self._task.close()
                raise
            self._camera = CameraThread(_MetaWorldScene(self._task, camera), camera_hz, self._lock)
        self._task.env.frame_skip = frames
        self._task.env.max_path_length = max(episode_steps, MAX_EPISODE_STEPS)
        self._task.max_steps = max(episode_steps, MAX_EPISODE_STEPS)
        self.task = self._task.task
        self.episode_steps = int(episode_steps)
        self._hz = float(control_hz)
        self._seed = int(seed)
        self._resets = 0
        self._obs: Observation | None = None
        self._state: npt.NDArray[np.float64] = np.zeros(STATE_DIM)  # the last full state
        self._low = -np.ones(ACTION_DIM, dtype=np.float32)
        self._high = np.ones(ACTION_DIM, dtype=np.float32)
        # the routes of the two-route tasks; not of the benign controls (reach, drawer-close),
        # whose "route" says nothing about an MT50 policy
        mm = MULTIMODAL_TASKS.get(self.task)
        self._route = ModeTracker(self.task) if mm is not None and not mm.control else None

    @property
    def action_dim(self) -> int:
        return ACTION_DIM

    @property
    def state_dim(self) -> int:
        return PROPRIO_DIM if self.camera is not None else STATE_DIM

    @property
    def control_hz(self) -> float:
        return self._hz

    def camera_stats(self) -> dict[str, Any]:
        """The camera's rate and render times (``{}`` without a camera): ``camera_hz``,
        ``frames`` rendered, ``render_ms`` p50 / p99 (copy, kinematics and render)."""
        cam = self._camera
        if cam is None:
            return {}
        return {"camera": self.camera.describe() if self.camera else None, **cam.stats()}

    @property
    def steps(self) -> int:
        """Control steps since the last reset."""
        return self._task.steps

    def action_bounds(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        return self._low, self._high

    def _observation(
        self, state: npt.NDArray[np.float64], success: bool, done: bool
    ) -> Observation:
        if self._camera is None:
            return Observation(state.astype(np.float32), success, done)
        frames, step = self._camera.newest()
        return Observation(proprio(state), success, done, frames, step)

    def reset(self) -> Observation:
        with self._lock:
            state = self._task.reset(self._seed + self._resets).state
        self._resets += 1
        if self._camera is not None:  # the first frame of the episode before its first step
            if self._camera.latest is None:
                self._camera.start()
            else:
                self._camera.refresh()
        self._state = state
        self._obs = self._observation(state, False, False)
        if self._route is not None:
            self._route.reset()
            self._route.update(state)
        return self._obs

    def observe(self) -> Observation:
        if self._obs is None:
            raise RuntimeError(f"{self.task}: observe() before reset()")
        if self._camera is not None:  # the newest frame, whichever step it shows
            return self._observation(self._state, bool(self._obs.success), self._obs.done)
        return self._obs

    def act(self, action: npt.NDArray[np.float32]) -> None:
        if self._obs is None:
            raise RuntimeError(f"{self.task}: act() before reset()")
        with self._lock:
            r = self._task.step(action)
        done = self._task.steps >= self.episode_steps
        self._state = r.state
        self._obs = Observation(r.state.astype(np.float32), r.success, done)
        if self._route is not None:
            self._route.update(r.state)

    def outcome(self) -> dict[str, Any]:
        """On a two-route task (not a benign control), the route of the episode since the last
        reset: ``{"route": MODE or "blocked", "routes": [the task's modes]}``; with a camera,
        ``"camera"``: :meth:`camera_stats`; else ``{}``."""
        out: dict[str, Any] = {}
        if self._route is not None:
            out = {"route": self._route.mode, "routes": list(self._route.modes)}
        if self._camera is not None:  # the camera's rate and render times
            out["camera"] = self.camera_stats()
        return out

    def perturb(self, rng: np.random.Generator, distance_m: float = 0.04) -> str:
        """Disturbs the scene (see :meth:`MetaWorldTask.perturb`)."""
        return self._task.perturb(rng, distance_m)

    def close(self) -> None:
        if self._camera is not None:
            self._camera.stop()
        self._task.close()

    def __repr__(self) -> str:
        return f"MetaWorldRobot({self.task!r}, {self._hz:g} Hz)"


class MetaWorldSuite:
    """Meta-World behind :class:`~elasticflow.benchmark.suite.Suite`: initial states drawn
    from per-episode seeds (:func:`task_seed`), the horizon groups of :func:`group_of`."""

    name = "metaworld"
    control_hz = CONTROL_HZ
    action_dim = ACTION_DIM
    groups: tuple[str, ...] = GROUPS
    default_tasks = "mt50"

    def resolve_tasks(self, spec: str) -> list[str]:
        return resolve_tasks(spec)

    def group_of(self, task: str) -> str:
        return group_of(task)

    def instructions(self, task: str, split: str) -> tuple[str, ...]:
        from elasticflow.benchmark.instructions import instructions

        return instructions(task, split)

    def make_env(self, task: str, camera: Camera | None = None) -> MetaWorldTask:
        return MetaWorldTask(task, camera=camera)

    def image_keys(self, camera: Camera, lerobot: bool = False) -> list[str]:
        from elasticflow.training.lerobot_dataset import lerobot_key

        return [lerobot_key(camera.image_key, True) if lerobot else camera.image_key]

    def initial_state(self, seed: int, task: str, episode: int) -> int:
        return task_seed(seed, task, episode)

    def max_steps(self, task: str) -> int:
        return MAX_EPISODE_STEPS

    def perturb_step(self, task: str) -> int:
        return max(1, round(PERTURB_AT * EXPERT_MEAN_STEPS[_check_task(task)]))

    def check_model(self, path: str, action_dim: int, state_dim: int, keys: Sequence[str]) -> None:
        want = PROPRIO_DIM if list(keys) == ["proprio"] else STATE_DIM
        if action_dim != ACTION_DIM or state_dim != want:
            what = "its proprioceptive state (obs/proprio)" if want == PROPRIO_DIM else "the state"
            raise ValueError(
                f"model: {path} has action size {action_dim} and state size {state_dim}; "
                f"Meta-World needs action size {ACTION_DIM} and {want} for {what}"
            )


METAWORLD = MetaWorldSuite()
