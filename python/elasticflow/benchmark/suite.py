"""The benchmark-suite protocol: what evaluation, data recording and the runner talk to.

A *suite* (Meta-World, LIBERO) lists its tasks, their instructions and horizon groups, and makes
*task environments*; a task environment resets to one initial state, steps one action in robot
units, says whether the task succeeded, and renders its camera on request (docs/design.md
section 8c, after robomimic's ``EnvBase`` and LeRobot's environment factory). One module per
suite implements it: :mod:`~elasticflow.benchmark.metaworld` and
:mod:`~elasticflow.benchmark.libero`; :func:`elasticflow.benchmark.suites.get_suite` returns
either by name, so
``elasticflow eval --suite NAME`` serves both without branching on the suite.

Observations are dictionaries of named float vectors, keyed as the suite's demonstration files
name them (``obs/<key>``): a policy's state is the concatenation of its training state keys
(``train.state_keys``) in that order (:func:`policy_state`), so whatever a policy was trained on
is what it is fed in closed loop.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from elasticflow.config import Camera

__all__ = ["StepResult", "Suite", "TaskEnv", "policy_state"]

Obs = Mapping[str, npt.NDArray[np.float64]]


@dataclass
class StepResult:
    """One control step of a task environment.

    ``state``: the suite's full state vector (float64; Meta-World's 39-D observation, LIBERO's
    concatenated observation keys); ``obs``: the named parts a policy's state keys select;
    ``success``: the environment's own success check; ``reward``: the environment's reward.
    """

    state: npt.NDArray[np.float64]
    success: bool
    reward: float = 0.0
    obs: Obs | None = None


class TaskEnv(Protocol):
    """One task of a suite, in its simulator."""

    #: the task's name in its suite (``"reach-v3"``, ``"libero_object/pick_up_the_..."``)
    task: str
    #: steps an episode may take before :meth:`step` refuses
    max_steps: int

    def reset(self, initial: int) -> StepResult:
        """Resets to initial state ``initial`` (:meth:`Suite.initial_state`); returns the
        first observation (after any settling steps the suite's protocol runs)."""
        ...

    def step(self, action: npt.ArrayLike) -> StepResult:
        """Applies one action (robot units, clipped to ``[-1, 1]``) for one control step."""
        ...

    def render(self) -> npt.NDArray[np.uint8]:
        """The (first) camera's RGB frame ``[H, W, 3]`` uint8 of the current state, upright."""
        ...

    def frames(self) -> npt.NDArray[np.uint8]:
        """Every view of the camera ``[V, H, W, 3]`` uint8 (:attr:`Camera.views` order), upright:
        what a pixel policy sees."""
        ...

    def perturb(self, rng: np.random.Generator, distance_m: float = 0.04) -> str:
        """Displaces the main object (or shoves the arm) once; returns what moved."""
        ...

    def ee_position(self, result: StepResult) -> npt.NDArray[np.float64]:
        """The end effector's position (m, ``[3]``) in ``result``: the jerk of the path."""
        ...

    def close(self) -> None: ...


class Suite(Protocol):
    """A benchmark: its tasks and how to make their environments."""

    name: str
    #: control rate of every task (Hz)
    control_hz: float
    #: action size (robot units, each entry in ``[-1, 1]``)
    action_dim: int
    #: the horizon groups, in the order reports list them
    groups: tuple[str, ...]
    #: the task list ``--tasks`` means by default
    default_tasks: str

    def resolve_tasks(self, spec: str) -> list[str]:
        """A ``--tasks`` value -> the validated task list (ValueError names a bad entry)."""
        ...

    def group_of(self, task: str) -> str: ...

    def instructions(self, task: str, split: str) -> Sequence[str]:
        """The task's instructions (``"train"``: what demonstrations carry, ``"paraphrase"``:
        held-out wordings)."""
        ...

    def make_env(self, task: str, camera: Camera | None = None) -> TaskEnv: ...

    def image_keys(self, camera: Camera, lerobot: bool = False) -> list[str]:
        """The observation keys the frames of ``camera``'s views are stored under in this
        suite's demonstration files (a pixel policy's ``image_keys``), in view order;
        ``lerobot``: their names in the suite's LeRobot datasets."""
        ...

    def initial_state(self, seed: int, task: str, episode: int) -> int:
        """Which initial state episode ``episode`` of an evaluation with ``seed`` starts from
        (:meth:`TaskEnv.reset`'s argument)."""
        ...

    def max_steps(self, task: str) -> int:
        """The step limit of one evaluation episode of ``task``."""
        ...

    def perturb_step(self, task: str) -> int:
        """The step at which ``--perturb`` disturbs an episode of ``task``."""
        ...

    def check_model(self, path: str, action_dim: int, state_dim: int, keys: Sequence[str]) -> None:
        """Raises ValueError when a policy with these sizes and state keys cannot run here."""
        ...


def policy_state(obs: Obs, keys: Sequence[str], where: str = "policy") -> npt.NDArray[np.float64]:
    """The policy's state: ``obs[k]`` for ``k`` in ``keys``, concatenated (float64 ``[S]``).

    Raises:
        ValueError: a key the observation does not have (naming the ones it has).
    """
    missing = [k for k in keys if k not in obs]
    if missing:
        raise ValueError(
            f"{where}: state keys {missing} are not in this suite's observation; it has "
            f"{sorted(obs)}"
        )
    parts = [np.asarray(obs[k], dtype=np.float64).reshape(-1) for k in keys]
    return np.concatenate(parts) if parts else np.zeros(0)
