"""The ``Robot`` protocol: what :class:`~elasticflow.deploy.runner.RealtimeRunner` drives.

A robot is anything with these few members (a real arm's driver, or the MuJoCo Meta-World
backend :class:`elasticflow.benchmark.metaworld.MetaWorldRobot`, the tested default):

- ``action_dim``, ``state_dim``: sizes of the action and the observation state vector;
- ``control_hz``: the rate it must be stepped at (``None``: any rate the caller picks);
- ``action_bounds()``: ``(low, high)`` float arrays ``[action_dim]``; every action sent is
  clamped to them first;
- ``reset() -> Observation``, ``observe() -> Observation``, ``act(action)``: one control step
  applies ``action`` (float32 ``[action_dim]``, robot units); ``observe`` reads the state that
  results and, for a pixel policy, the newest frame of each camera (:attr:`Observation.images`);
  a camera slower than the control rate hands the frame it has, never one the tick waits for;
- ``close()``;
- optionally ``outcome() -> dict``: what the robot can tell about the run beyond success, as
  JSON-able values (the runner puts it in :attr:`RunReport.outcome
  <elasticflow.deploy.runner.RunReport>` when the run ends; the Meta-World backend reports the
  route a multimodal episode took).

The runner calls ``act`` and ``observe`` on its control tick, so they must return within a small
part of the control period (a real driver sends a command and reads the latest state; it should
not block on motion).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

__all__ = ["Observation", "Robot", "check_robot", "robot_outcome"]


@dataclass
class Observation:
    """What the robot reports after a step.

    ``state``: float ``[state_dim]`` in robot units (the policy's state input); ``success``: the
    task's own success flag, ``None`` when the robot cannot tell; ``done``: the episode is over
    (e.g. a time limit), the runner stops. ``images``: the newest frame of each camera, uint8
    ``[H, W, 3]`` (as the camera gives it), keyed by the policy's image key
    (``<camera>_image``); ``None`` for a robot without cameras. ``frame_step``: the control
    step the frames show (older than ``state`` when the camera runs slower than the control).
    """

    state: npt.NDArray[np.floating]
    success: bool | None = None
    done: bool = False
    images: Mapping[str, npt.NDArray[np.uint8]] | None = None
    frame_step: int | None = None


@runtime_checkable
class Robot(Protocol):
    """See the module docstring."""

    @property
    def action_dim(self) -> int: ...

    @property
    def state_dim(self) -> int: ...

    @property
    def control_hz(self) -> float | None: ...

    def action_bounds(self) -> tuple[npt.NDArray[np.floating], npt.NDArray[np.floating]]: ...

    def reset(self) -> Observation: ...

    def observe(self) -> Observation: ...

    def act(self, action: npt.NDArray[np.float32]) -> None: ...

    def close(self) -> None: ...


def check_robot(robot: object) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """Checks that ``robot`` follows :class:`Robot`; returns its bounds as float32 arrays.

    Raises:
        TypeError: a member is missing.
        ValueError: bounds of the wrong size, non-finite, or with ``low > high``.
    """
    missing = [
        name
        for name in (
            "action_dim",
            "state_dim",
            "control_hz",
            "action_bounds",
            "reset",
            "observe",
            "act",
            "close",
        )
        if not hasattr(robot, name)
    ]
    if missing:
        raise TypeError(
            f"robot: {type(robot).__name__} does not follow the Robot protocol"
            f" (missing {', '.join(missing)})"
        )
    r: Robot = robot  # type: ignore[assignment]
    low, high = (np.asarray(b, dtype=np.float32).reshape(-1) for b in r.action_bounds())
    d = int(r.action_dim)
    if low.shape != (d,) or high.shape != (d,):
        raise ValueError(
            f"robot: action_bounds() must be two arrays of {d} values,"
            f" got {low.shape}, {high.shape}"
        )
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low <= high)):
        raise ValueError(f"robot: bad action bounds low={low.tolist()} high={high.tolist()}")
    return low, high


def robot_outcome(robot: object) -> dict[str, Any]:
    """``robot.outcome()`` when the robot has one, checked to be a dict with string keys; ``{}``
    when it has none. A robot whose ``outcome()`` fails or returns something else gets
    ``{"error": ...}`` naming what it did: the run's report is never lost to it."""
    fn = getattr(robot, "outcome", None)
    if fn is None:
        return {}
    try:
        out = fn()
    except Exception as e:  # a driver's bug must not cost the report of the run
        return {"error": f"outcome() raised {type(e).__name__}: {e}"}
    if not isinstance(out, dict) or not all(isinstance(k, str) for k in out):
        return {"error": f"outcome() returned {type(out).__name__}, not a dict with str keys"}
    try:  # the report is written as JSON: a value that is not would cost it at the end
        json.dumps(out, allow_nan=True)
    except (TypeError, ValueError) as e:
        return {"error": f"outcome() returned a value that is not JSON: {e}"}
    return dict(out)
