"""``elasticflow eval``: closed-loop evaluation on Meta-World, in simulated time.

Every episode runs the way the real-time runner drives a robot, with simulated time instead of
the wall clock (one control step = 12.5 ms):

- a planning request takes the newest state, the policy returns K knots over its horizon ``T``,
  and the Rust :func:`~elasticflow._core.resample_chunk` turns them into ``round(T * 80)``
  control steps, submitted to the episode's Rust :class:`~elasticflow._core.ActionScheduler`
  stamped with the observation's time;
- every control step pops the action due now (holding the last one on underrun), clips it to
  the action bounds and steps MuJoCo;
- a new request is made ``--replan-every`` steps after the previous one, and never before the
  previous chunk has arrived.

Modes:

- standard: the chunk is available at the step it was requested (no latency);
- ``--latency measured|MS``: the chunk arrives ``ceil(latency / 12.5 ms)`` steps after its
  observation; meanwhile the simulation keeps executing what was scheduled, and the rows that are
  already in the past are dropped by the scheduler, exactly as on a robot. ``measured`` draws
  each call's latency from the policy's own batch-1 latency, measured before the episodes
  (docs/design.md section 7);
- ``--perturb``: once per episode, at 40 % of the expert's mean episode length, the main object
  is displaced by 4 cm in a random horizontal direction (or, for articulated objects, the arm is
  shoved by 4 cm); see :meth:`elasticflow.benchmark.metaworld.MetaWorldTask.perturb`.

Episodes of one task run in lockstep in one worker process so that their planning requests are
batched into one network call (the measured latency is still batch 1). Workers split the tasks.
The progress bar (stderr) advances per finished episode, so a long task shows it is moving.
Ctrl-C stops the evaluation with one line and exit code 130: the workers ignore SIGINT (the
terminal sends it to the whole process group) and are terminated by the parent, and the
``--json`` and ``--plot`` outputs are not written (an existing file stays as it was).

Output JSON::

    {"tasks": {TASK: {"success_rate", "episodes", "jerk", "jerk_ee", "steps_mean", "group"}},
     "groups": {"short"|"medium"|"long": {"success_rate", "tasks"}}, "mean_success",
     "jerk_mean", "latency_ms": {"p50", "p99", "mean", "calls"}, "config": {...},
     "seconds"}

``jerk`` is docs/design.md section 7's jerk of the executed 4-D actions at ``dt = 12.5 ms``
(per-episode, averaged over episodes); ``jerk_ee`` the same on the end-effector position (m).
``steps_mean`` is the mean number of steps to success over successful episodes.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from elasticflow.benchmark.metaworld import GROUPS, require_metaworld, task_seed
from elasticflow.benchmark.suite import StepResult, Suite, TaskEnv, policy_state
from elasticflow.benchmark.suites import SUITES, get_suite
from elasticflow.checks import (
    MAX_LATENCY_CALLS,
    MAX_LATENCY_MS,
    add_option,
    check_count,
    check_float,
    check_instruction,
)
from elasticflow.config import Camera, OperatingPoint
from elasticflow.outputs import (
    check_output,
    distinct_outputs,
    png_bytes,
    report_text,
    write_output,
)
from elasticflow.shipped import SHIPPED

__all__ = ["EvalSettings", "ExpertPolicy", "main", "run_task", "summarize"]

#: Displacement of the perturbation, metres.
PERTURB_M = 0.04
#: Scheduler capacity (steps): longer than any chunk (T_max * 80 Hz).
SCHEDULER_CAPACITY = 1024
#: Evaluation seeds are offset from demonstration seeds so that no initial state is shared.
EVAL_SEED_OFFSET = 7919
#: Offset of the seeds of the sampler noise (``--noise fresh``: one generator seed per wave of
#: lockstep episodes), apart from the initial states'.
NOISE_SEED_OFFSET = 104_729


@dataclass
class EvalSettings:
    """What one evaluation run does (picklable; sent to every worker)."""

    model: str
    suite: str = "metaworld"  # elasticflow.benchmark.suite.SUITES
    episodes: int = 20
    seed: int = 1
    nfe: int | None = None
    guidance_scale: float | None = None
    horizon_s: float | None = None
    # Horizon-mismatch ablation: the shortest horizon on the long-group tasks, the longest on
    # the short-group tasks, the model's own choice on the medium ones.
    horizon_mismatch: bool = False
    instruction: str | None = None
    instructions: str = "train"  # "train" | "paraphrase"
    latency: str = "none"  # "none" | "measured" | milliseconds
    latency_samples_ms: list[float] = field(default_factory=list)
    perturb: bool = False
    # None: the policy's own operating point (operating_point(); `elasticflow eval` fills them in)
    replan_every: int | None = None
    blend_steps: int | None = None
    max_steps: int | None = None  # None: the suite's step limit of each task
    lockstep: int = 5  # episodes of one task run side by side (environments per task)
    noise: str = "fresh"  # "fresh" (a new z per chunk) | "episode" (one z per episode) | "zero"
    # multimodal tasks: rollouts from one initial state with different sampler noise (0: none)
    coverage: int = 0
    # condition on the learned null instruction instead of the task's (does language matter?)
    null_language: bool = False


class ExpertPolicy:
    """The suite's scripted experts behind the policy interface (a one-step chunk per call),
    as a reference for what the closed loop, the latency and the perturbation allow.

    ``strategy``: None for the suite's own experts (Meta-World's; on LIBERO the privileged-state
    :class:`~elasticflow.benchmark.libero_expert.LiberoExpert`, one per episode); a multimodal
    task's strategy (``"left"``, ``"cw"``, ...) or ``"average"`` (the mean of its strategies'
    actions at each state, what an averaging policy does) for
    :data:`~elasticflow.benchmark.multimodal.MULTIMODAL_TASKS` (``--model expert:STRATEGY``)."""

    def __init__(self, strategy: str | None = None, suite: str = "metaworld") -> None:
        self._experts: dict[str, Any] = {}
        self.suite = get_suite(suite)
        self.control_hz = self.suite.control_hz
        self.strategy = strategy
        #: LIBERO: the expert of each environment's current episode, keyed by the env's id
        self._episode_experts: dict[int, Any] = {}

    def describe(self) -> dict[str, Any]:
        name = "expert" if self.strategy is None else f"expert:{self.strategy}"
        return {"model": name, "objective": "scripted expert", "nfe": 0, "parameters": 0}

    def _expert(self, task: str) -> Any:
        if self.strategy is None:
            from metaworld.policies import ENV_POLICY_MAP

            return ENV_POLICY_MAP[task]()
        from elasticflow.benchmark.multimodal import average_expert, route_expert

        if self.strategy == "average":
            return average_expert(task)
        return route_expert(task, self.strategy)

    def plan(
        self,
        tasks: Sequence[str],
        states: npt.NDArray[np.float64],
        instructions: Sequence[str],
        noise: Any = None,
        images: Any = None,
        envs: Sequence[TaskEnv] | None = None,
    ) -> list[npt.NDArray[np.float32]]:
        """One action per row (``[1, A]``): Meta-World's experts read ``states``, LIBERO's
        read their environment (``envs``, one per row; privileged simulator state)."""
        if self.suite.name == "libero":
            assert envs is not None
            return [self._libero_action(env)[None, :] for env in envs]
        out = []
        for task, s in zip(tasks, states, strict=True):
            if task not in self._experts:
                self._experts[task] = self._expert(task)
            a = np.asarray(self._experts[task].get_action(s), dtype=np.float32)
            out.append(np.clip(a, -1, 1)[None, :])
        return out

    def _libero_action(self, env: Any) -> npt.NDArray[np.float32]:
        from elasticflow.benchmark.libero_expert import LiberoExpert

        key = id(env)
        if env.steps == 0 or key not in self._episode_experts:  # a new episode
            self._episode_experts[key] = LiberoExpert(env.env)
            self._episode_experts[key].reset(env.raw_obs)
        a = self._episode_experts[key].act(env.raw_obs)
        return np.clip(np.asarray(a, dtype=np.float32), -1, 1)


class _LearnedPolicy:
    """A :class:`~elasticflow.modeling.inference.ChunkPolicy` planning resampled chunks."""

    def __init__(self, settings: EvalSettings) -> None:
        from elasticflow.modeling.inference import ChunkPolicy

        self.policy = ChunkPolicy(
            settings.model,
            nfe=settings.nfe,
            guidance_scale=settings.guidance_scale,
            horizon_s=settings.horizon_s,
            seed=settings.seed,
            null_language=settings.null_language,
        )
        self.settings = settings
        self.suite = get_suite(settings.suite)
        self.control_hz = self.suite.control_hz
        self.horizons: list[float] = []
        p = self.policy
        #: The camera a pixel policy sees (its training frames' settings), else None.
        self.camera: Camera | None = None
        if p.image_keys:
            camera = None
            if p.camera is not None:
                try:
                    camera = Camera.from_dict(p.camera, f"{p.path}: camera")
                    keys = [self.suite.image_keys(camera), self.suite.image_keys(camera, True)]
                except ValueError:
                    camera = None
            if camera is None or list(p.image_keys) not in keys:
                raise ValueError(
                    f"model: {p.path} sees {list(p.image_keys)} without the render settings of "
                    f"a {self.suite.name} camera (train it on `elasticflow data "
                    f"{self.suite.name} --images` files)"
                )
            self.camera = camera
        #: The observation keys the policy's state is made of, in order.
        self.state_keys: list[str] = state_keys_of(
            p.config.train.state_keys, self.suite, str(p.path)
        )

    def describe(self) -> dict[str, Any]:
        d = self.policy.describe()
        if self.settings.horizon_mismatch:
            d["horizon_s"] = "mismatch"
        return d

    def plan(
        self,
        tasks: Sequence[str],
        states: npt.NDArray[np.float64],
        instructions: Sequence[str],
        noise: Any = None,
        images: npt.NDArray[np.uint8] | None = None,
    ) -> list[npt.NDArray[np.float32]]:
        """One chunk per row, resampled to control steps; ``noise`` [B, K, D] is the sampler's
        ``z_1`` (None: fresh draws); ``images`` [B, V, H, W, 3] the frames of a pixel policy."""
        from elasticflow._core import resample_chunk

        if self.settings.horizon_mismatch:
            m = self.policy.config.model
            group = {self.suite.group_of(t) for t in tasks}
            if len(group) != 1:
                raise ValueError("horizon mismatch: one planning batch spans several groups")
            self.policy.horizon_s = {"long": m.t_min, "short": m.t_max}.get(group.pop())
        c = self.policy(states, instructions, noise=noise, images=images)
        self.horizons.extend(c.horizon_s.tolist())
        pairs = zip(c.knots, c.horizon_s, strict=True)
        return [resample_chunk(k, float(h), self.control_hz) for k, h in pairs]


def state_keys_of(keys: Sequence[str] | None, suite: Suite, path: str) -> list[str]:
    """The observation keys a policy trained with ``train.state_keys = keys`` sees, in order:
    the keys themselves; for ``None`` (every low-dim key of its files), Meta-World's one key
    ``state``. A LIBERO policy must name its keys (their sorted order is not LIBERO's)."""
    if keys:
        return list(keys)
    if suite.name == "metaworld":
        return ["state"]
    raise ValueError(
        f"model: {path} was trained without train.state_keys; on {suite.name} a policy names "
        "the observation keys it sees (train.state_keys)"
    )


class _TorchSeed:
    """What the evaluation seeds per wave (``generator.manual_seed``): a LeRobot policy draws
    its noise from torch's global generator."""

    def manual_seed(self, seed: int) -> None:
        import torch

        torch.manual_seed(seed)


class _LeRobotModel:
    """The :class:`_LeRobotPolicy`'s model, with the fields the evaluation reads of a
    :class:`~elasticflow.modeling.inference.ChunkPolicy`."""

    def __init__(self, path: str, seed: int) -> None:
        import importlib

        try:
            adapter = importlib.import_module("lerobot_policy_elasticflow.adapter")
        except ImportError as e:
            raise ImportError(
                f"model: lerobot:{path} needs lerobot and the plugin lerobot_policy_elasticflow: "
                "run this command in the LeRobot environment (bash scripts/lerobot-env.sh; "
                f".venv-lerobot/bin/elasticflow eval ...): {e}"
            ) from e
        self.chunk_model = adapter.LeRobotChunkModel(path, features="metaworld", seed=seed)
        m = self.chunk_model
        self.path, self.action_dim, self.state_dim = path, m.action_dim, m.state_dim
        self.num_knots, self.device = m.num_knots, "cpu"
        self.operating_point = OperatingPoint(replan_every=1, blend_steps=0, guidance_scale=1.0)
        self.guidance_scale = None
        self.generator = _TorchSeed()

    def measure_latency(
        self, state: Any, text: str, calls: int, images: Any = None
    ) -> npt.NDArray[np.float64]:
        ms: npt.NDArray[np.float64] = self.chunk_model.latency_ms(
            state, text, calls, min(20, calls)
        )
        return ms


class _LeRobotPolicy:
    """A policy LeRobot trained (``--model lerobot:PATH``, ``PATH`` a ``pretrained_model``
    folder: ACT, Diffusion Policy, ElasticFlow's plugin), through the plugin's adapter
    (``lerobot_policy_elasticflow.adapter.LeRobotChunkModel``): its chunk, one row per
    control step, on Meta-World's state as ``elasticflow data lerobot`` wrote it."""

    def __init__(self, settings: EvalSettings) -> None:
        if settings.suite != "metaworld":
            raise ValueError(f"model: a LeRobot policy runs on metaworld, not {settings.suite}")
        self.policy = _LeRobotModel(settings.model.removeprefix("lerobot:"), settings.seed)
        self.settings = settings
        self.suite = get_suite(settings.suite)
        self.control_hz = self.suite.control_hz
        self.camera: Camera | None = None
        self.state_keys = ["state"]
        self.horizons: list[float] = []

    def describe(self) -> dict[str, Any]:
        return {**self.policy.chunk_model.describe(), "model": self.settings.model}

    def plan(
        self,
        tasks: Sequence[str],
        states: npt.NDArray[np.float64],
        instructions: Sequence[str],
        noise: Any = None,
        images: Any = None,
    ) -> list[npt.NDArray[np.float32]]:
        if noise is not None:
            raise ValueError("--noise episode|zero: a LeRobot policy draws its own noise")
        a = self.policy.chunk_model.chunks(np.asarray(states, dtype=np.float32), instructions)
        self.horizons.extend([a.shape[1] / self.control_hz] * a.shape[0])
        return list(a)


def check_expert(policy: Any, tasks: list[str]) -> None:
    """Raises ValueError when a scripted strategy (``--model expert:STRATEGY``) is not one of
    every task's (``average`` included), naming the tasks that have strategies."""
    if not isinstance(policy, ExpertPolicy) or policy.strategy is None:
        return
    from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS

    for t in tasks:
        have = (*MULTIMODAL_TASKS[t].modes, "average") if t in MULTIMODAL_TASKS else ()
        if policy.strategy not in have:
            raise ValueError(
                f"model: expert:{policy.strategy} is not a strategy of {t}"
                + (f" ({', '.join(have)})" if have else
                   f"; tasks with strategies: {', '.join(MULTIMODAL_TASKS)}")
            )  # fmt: skip


def check_model(policy: Any) -> None:
    """Raises ValueError when the model's action / state sizes or state keys do not fit its
    suite (:meth:`~elasticflow.benchmark.suite.Suite.check_model`)."""
    if isinstance(policy, ExpertPolicy):
        return
    p = policy.policy
    policy.suite.check_model(str(p.path), p.action_dim, p.state_dim, policy.state_keys)


def check_state_size(policy: Any, first: StepResult, task: str) -> None:
    """Raises ValueError when the policy's state keys make a vector of another size than its
    network takes on ``task`` (LIBERO: a state policy of one suite on another suite's objects)."""
    if isinstance(policy, ExpertPolicy):
        return
    assert first.obs is not None
    n = policy_state(first.obs, policy.state_keys, f"model: {policy.policy.path}").size
    if n != policy.policy.state_dim:
        raise ValueError(
            f"model: {policy.policy.path} takes a {policy.policy.state_dim}-D state, but its "
            f"keys {policy.state_keys} make {n} values on {task}"
        )


def make_policy(settings: EvalSettings) -> Any:
    if settings.model == "expert" or settings.model.startswith("expert:"):
        strategy = settings.model.partition(":")[2] or None
        if strategy is not None and settings.suite != "metaworld":
            raise ValueError(f"model: expert:{strategy}: strategies are Meta-World's")
        return ExpertPolicy(strategy, settings.suite)
    if settings.model.startswith("lerobot:"):
        return _LeRobotPolicy(settings)
    return _LearnedPolicy(settings)


def operating_point(policy: Any) -> tuple[int, int, float | None]:
    """``(replan_every, blend_steps, guidance_scale)`` a policy runs at unless told otherwise:
    a learned policy's recorded operating point (and the guidance scale it was loaded with);
    the expert replans every step without blending (and has no guidance)."""
    if isinstance(policy, ExpertPolicy):
        return 1, 0, None
    op = policy.policy.operating_point
    return op.replan_every, op.blend_steps, policy.policy.guidance_scale


def resolve_operating_point(args: argparse.Namespace, settings: EvalSettings, policy: Any) -> None:
    """Fills the options left unset (``--replan-every``, ``--blend-steps``,
    ``--guidance-scale``) from the policy's :func:`operating_point`, in ``args`` and
    ``settings`` alike, so the run, its record and its command line all state the setting
    used."""
    replan, blend, w = operating_point(policy)
    if args.replan_every is None:
        args.replan_every = settings.replan_every = replan
    if args.blend_steps is None:
        args.blend_steps = settings.blend_steps = blend
    if args.guidance_scale is None and w is not None:
        args.guidance_scale = settings.guidance_scale = w


# ------------------------------------------------------------------------------------------
# Worker side
# ------------------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _init_worker(settings: EvalSettings, progress: Any = None) -> None:
    """A worker process's setup (:func:`_setup_worker`); it ignores SIGINT: a Ctrl-C reaches
    every process of the group, and the parent ends the workers itself."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _setup_worker(settings, progress)


def _setup_worker(settings: EvalSettings, progress: Any = None) -> None:
    """The policy and environments of this process, and ``progress`` (a queue that gets the
    number of episodes each time some finish; None: no reports)."""
    import torch

    torch.set_num_threads(1)
    _WORKER["settings"] = settings
    _WORKER["progress"] = progress
    _WORKER["policy"] = make_policy(settings)
    _WORKER["envs"] = {}


def _envs(suite: Suite, task: str, n: int, camera: Camera | None) -> list[TaskEnv]:
    """This worker's ``n`` environments of ``task`` (made once, reused by later waves); a
    worker keeps one task's environments at a time, so a suite of heavy scenes (LIBERO) does
    not hold every task's in memory."""
    pool: dict[str, list[TaskEnv]] = _WORKER.setdefault("envs", {})
    for other in [t for t in pool if t != task]:
        for env in pool.pop(other):
            env.close()
    envs = pool.setdefault(task, [])
    while len(envs) < n:
        envs.append(_make_env(suite, task, camera, n))
    return envs[:n]


class OutOfMemoryError(RuntimeError):
    """The machine could not hold the environments asked for (``--lockstep`` x ``--workers``
    simulations); the message says what to lower."""


def _make_env(suite: Suite, task: str, camera: Camera | None, width: int) -> TaskEnv:
    """One environment of ``task``; a simulator out of memory (MuJoCo raises ``ValueError:
    ... Could not allocate memory``) becomes one :class:`OutOfMemoryError` naming the
    settings to lower."""
    try:
        return suite.make_env(task, camera)
    except (MemoryError, ValueError) as e:
        if not isinstance(e, MemoryError) and "allocate memory" not in str(e).lower():
            raise
        cause = " ".join(str(e).split()) or type(e).__name__
        raise OutOfMemoryError(
            f"--lockstep: out of memory creating the {width} environments of {task} ({cause});"
            " lower --lockstep or --workers (each worker holds --lockstep environments)"
        ) from None


def _task_instruction(task: str, settings: EvalSettings, episode: int) -> str:
    if settings.instruction is not None:
        return settings.instruction
    phrasings = get_suite(settings.suite).instructions(task, settings.instructions)
    return phrasings[episode % len(phrasings)]


def _latency_steps(settings: EvalSettings, rng: np.random.Generator, control_hz: float) -> int:
    if settings.latency == "none":
        return 0
    if settings.latency == "measured":
        ms = float(rng.choice(settings.latency_samples_ms))
    else:
        ms = float(settings.latency)
    return max(0, math.ceil(ms * 1e-3 * control_hz - 1e-9))


def _episode_noise(policy: Any, mode: str, seeds: list[int]) -> Any:
    """Per-episode sampler noise ``[E, K, D]`` for ``--noise episode|zero``; None for fresh."""
    if mode == "fresh" or isinstance(policy, ExpertPolicy):
        return None
    import torch

    p = policy.policy
    shape = (len(seeds), p.num_knots, p.action_dim)
    if mode == "zero":
        return torch.zeros(shape, device=p.device)
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    z = torch.stack([torch.randn(shape[1:], generator=g) for g in gens])
    return z.to(p.device)


#: Control steps between the recorded hand positions of an episode's path (multimodal tasks).
PATH_EVERY = 5
#: Episodes per task whose hand paths are kept (for the plot of paths seen from above): a
#: bounded sample, so a result JSON stays a summary (20 made the multimodal rows 350 kB each).
PATHS_KEPT = 4


class _ModeRecorder:
    """Per-episode route labels (:class:`~elasticflow.benchmark.multimodal.ModeTracker`) and
    hand paths (x, y every :data:`PATH_EVERY` steps, m) of one wave of a multimodal task; a
    no-op for any other task."""

    def __init__(self, task: str, states: npt.NDArray[np.float64], keep_paths: list[bool]):
        from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS, ModeTracker

        self.on = task in MULTIMODAL_TASKS
        self.trackers = [ModeTracker(task) for _ in states] if self.on else []
        self.keep = keep_paths
        self.paths: list[list[list[float]]] = [[] for _ in states]
        for i, s in enumerate(states):
            self.step(i, 0, s)

    def step(self, i: int, k: int, state: npt.NDArray[np.float64]) -> None:
        if not self.on:
            return
        self.trackers[i].update(state)
        if self.keep[i] and k % PATH_EVERY == 0:
            self.paths[i].append([round(float(state[0]), 4), round(float(state[1]), 4)])

    def result(self) -> dict[str, Any]:
        if not self.on:
            return {}
        paths = [p for p, keep in zip(self.paths, self.keep, strict=True) if keep]
        return {"mode": [t.mode for t in self.trackers], "paths": paths}


def run_task(
    task: str,
    settings: EvalSettings,
    policy: Any | None = None,
    progress: Callable[[int], object] | None = None,
) -> dict[str, Any]:
    """Runs ``settings.episodes`` episodes of ``task``, ``settings.lockstep`` at a time in
    lockstep (their planning requests batched), reusing that many environments; returns raw
    per-episode results: ``success`` [E] bool, ``steps`` [E], ``jerk`` [E], ``jerk_ee`` [E],
    ``horizon_s`` (every chunk's T), ``underruns``, ``dropped``; for a multimodal task also
    ``mode`` [E] (the route each episode took, or ``"blocked"``), ``paths`` (the hand's x, y of
    the first :data:`PATHS_KEPT` episodes) and, with ``settings.coverage``, ``coverage_modes``
    (the routes of that many rollouts from one initial state, ``"failed"`` for an unsuccessful
    one). ``progress(n)`` is called as episodes finish (``n`` of them; ``settings.episodes`` in
    all)."""
    policy = policy if policy is not None else _WORKER["policy"]
    suite = get_suite(settings.suite)
    width = max(1, min(settings.lockstep, settings.episodes))
    own = policy is _WORKER.get("policy")
    cam = getattr(policy, "camera", None)
    envs = (
        _envs(suite, task, width, cam) if own
        else [_make_env(suite, task, cam, width) for _ in range(width)]
    )  # fmt: skip
    horizon_count = len(getattr(policy, "horizons", []))
    out: dict[str, Any] = {"task": task, "group": suite.group_of(task), "success": [],
                           "steps": [], "jerk": [], "jerk_ee": [], "underruns": 0,
                           "dropped": 0}  # fmt: skip
    for first in range(0, settings.episodes, width):
        episodes = list(range(first, min(settings.episodes, first + width)))
        wave = _run_wave(task, settings, policy, envs[: len(episodes)], episodes, progress)
        for key in ("success", "steps", "jerk", "jerk_ee", "mode", "paths"):
            if key in wave:
                out.setdefault(key, []).extend(wave[key])
        out["underruns"] += wave["underruns"]
        out["dropped"] += wave["dropped"]
    if "mode" in out and settings.coverage > 0:
        # conditional coverage: rollouts from episode 0's initial state, each its own noise
        modes = []
        for first in range(0, settings.coverage, width):
            episodes = list(range(first, min(settings.coverage, first + width)))
            wave = _run_wave(task, settings, policy, envs[: len(episodes)], episodes,
                             same_state=True)  # fmt: skip
            modes += [m if ok else "failed" for m, ok in zip(wave["mode"], wave["success"],
                                                              strict=True)]  # fmt: skip
        out["coverage_modes"] = modes
    if not own:
        for env in envs:
            env.close()
    out["horizon_s"] = list(getattr(policy, "horizons", [])[horizon_count:])
    return out


def _replan_blend(policy: Any, settings: EvalSettings) -> tuple[int, int]:
    """The replanning interval and blend steps a wave runs at: the settings', else the
    policy's operating point; a scripted expert acts at every step without blending."""
    if isinstance(policy, ExpertPolicy):
        return 1, 0
    op_replan, op_blend, _ = operating_point(policy)
    replan = op_replan if settings.replan_every is None else settings.replan_every
    blend = op_blend if settings.blend_steps is None else settings.blend_steps
    return replan, blend


def _wave_seeds(
    task: str, settings: EvalSettings, episodes: list[int], same_state: bool
) -> tuple[list[int], list[int]]:
    """``(initial-state seeds, noise seeds)`` of a wave: an episode's own seed also seeds its
    noise, latency and shove, except in coverage rollouts (``same_state``), which share
    episode 0's initial state and each draw their own noise."""
    suite = get_suite(settings.suite)
    seeds = [suite.initial_state(settings.seed + EVAL_SEED_OFFSET, task, 0 if same_state else e)
             for e in episodes]  # fmt: skip
    noise_seeds = [_noise_seed(settings, task, e) for e in episodes]
    if not same_state:
        # Meta-World: an episode's own seed also seeds its noise (as before the suite protocol)
        return seeds, seeds if settings.suite == "metaworld" else noise_seeds
    return seeds, [_noise_seed(settings, task, e, NOISE_SEED_OFFSET + 1) for e in episodes]


def _noise_seed(settings: EvalSettings, task: str, episode: int, offset: int = 0) -> int:
    """A seed for episode ``episode`` of ``task`` from the evaluation's ``seed`` (Meta-World's
    :func:`~elasticflow.benchmark.metaworld.task_seed`; elsewhere a hash of the task name),
    independent of the order tasks run in."""
    if settings.suite == "metaworld":
        return task_seed(settings.seed + offset, task, episode)
    import zlib

    index = zlib.crc32(task.encode())
    return ((settings.seed + offset + EVAL_SEED_OFFSET) * 1_000_003 + index * 10_007
            + episode) % (2**31 - 1)  # fmt: skip


def _plan(
    policy: Any,
    task: str,
    envs: list[TaskEnv],
    req: list[int],
    results: list[StepResult],
    instr: list[str],
    noise: Any,
) -> list[npt.NDArray[np.float32]]:
    """The chunks of the requesting episodes ``req``; a pixel policy also sees each one's
    frame, rendered now; an expert also gets the environments."""
    if isinstance(policy, ExpertPolicy):
        states = np.stack([results[i].state for i in req])
        return policy.plan([task] * len(req), states, [instr[i] for i in req],
                           envs=[envs[i] for i in req])  # fmt: skip
    frames = None
    if getattr(policy, "camera", None) is not None:
        frames = np.stack([envs[i].frames() for i in req])
    keys = policy.state_keys
    states = np.stack([policy_state(results[i].obs or {}, keys) for i in req])
    rows: list[npt.NDArray[np.float32]] = policy.plan(
        [task] * len(req), states, [instr[i] for i in req], noise, frames
    )
    return rows


def _run_wave(
    task: str,
    settings: EvalSettings,
    policy: Any,
    envs: list[TaskEnv],
    episodes: list[int],
    progress: Callable[[int], object] | None = None,
    same_state: bool = False,
) -> dict[str, Any]:
    """One lockstep wave of ``episodes``; ``same_state``: every episode starts from episode
    0's initial state (with its own noise: conditional coverage)."""
    from elasticflow._core import ActionScheduler, JerkAccumulator

    done = progress or (lambda n: None)
    suite = get_suite(settings.suite)
    hz, adim = suite.control_hz, suite.action_dim
    max_steps = suite.max_steps(task) if settings.max_steps is None else settings.max_steps

    n = len(episodes)
    seeds, noise_seeds = _wave_seeds(task, settings, episodes, same_state)
    rngs = [np.random.default_rng(s) for s in noise_seeds]
    results = [env.reset(s) for env, s in zip(envs, seeds, strict=True)]
    states = np.stack([r.state for r in results])
    instr = [_task_instruction(task, settings, 0 if same_state else e) for e in episodes]
    recorder = _ModeRecorder(task, states, [not same_state and e < PATHS_KEPT for e in episodes])
    z = _episode_noise(policy, settings.noise, noise_seeds)
    if z is None and not isinstance(policy, ExpertPolicy):
        # Fresh noise comes from a generator seeded by the wave itself, so a task's result does
        # not depend on which worker runs it or on what that worker ran before.
        offset = NOISE_SEED_OFFSET + (1 if same_state else 0)
        policy.policy.generator.manual_seed(_noise_seed(settings, task, episodes[0], offset))
    replan, blend = _replan_blend(policy, settings)
    scheds = [ActionScheduler(adim, SCHEDULER_CAPACITY, hz, blend) for _ in range(n)]
    for s in scheds:
        s.set_hold_action(_hold_action(suite))
    jerk_a = [JerkAccumulator(adim, 1.0 / hz) for _ in range(n)]
    jerk_x = [JerkAccumulator(3, 1.0 / hz) for _ in range(n)]
    perturb_step = suite.perturb_step(task) if settings.perturb else -1
    success = np.zeros(n, dtype=bool)
    steps = np.full(n, max_steps)
    active = list(range(n))
    next_request = np.zeros(n, dtype=np.int64)
    busy = np.zeros(n, dtype=bool)
    pending: list[tuple[int, int, npt.NDArray[np.float32], int]] = []  # arrive, env, rows, obs
    action = np.zeros(adim, dtype=np.float32)
    for k in range(max_steps):
        pending = _deliver(pending, k, scheds, busy, hz)
        req = [i for i in active if not busy[i] and k >= next_request[i]]
        if req:
            noise = z[req] if z is not None else None
            plans = _plan(policy, task, envs, req, results, instr, noise)
            for i, rows in zip(req, plans, strict=True):
                lat = _latency_steps(settings, rngs[i], hz)
                next_request[i] = k + replan
                if lat == 0:
                    scheds[i].submit(rows, k / hz)
                else:
                    busy[i] = True
                    pending.append((k + lat, i, rows, k))
        still = []
        for i in active:
            scheds[i].pop_into((k + 0.5) / hz, action)
            a = np.clip(action, -1.0, 1.0)
            jerk_a[i].push(a)
            if k == perturb_step:
                envs[i].perturb(rngs[i], PERTURB_M)
            r = envs[i].step(a)
            results[i] = r
            recorder.step(i, k + 1, r.state)
            jerk_x[i].push(envs[i].ee_position(r))
            if r.success:
                success[i] = True
                steps[i] = k + 1
                done(1)
            else:
                still.append(i)
        active = still
        if not active:
            break
    done(len(active))  # the episodes that ran to the step limit

    def value(acc: Any) -> float:
        v = acc.value
        return float(v) if v is not None else float("nan")

    stats = [s.stats() for s in scheds]
    return {
        "success": success.tolist(),
        "steps": steps.tolist(),
        "jerk": [value(j) for j in jerk_a],
        "jerk_ee": [value(j) for j in jerk_x],
        "underruns": int(sum(s["underruns"] for s in stats)),
        "dropped": int(sum(s["dropped"] for s in stats)),
        **recorder.result(),
    }


def _deliver(
    pending: list[tuple[int, int, npt.NDArray[np.float32], int]],
    k: int,
    scheds: list[Any],
    busy: npt.NDArray[np.bool_],
    hz: float,
) -> list[tuple[int, int, npt.NDArray[np.float32], int]]:
    """Submits the chunks due at step ``k`` (``(arrive, env, rows, obs_step)``), stamped with
    their observation's time, and frees their episodes; returns those still in flight."""
    keep = []
    for item in pending:
        arrive, i, rows, obs_step = item
        if arrive <= k:
            scheds[i].submit(rows, obs_step / hz)
            busy[i] = False
        else:
            keep.append(item)
    return keep


def _hold_action(suite: Suite) -> npt.NDArray[np.float32]:
    """What the scheduler holds before the first chunk arrives: no motion (on LIBERO with the
    gripper open, as the settling steps hold it)."""
    hold = np.zeros(suite.action_dim, dtype=np.float32)
    if suite.name == "libero":
        hold[-1] = -1.0
    return hold


def _run_task_worker(task: str) -> dict[str, Any]:
    q = _WORKER.get("progress")
    return run_task(task, _WORKER["settings"], progress=None if q is None else q.put)


# ------------------------------------------------------------------------------------------
# Aggregation, plot, CLI
# ------------------------------------------------------------------------------------------
def _nanmean(x: Sequence[float]) -> float | None:
    a = np.asarray(x, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


def _mode_summary(r: dict[str, Any]) -> dict[str, Any]:
    """A multimodal task's route figures (:func:`~elasticflow.benchmark.multimodal.mode_metrics`:
    success, mode fractions among successes, normalised entropy, blocked rate), its
    conditional coverage (the routes of rollouts from one initial state, the successful ones'
    distinct routes counted) and the kept hand paths with their labels; nothing for any other
    task."""
    if "mode" not in r:
        return {}
    from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS, mode_metrics

    modes = MULTIMODAL_TASKS[r["task"]].modes
    out: dict[str, Any] = {"modes": mode_metrics(list(r["mode"]), list(r["success"]), modes)}
    if "coverage_modes" in r:
        seen = sorted({m for m in r["coverage_modes"] if m in modes})
        out["coverage"] = {"rollouts": len(r["coverage_modes"]), "modes_seen": len(seen),
                           "seen": seen, "routes": list(r["coverage_modes"])}  # fmt: skip
    # the paths are those of the first PATHS_KEPT episodes
    kept = zip(r["mode"], r["success"], r["paths"], strict=False)
    out["paths"] = [{"mode": m, "success": bool(ok), "xy": p} for m, ok, p in kept]
    return out


def summarize(raw: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-task, per-group and mean figures from :func:`run_task` results."""
    tasks: dict[str, dict[str, Any]] = {}
    for r in sorted(raw, key=lambda r: str(r["task"])):
        succ = np.asarray(r["success"], dtype=bool)
        steps = np.asarray(r["steps"])
        h = r["horizon_s"]
        tasks[r["task"]] = {
            "success_rate": float(succ.mean()),
            "episodes": int(succ.size),
            "jerk": _nanmean(r["jerk"]),
            "jerk_ee": _nanmean(r["jerk_ee"]),
            "steps_mean": float(steps[succ].mean()) if succ.any() else None,
            "group": r["group"],
            "horizon_s_mean": float(np.mean(h)) if h else None,
            "underruns": r["underruns"],
            "dropped": r["dropped"],
            **_mode_summary(r),
        }
    groups = {}
    for g in _group_order(tasks):
        members = [t for t, v in tasks.items() if v["group"] == g]
        if members:
            groups[g] = {
                "success_rate": float(np.mean([tasks[t]["success_rate"] for t in members])),
                "tasks": len(members),
            }
    return {
        "tasks": tasks,
        "groups": groups,
        "mean_success": float(np.mean([v["success_rate"] for v in tasks.values()])),
        "jerk_mean": _nanmean([v["jerk"] for v in tasks.values() if v["jerk"] is not None]),
        "jerk_ee_mean": _nanmean(
            [v["jerk_ee"] for v in tasks.values() if v["jerk_ee"] is not None]
        ),
    }


def _group_order(tasks: dict[str, dict[str, Any]]) -> list[str]:
    """The tasks' groups: Meta-World's in :data:`~elasticflow.benchmark.metaworld.GROUPS`
    order, any other suite's (LIBERO: its suites) sorted."""
    present = {v["group"] for v in tasks.values()}
    return [g for g in GROUPS if g in present] + sorted(present - set(GROUPS))


def plot(result: dict[str, Any], path: Path, title: str) -> None:
    """Per-task success bars, coloured by horizon group, with the group means."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = result["tasks"]
    groups = _group_order(tasks)
    palette = ["#4C72B0", "#DD8452", "#55A868", "#C44E52", "#8172B2", "#937860", "#DA8BC3"]
    colors = {g: palette[i % len(palette)] for i, g in enumerate(groups)}
    order = sorted(tasks, key=lambda t: (groups.index(tasks[t]["group"]), t))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.28 * len(order) + 2), 4.2))
    x = np.arange(len(order))
    ax.bar(x, [100 * tasks[t]["success_rate"] for t in order],
           color=[colors[tasks[t]["group"]] for t in order])  # fmt: skip
    for g, v in result["groups"].items():
        ax.axhline(100 * v["success_rate"], color=colors[g], ls="--", lw=1,
                   label=f"{g} mean {100 * v['success_rate']:.1f}%")  # fmt: skip
    labels = [_short_name(t) for t in order]
    ax.set_xticks(x, labels, rotation=90, fontsize=7)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{title}: mean {100 * result['mean_success']:.1f}%", fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    data = png_bytes(fig)
    plt.close(fig)
    write_output(path, data, "--plot")


def _short_name(task: str) -> str:
    """A task's bar label: Meta-World's without ``-v3``; LIBERO's without its suite, cut to
    40 characters."""
    name = task.removesuffix("-v3").rpartition("/")[2]
    return name if len(name) <= 40 else name[:39] + "~"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="elasticflow eval",
        description="Closed-loop evaluation of a policy on Meta-World or LIBERO (simulated time).",
    )
    count = {"check": check_count}
    p.add_argument(
        "--model", required=True,
        help="checkpoint path, 'default' or a shipped model's name ("
        + ", ".join(SHIPPED) + "),"
        " 'expert' or 'expert:STRATEGY' (a multimodal task's scripted strategy, or average),"
        " 'lerobot:PATH' (a policy LeRobot trained: its pretrained_model folder; run in the"
        " LeRobot environment)",
    )  # fmt: skip
    p.add_argument("--suite", default="metaworld", choices=list(SUITES))
    p.add_argument(
        "--tasks", default=None,
        help="Meta-World: mt10 | mt50 (default) | multimodal | NAME[,NAME...]; LIBERO: a suite"
        " (libero_object (default), libero_spatial, libero_goal, libero_10, libero_90, the PRO"
        " suites <suite>_lan|_object|_swap|_task), SUITE/NAME or SUITE/INDEX, comma-separated",
    )  # fmt: skip
    add_option(p, "--episodes", 20, "episodes per task", **count, low=1, high=100_000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--instruction", default=None, help="one instruction for every episode")
    p.add_argument("--instructions", default="train", choices=["train", "paraphrase"])
    add_option(p, "--nfe", None, "network evaluations per chunk")
    add_option(
        p,
        "--guidance-scale",
        None,
        "guidance scale (1 = none; default: the model's operating point)",
    )
    add_option(p, "--horizon", None, "force the control horizon T, s")
    p.add_argument(
        "--horizon-mismatch",
        action="store_true",
        help="ablation: shortest T on long-group tasks, longest on short-group tasks",
    )
    p.add_argument("--latency", default="none", help="none | measured | MILLISECONDS")
    p.add_argument("--perturb", action="store_true", help="displace the object once mid-episode")
    add_option(
        p,
        "--replan-every",
        None,
        "control steps between requests (default: the model's operating point)",
    )
    add_option(p, "--blend-steps", None, "scheduler cross-fade steps (default: the model's"
               " operating point)", **count, low=0, high=SCHEDULER_CAPACITY)  # fmt: skip
    add_option(p, "--latency-calls", 200, "calls timed for latency", **count, low=1,
               high=MAX_LATENCY_CALLS)  # fmt: skip
    p.add_argument(
        "--noise",
        default="fresh",
        choices=["fresh", "episode", "zero"],
        help="sampler noise: a new draw per chunk, one draw per episode, or zero",
    )
    add_option(p, "--lockstep", 5, "episodes of a task run side by side", **count, low=1,
               high=1000)  # fmt: skip
    add_option(p, "--coverage", 0, "multimodal tasks: rollouts from one initial state with"
               " different sampler noise, their routes counted (0: none)", **count, low=0,
               high=10_000)  # fmt: skip
    add_option(p, "--workers", 0, "processes (0: number of cores)")
    p.add_argument(
        "--null-language",
        action="store_true",
        help="condition on the learned null instruction instead of the task's",
    )
    p.add_argument("--json", required=True, help="output JSON")
    p.add_argument("--plot", default=None, help="output PNG (per-task bar chart)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing --json / --plot written by elasticflow")  # fmt: skip
    p.add_argument("--name", default=None, help="label for plots and tables")
    return p


def _validate(args: argparse.Namespace) -> None:
    """Checks what argparse cannot, and the output paths, before any work."""
    distinct_outputs([("--json", args.json), ("--plot", args.plot)])
    from elasticflow.shipped import shipped_checkpoint

    expert = args.model == "expert" or args.model.startswith("expert:")
    model = None if expert else shipped_checkpoint(args.model) or args.model
    if args.model.startswith("lerobot:"):
        model = args.model.removeprefix("lerobot:")
        if not Path(model, "config.json").is_file():
            raise ValueError(f"--model: lerobot:{model}: no LeRobot config.json in {model}")
        if args.noise != "fresh":
            raise ValueError("--noise: a LeRobot policy draws its own noise; use fresh")
    check_output("--json", args.json, inputs=[model], overwrite=args.overwrite)
    if args.plot is not None:
        check_output("--plot", args.plot, inputs=[model], overwrite=args.overwrite)
    if args.horizon_mismatch and args.horizon is not None:
        raise ValueError("--horizon-mismatch: chooses T itself; drop --horizon")
    if args.latency not in ("none", "measured"):
        try:
            ms = float(args.latency)
        except ValueError:
            raise ValueError(
                f"--latency: must be 'none', 'measured' or milliseconds, got {args.latency!r}"
            ) from None
        check_float("--latency", ms, low=0.0, high=MAX_LATENCY_MS)
    if args.instruction is not None:
        check_instruction("--instruction", args.instruction)


def _settings(args: argparse.Namespace) -> EvalSettings:
    """The :class:`EvalSettings` of the parsed command line (latency samples come later)."""
    return EvalSettings(
        model=args.model,
        suite=args.suite,
        episodes=args.episodes,
        seed=args.seed,
        nfe=args.nfe,
        guidance_scale=args.guidance_scale,
        horizon_s=args.horizon,
        horizon_mismatch=args.horizon_mismatch,
        instruction=args.instruction,
        instructions=args.instructions,
        latency=args.latency,
        perturb=args.perturb,
        replan_every=args.replan_every,
        blend_steps=args.blend_steps,
        lockstep=args.lockstep,
        noise=args.noise,
        coverage=args.coverage,
        null_language=args.null_language,
    )


def _measure_latency(
    policy: Any, tasks: list[str], settings: EvalSettings, calls: int
) -> dict[str, Any]:
    """The learned policy's batch-1 latency (ms: p50, p99, mean over ``calls`` calls) on the
    first task's first state (and, for a pixel policy, its rendered frame: the render itself
    is not timed); stores the samples in ``settings.latency_samples_ms``. The expert has none
    (every figure ``None``)."""
    suite = get_suite(settings.suite)
    env = suite.make_env(tasks[0], None if isinstance(policy, ExpertPolicy) else policy.camera)
    try:
        first = env.reset(suite.initial_state(settings.seed + EVAL_SEED_OFFSET, tasks[0], 0))
        check_state_size(policy, first, tasks[0])
        if isinstance(policy, ExpertPolicy):
            return {"p50": None, "p99": None, "mean": None, "calls": 0}
        frames = env.frames()[None] if policy.camera is not None else None
        text = _task_instruction(tasks[0], settings, 0)
        inputs = policy_state(first.obs or {}, policy.state_keys)
        ms = policy.policy.measure_latency(inputs, text, calls=calls, images=frames)
    finally:
        env.close()
    settings.latency_samples_ms = ms.tolist()
    return {
        "p50": float(np.percentile(ms, 50)),
        "p99": float(np.percentile(ms, 99)),
        "mean": float(ms.mean()),
        "calls": int(ms.size),
        "threads": 1,
        "batch": 1,
        "device": "cpu",
    }


@contextmanager
def _sigint_ignored() -> Iterator[None]:
    """SIGINT ignored while the block runs (on the main thread; elsewhere a no-op): processes
    started in it inherit the ignored signal from their first instruction on."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _run_tasks(
    tasks: list[str], settings: EvalSettings, workers: int, name: str
) -> list[dict[str, Any]]:
    """:func:`run_task` results of every task: in this process with one worker, else in a pool
    of ``workers`` spawned processes (in completion order), with a progress bar (stderr) that
    advances per finished episode. On Ctrl-C the bar is closed and the workers terminated
    before the ``KeyboardInterrupt`` goes on (``elasticflow`` reports it in one line)."""
    from tqdm import tqdm

    raw: list[dict[str, Any]] = []
    bar = tqdm(total=len(tasks) * settings.episodes, desc=f"eval {name}", unit="episode")

    def finished(r: dict[str, Any]) -> None:
        raw.append(r)
        rate = 100 * np.mean(np.concatenate([x["success"] for x in raw]))
        bar.set_postfix(tasks=f"{len(raw)}/{len(tasks)}", success=f"{rate:.1f}%")

    try:
        if workers == 1:
            _setup_worker(settings)
            for t in tasks:
                finished(run_task(t, settings, progress=bar.update))
        else:
            ctx = mp.get_context("spawn")
            reports = ctx.Queue()
            with _sigint_ignored():  # the workers start with SIGINT ignored
                pool = ctx.Pool(workers, initializer=_init_worker, initargs=(settings, reports))
            with pool:
                results = pool.imap_unordered(_run_task_worker, tasks)
                while len(raw) < len(tasks):
                    try:
                        finished(results.next(timeout=0.2))
                    except mp.TimeoutError:
                        pass
                    _drain(reports, bar)
                _drain(reports, bar)
            reports.close()
    finally:
        bar.close()
    return raw


def _drain(reports: Any, bar: Any) -> None:
    """Advances ``bar`` by the episodes the workers reported finished."""
    n = 0
    try:
        while True:
            n += int(reports.get_nowait())
    except queue.Empty:
        pass
    if n:
        bar.update(n)


def _run_config(
    args: argparse.Namespace, argv: list[str] | None, policy: Any, latency: dict[str, Any]
) -> dict[str, Any]:
    """The output's ``config``: the options (less the output paths), the policy's description,
    the measured p50 latency in control steps, and the command line."""
    cfg = {k: v for k, v in vars(args).items() if k not in ("json", "plot")}
    cfg.update(policy.describe())
    hz = get_suite(args.suite).control_hz
    cfg["latency_steps_p50"] = (
        math.ceil(latency["p50"] * 1e-3 * hz - 1e-9)
        if args.latency == "measured" and latency["p50"] is not None
        else None
    )
    given = list(sys.argv[2:] if argv is None else argv)
    for flag, value in (("--replan-every", args.replan_every), ("--blend-steps", args.blend_steps),
                        ("--guidance-scale", args.guidance_scale)):  # fmt: skip
        if value is not None and not any(a == flag or a.startswith(flag + "=") for a in given):
            given += [flag, f"{value:g}" if isinstance(value, float) else str(value)]
    cfg["command"] = "elasticflow eval " + " ".join(given)
    return cfg


def _write_outputs(result: dict[str, Any], args: argparse.Namespace, name: str) -> None:
    """Writes the ``--json`` file and, when asked for, the ``--plot`` PNG."""
    write_output(Path(args.json), report_text(result, "eval"), "--json")
    if args.plot:
        plot(result, Path(args.plot), name)


def _print_summary(result: dict[str, Any], args: argparse.Namespace, name: str, tasks: int) -> None:
    """Prints the one-line summary: mean and group success, jerk, latency, time, output."""
    g = "  ".join(f"{k} {100 * v['success_rate']:.1f}%" for k, v in result["groups"].items())
    latency = result["latency_ms"]
    lat = ""
    if latency["p50"] is not None:
        lat = f"latency p50 {latency['p50']:.2f} ms p99 {latency['p99']:.2f} ms"
    print(
        f"{name}: mean success {100 * result['mean_success']:.1f}% over {tasks} tasks x "
        f"{args.episodes} episodes ({g}); jerk {result['jerk_mean']:.4g}; {lat}; "
        f"{result['seconds']:.0f} s -> {Path(args.json)}"
    )
    for task, v in result["tasks"].items():
        if "modes" in v:
            print("  " + _mode_line(task, v))


def _mode_line(task: str, v: dict[str, Any]) -> str:
    """One multimodal task's routes: success, mode fractions among successes, entropy,
    blocked rate, coverage."""
    m = v["modes"]
    frac = ", ".join(f"{k} {f:.2f}" for k, f in m["fractions"].items())
    line = (f"{task:24s} success {100 * m['success_rate']:5.1f}%  modes {frac}  entropy"
            f" {m['entropy']:.2f}  blocked {100 * m['blocked_rate']:.0f}%")  # fmt: skip
    if "coverage" in v:
        c = v["coverage"]
        line += f"  coverage {c['modes_seen']} of {len(m['fractions'])} in {c['rollouts']}"
    return line


def main(argv: list[str] | None = None) -> int:
    """``elasticflow eval ...``; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        _validate(args)
        suite = get_suite(args.suite)
        if suite.name == "metaworld":
            require_metaworld()
        else:
            from elasticflow.benchmark.libero import require_libero

            require_libero()
        tasks = suite.resolve_tasks(args.tasks or suite.default_tasks)
        args.tasks = args.tasks or suite.default_tasks
        settings = _settings(args)
        if args.perturb:
            suite.perturb_step(tasks[0])  # a suite without disturbances refuses here
        _task_instruction(tasks[0], settings, 0)  # and one without the phrasings asked for
        import torch

        torch.set_num_threads(1)
        policy = make_policy(settings)  # loads and checks the model before any episode
        check_model(policy)
        check_expert(policy, tasks)
        resolve_operating_point(args, settings, policy)
    except (ValueError, ImportError, FileNotFoundError) as e:
        print(f"elasticflow eval: {e}", file=sys.stderr)
        return 2
    name = args.name or Path(args.model).stem
    w = "" if args.guidance_scale is None else f", w = {args.guidance_scale:g}"
    print(f"eval {name}: replan every {settings.replan_every} steps, blend "
          f"{settings.blend_steps} steps{w}", file=sys.stderr)  # fmt: skip
    t0 = time.perf_counter()
    try:  # also checks the policy's state size on the first task's observation
        latency = _measure_latency(policy, tasks, settings, args.latency_calls)
    except ValueError as e:
        print(f"elasticflow eval: {e}", file=sys.stderr)
        return 2
    workers = min(args.workers or os.cpu_count() or 1, len(tasks))
    try:
        result = summarize(_run_tasks(tasks, settings, workers, name))
    except OutOfMemoryError as e:
        print(f"elasticflow eval: {e}", file=sys.stderr)
        return 2
    result["latency_ms"] = latency
    result["seconds"] = time.perf_counter() - t0
    result["config"] = _run_config(args, argv, policy, latency)
    try:
        _write_outputs(result, args, name)
    except (ValueError, OSError) as e:
        print(f"elasticflow eval: {e}", file=sys.stderr)
        return 2
    _print_summary(result, args, name, len(tasks))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
