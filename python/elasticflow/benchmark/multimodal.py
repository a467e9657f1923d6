"""Two-route scripted experts on Meta-World, their average, and the route an episode took.

docs/design.md section 8b (issue 20). On each task of :data:`MULTIMODAL_TASKS` two scripted
strategies ("modes") succeed on their own, and on the wall and dial tasks the action averaged
over the two at every state (the conditional mean a regression learns) fails:

- the wall tasks pass the wall low (below its top), on its left (x ~ -0.09) or its right
  (x ~ +0.29); their average heads for the wall's centre (x ~ 0.10) and stalls in front of it
  (each route first lines up with its gap, 4 to 9 cm before the wall, and only then moves
  forward, so the average, lined up with neither, never moves forward; its x converges to the
  centre because the sideways action is never saturated, see ``_lateral``);
- dial-turn pushes the pointer clockwise (from its +x side) or counter-clockwise (from its -x
  side); the average lands on the pointer itself, a centred contact that gives no torque;
- the benign controls (``control=True``) differ in a way that does not matter: their average
  also succeeds.

State layout (39-D, as :mod:`metaworld.policies` parses it): hand xyz ``[0:3]`` (m), gripper
``[3]``, object xyz ``[4:7]`` (m; the puck, the button, the dial's pointer tip, the drawer's
handle), object quaternion ``[7:11]``, a second object ``[11:18]``, the previous frame's 18
values ``[18:36]``, goal xyz ``[36:39]`` (m; zeros on the tasks that hide it). Actions are 4-D
(end-effector delta xyz, gripper), each in ``[-1, 1]``.

Every expert is stateless: its phase is read from the state, so one object serves any number
of episodes and :class:`RouteExpert` / :class:`AverageExpert` have no ``reset()``.
:class:`ModeTracker` keeps per-episode state: make one per episode (or call ``reset()``).

Measured by ``experiments/multimodal_experts.py`` (``docs/multimodal/experts.json``).

Tried and left out: button-press-topdown-wall-v3. Its button box (x within 0.12 m of the
button's x, up to z 0.21, its front face between 3 cm before and 7 cm behind the wall's back
face) is the obstacle the hand must clear, not the wall: for about half of the initial states
(button x < 0.05) it covers the left gap at any height below the wall's top, so a low left
route stalls against it (4 of 10 in a probe); a gap wide enough (x ~ -0.27) makes the routes
asymmetric about the wall, and their average (x ~ 0.01) no longer meets the wall's centre.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

__all__ = [
    "MULTIMODAL_TASKS",
    "AverageExpert",
    "Expert",
    "ModeTracker",
    "RouteExpert",
    "TaskModes",
    "average_expert",
    "dial_angle",
    "mode_metrics",
    "route_expert",
]

Array = npt.NDArray[np.float64]
BLOCKED = "blocked"


@dataclass(frozen=True)
class TaskModes:
    """The modes of one task.

    Attributes:
        modes: the strategy names, in a fixed order (the first is "mode 0").
        control: True for a benign control, where the average of the modes also succeeds.
        note: what the modes are and how :class:`ModeTracker` tells them apart.
    """

    modes: tuple[str, ...]
    control: bool
    note: str


#: Wall geometry (v3 XMLs): the wall's plane y (m), its centre x (m), the route x of each side
#: (m), the height the routes keep (m, below the wall's top).
@dataclass(frozen=True)
class _Wall:
    plane_y: float
    centre_x: float
    left_x: float
    right_x: float
    low_z: float


_WALL = _Wall(plane_y=0.75, centre_x=0.10, left_x=-0.09, right_x=0.29, low_z=0.07)
_BUTTON_WALL = _Wall(plane_y=0.60, centre_x=0.10, left_x=-0.09, right_x=0.29, low_z=0.115)

_LR = ("left", "right")
MULTIMODAL_TASKS: dict[str, TaskModes] = {
    "reach-wall-v3": TaskModes(
        _LR,
        False,
        "hand passes the wall (x in [-0.02, 0.22], y 0.75, z <= 0.12) low on the "
        "left (x -0.09) or right (x 0.29); mode = hand x where it crosses y 0.75",
    ),
    "push-wall-v3": TaskModes(
        _LR,
        False,
        "puck dragged past the wall low on the left or right; mode = puck x where "
        "it crosses y 0.75",
    ),
    "pick-place-wall-v3": TaskModes(
        _LR,
        False,
        "puck carried at z ~0.07 past the wall on the left or right, then up to "
        "the goal; mode = puck x where it crosses y 0.75",
    ),
    "button-press-wall-v3": TaskModes(
        _LR,
        False,
        "hand passes the wall (x in [0, 0.2], y 0.60, z <= 0.15) at button height "
        "on the left or right, then presses; mode = hand x where it crosses y 0.60",
    ),
    "dial-turn-v3": TaskModes(
        ("cw", "ccw"),
        False,
        "pointer pushed from its +x side (clockwise seen from above) or "
        "its -x side (counter-clockwise); mode = sign of the pointer tip's x displacement once "
        "passes 0.35 rad (its centre is read from the goal)",
    ),
    "drawer-close-v3": TaskModes(
        _LR,
        True,
        "handle pushed 4 cm left or right of its centre (the average pushes the "
        "centre); mode = sign of hand x minus handle x when the hand reaches the handle",
    ),
    "reach-v3": TaskModes(
        _LR,
        True,
        "hand reaches via a waypoint 12 cm left or right of the straight line "
        "(at y 0.72); mode = hand x where it crosses y 0.70, against the straight line from "
        "the start (0, 0.6) to the goal",
    ),
}


class Expert(Protocol):
    """The interface of :mod:`metaworld.policies`: ``get_action(state [39]) -> action [4]``."""

    def get_action(self, state: Array) -> Array: ...


def _move(hand: Array, target: Array, p: float) -> Array:
    """P-controller: delta-xyz action [3] in [-1, 1] towards ``target`` (m) from ``hand`` (m)."""
    return np.clip(p * (np.asarray(target, dtype=np.float64) - hand), -1.0, 1.0)


def _action(delta: Array, grip: float) -> Array:
    return np.array([*delta, grip], dtype=np.float64)


def _lateral(err: float, top: float = 1.0) -> float:
    """The x action (in [-top, top]) for an x error ``err`` (m) while heading for a route's side.

    ``top * sign(err) * sqrt(|err| / 0.34)``: odd and strictly increasing over the routes' range
    (|err| <= 0.34 m), never saturated there, so the mean of the two routes' x actions vanishes
    only at the wall's centre, where the average expert then stalls; a saturated P-controller
    would instead leave the average wherever both saturate.
    """
    return float(np.sign(err) * top * min(1.0, math.sqrt(abs(err) / 0.34)))


def _reach_wall(s: Array, side: str) -> Array:
    """Reach-wall: to (x_side, 0.70) low, forward past the wall, then to the goal."""
    w, hand, goal = _WALL, s[0:3], s[36:39]
    xr = w.left_x if side == "left" else w.right_x
    if hand[1] >= 0.79:
        d = _move(hand, goal, 10.0)
    elif abs(hand[0] - xr) > 0.02:
        d = _move(hand, np.array([xr, 0.70, w.low_z]), 10.0)
        d[0] = _lateral(xr - hand[0])
    else:
        d = _move(hand, np.array([xr, 0.82, w.low_z]), 10.0)
    return _action(d, 0.0)


def _carry(hand: Array, obj: Array, goal: Array, xr: float, z: float) -> Array:
    """Hand delta [3] (in [-0.6, 0.6]) that carries a held object (xyz, m) on a wall route:
    beside the wall on the route's side (x ``xr``, y 0.68, height ``z``), past it (y 0.80: the
    arm cannot hold a low z much further out on the right), then to the goal once its y passes
    0.78."""
    if obj[1] >= 0.78:
        d = _move(hand, hand + (goal - obj), 10.0)
    elif abs(obj[0] - xr) > 0.02 and obj[1] < 0.72:
        d = _move(hand, hand + (np.array([xr, 0.68, z]) - obj), 10.0)
        d[0] = _lateral(xr - obj[0], 0.6)
    else:
        d = _move(hand, hand + (np.array([xr, 0.80, z]) - obj), 10.0)
    return np.clip(d, -0.6, 0.6)


def _grasp(hand: Array, puck: Array, grip: float, hover: float) -> Array | None:
    """The approach to a puck: above it at ``hover`` (m), then down, closing in the last 10 cm;
    None once it is held (within 4 cm in xy, and 4 cm in z; 6 cm once lifted off the table: a
    lagging or sagging puck stays held)."""
    d_xy, d_z = float(np.linalg.norm(hand[:2] - puck[:2])), abs(hand[2] - puck[2])
    if d_xy <= 0.04 and (d_z <= 0.04 or (puck[2] > 0.03 and d_z <= 0.06)):
        return None
    if d_xy > 0.015:
        return _action(_move(hand, puck + np.array([0.0, 0.0, hover]), 10.0), 0.0)
    closing = grip if d_z <= 0.1 else 0.0
    return _action(_move(hand, puck + np.array([0.0, 0.0, 0.03]), 10.0), closing)


def _puck(s: Array, side: str) -> tuple[Array, Array, Array, float]:
    """``(hand, puck, goal, route x)`` of a puck task's state, the puck aimed 5 mm short."""
    xr = _WALL.left_x if side == "left" else _WALL.right_x
    return s[0:3], s[4:7] + np.array([-0.005, 0.0, 0.0]), s[36:39], xr


def _push_wall(s: Array, side: str) -> Array:
    """Push-wall: grasp the puck lightly, drag it past the wall on ``side``, then to the goal."""
    hand, puck, goal, xr = _puck(s, side)
    approach = _grasp(hand, puck, 0.6, 0.1)
    if approach is not None:
        return approach
    d = _carry(hand, puck, goal, xr, puck[2])
    # the hand at a fixed height: following the puck's z lifts it, and it slips out
    d[2] = float(np.clip(10.0 * (0.045 - hand[2]), -0.6, 0.6))
    return _action(d, 0.6)


def _pick_place_wall(s: Array, side: str) -> Array:
    """Pick-place-wall: grasp the puck, carry it low past the wall on ``side``, up to the goal."""
    hand, puck, goal, xr = _puck(s, side)
    approach = _grasp(hand, puck, 0.9, 0.1)
    if approach is not None:
        return approach
    if puck[2] < 0.04 and puck[1] < 0.72:  # lift first
        return _action(_move(hand, np.array([hand[0], hand[1], 0.12]), 10.0), 0.9)
    return _action(_carry(hand, puck, goal, xr, _WALL.low_z), 0.9)


def _button_press_wall(s: Array, side: str) -> Array:
    """Button-press-wall: past the wall low on ``side``, along the gap behind it, then press.

    The button's tip (``s[4:7]``) sits about 5 cm behind the wall (y ~0.66 against the wall's
    back face at 0.61): the hand slides sideways in that gap (y 0.635) to the tip's x.
    """
    w, hand, tip = _BUTTON_WALL, s[0:3], s[4:7]
    xr = w.left_x if side == "left" else w.right_x
    z, gap_y = tip[2] + 0.02, 0.635
    if hand[1] >= gap_y - 0.015:
        if abs(hand[0] - tip[0]) > 0.015:
            target = np.array([tip[0], gap_y, z])
        else:
            target = tip + np.array([0.0, 0.05, 0.02])
        return _action(_move(hand, target, 10.0), 1.0)
    if abs(hand[0] - xr) > 0.02 or abs(hand[2] - z) > 0.02:  # beside the wall, 4 cm before it
        d = _move(hand, np.array([xr, min(max(hand[1], 0.50), 0.55), z]), 10.0)
        d[0] = _lateral(xr - hand[0])
        return _action(d, 1.0)
    return _action(_move(hand, np.array([xr, gap_y, z]), 10.0), 1.0)


def _dial_turn(s: Array, side: str) -> Array:
    """Dial-turn: down beside the pointer (+x side for "cw", -x for "ccw"), then push it."""
    hand, tip = s[0:3], s[4:7]
    sx = 0.05 if side == "cw" else -0.05
    start = tip + np.array([sx, 0.02, 0.09])
    d_xy = float(np.linalg.norm(hand[:2] - start[:2]))
    if d_xy > 0.06:
        target = np.array([start[0], start[1], 0.2])
    elif abs(hand[2] - start[2]) > 0.02 or d_xy > 0.02:
        target = start
    else:
        target = tip + np.array([0.0, 0.025, 0.09])
    return _action(_move(hand, target, 10.0), 1.0)


def _drawer_close(s: Array, side: str) -> Array:
    """Drawer-close: down in front of the handle, 4 cm to ``side`` of its centre, push it shut."""
    hand = s[0:3]
    dx = -0.04 if side == "left" else 0.04
    handle = s[4:7] + np.array([dx, 0.0, -0.02])
    if hand[1] > handle[1]:
        if hand[2] < handle[2] + 0.23:
            target = np.array([hand[0], hand[1], handle[2] + 0.5])
        else:
            target = handle + np.array([0.0, -0.075, 0.23])
    elif abs(hand[2] - handle[2]) > 0.04:
        target = handle + np.array([0.0, -0.075, 0.0])
    else:
        target = handle
    return _action(_move(hand, target, 25.0), 1.0)


def _reach(s: Array, side: str) -> Array:
    """Reach: via a waypoint 12 cm to ``side`` of the goal's x at y 0.72, then to the goal."""
    hand, goal = s[0:3], s[36:39]
    if hand[1] < 0.70:
        dx = -0.12 if side == "left" else 0.12
        target = np.array([goal[0] + dx, 0.72, goal[2]])
    else:
        target = goal
    return _action(_move(hand, target, 5.0), 0.0)


_ROUTES: dict[str, Callable[[Array, str], Array]] = {
    "reach-wall-v3": _reach_wall,
    "push-wall-v3": _push_wall,
    "pick-place-wall-v3": _pick_place_wall,
    "button-press-wall-v3": _button_press_wall,
    "dial-turn-v3": _dial_turn,
    "drawer-close-v3": _drawer_close,
    "reach-v3": _reach,
}


def _check(task: str, mode: str | None = None) -> TaskModes:
    if task not in MULTIMODAL_TASKS:
        raise ValueError(
            f"task: {task!r} has no two-route experts; valid: {', '.join(MULTIMODAL_TASKS)}"
        )
    tm = MULTIMODAL_TASKS[task]
    if mode is not None and mode not in tm.modes:
        raise ValueError(f"mode: {task} has no mode {mode!r}; valid: {', '.join(tm.modes)}")
    return tm


class RouteExpert:
    """One route of one task: ``get_action(state [39]) -> action [4]`` in ``[-1, 1]``.

    Stateless (the phase is read from the state): no ``reset()`` is needed between episodes.
    """

    def __init__(self, task: str, mode: str) -> None:
        _check(task, mode)
        self.task = task
        self.mode = mode
        self._fn = _ROUTES[task]

    def get_action(self, state: npt.ArrayLike) -> Array:
        """The action [4] (delta xyz, gripper; each in [-1, 1]) at ``state`` [39]."""
        s = np.asarray(state, dtype=np.float64).reshape(39)
        return np.clip(self._fn(s, self.mode), -1.0, 1.0)


class AverageExpert:
    """The mean of a task's route experts' actions at each state (the conditional mean)."""

    def __init__(self, task: str) -> None:
        self.task = task
        self.experts = tuple(RouteExpert(task, m) for m in _check(task).modes)

    def get_action(self, state: npt.ArrayLike) -> Array:
        """The mean action [4] of the route experts at ``state`` [39]."""
        acts = np.stack([e.get_action(state) for e in self.experts])
        out: Array = acts.mean(axis=0)
        return out


def route_expert(task: str, mode: str) -> RouteExpert:
    """The scripted expert of ``task`` that takes route ``mode``; ValueError naming the valid."""
    return RouteExpert(task, mode)


def average_expert(task: str) -> AverageExpert:
    """The expert that averages ``task``'s route experts' actions at every state."""
    return AverageExpert(task)


class ModeTracker:
    """Which route an episode took, from its states alone.

    Call :meth:`update` with every state [39] of the episode, in order (the reset state may be
    included); :attr:`mode` is then one of the task's modes, or ``"blocked"`` while the episode
    has not committed: crossed the wall's plane (hand, or object for push and pick-place), turned
    the dial's pointer by 0.35 rad, touched the drawer's handle, or crossed y 0.70 (reach). The
    commitment must hold on two consecutive states (Meta-World's reset state can carry the
    previous episode's object position); the first commitment decides, later states do not
    change it. O(1) per step, no reference state: one tracker per episode (or ``reset()``).
    """

    #: consecutive committed states needed before the mode is set
    DEBOUNCE = 2

    def __init__(self, task: str) -> None:
        self.task = task
        self.modes = _check(task).modes
        self.reset()

    def reset(self) -> None:
        """Forgets the episode (call it before reusing the tracker for a new one)."""
        self._mode = BLOCKED
        self._run = 0

    @property
    def mode(self) -> str:
        """The route taken so far: a mode name, or ``"blocked"``."""
        return self._mode

    def update(self, state: npt.ArrayLike) -> str:
        """Reads one state [39]; returns :attr:`mode`."""
        if self._mode != BLOCKED:
            return self._mode
        side = _side(self.task, np.asarray(state, dtype=np.float64).reshape(39))
        self._run = self._run + 1 if side is not None else 0
        if side is not None and self._run >= self.DEBOUNCE:
            self._mode = self.modes[side]
        return self._mode


def dial_angle(state: npt.ArrayLike) -> float:
    """Dial-turn: the pointer's angle (rad; > 0 counter-clockwise seen from above, 0 at reset).

    The dial's centre is the goal minus (0, 0.03) in xy (Meta-World puts the goal 3 cm behind
    the centre); the tip sits 5 cm from it at (sin a, -cos a).
    """
    s = np.asarray(state, dtype=np.float64).reshape(39)
    cx, cy = s[36], s[37] - 0.03
    return math.atan2(s[4] - cx, cy - s[5])


def _side(task: str, s: Array) -> int | None:
    """0 (the first mode) or 1 when state ``s`` [39] shows the episode committed, else None."""
    if task in ("reach-wall-v3", "button-press-wall-v3"):
        w = _BUTTON_WALL if task == "button-press-wall-v3" else _WALL
        return None if s[1] < w.plane_y else int(s[0] >= w.centre_x)
    if task in ("push-wall-v3", "pick-place-wall-v3"):
        return None if s[5] < _WALL.plane_y else int(s[4] >= _WALL.centre_x)
    if task == "dial-turn-v3":
        a = dial_angle(s)
        return None if abs(a) < 0.35 else int(a > 0)  # cw turns the angle negative
    if task == "drawer-close-v3":
        touching = s[1] >= s[5] - 0.03 and abs(s[2] - s[6]) < 0.05
        return int(s[0] >= s[4]) if touching else None
    # reach-v3: against the straight line from the fixed start (0, 0.6) to the goal, at y 0.70
    if s[1] < 0.70:
        return None
    gx, gy = s[36], s[37]
    return int(s[0] >= gx * 0.1 / max(gy - 0.6, 1e-6))


def mode_metrics(
    modes: list[str], successes: list[bool], task_modes: tuple[str, ...]
) -> dict[str, object]:
    """Success, mode fractions among successes, normalised entropy, blocked rate, counts.

    Args:
        modes: one label per episode (a name of ``task_modes`` or ``"blocked"``).
        successes: Meta-World's success flag per episode (same length).
        task_modes: the task's modes (at least two).

    Returns:
        ``episodes``, ``success_rate`` (in [0, 1]), ``fractions`` (mode -> share of the
        successful episodes that took it; zeros with no success), ``entropy``
        (-sum f log2 f / log2(#modes) over those fractions, in [0, 1]; 0 with no success),
        ``blocked_rate`` (over all episodes), ``counts`` (label -> episodes, all episodes),
        ``success_counts`` (label -> successful episodes).
    """
    if len(modes) != len(successes):
        raise ValueError(f"mode_metrics: {len(modes)} modes for {len(successes)} successes")
    if len(task_modes) < 2:
        raise ValueError("mode_metrics: task_modes needs at least two modes")
    n = len(modes)
    labels = (*task_modes, BLOCKED)
    counts = {m: sum(1 for x in modes if x == m) for m in labels}
    won = [m for m, ok in zip(modes, successes, strict=True) if ok]
    won_counts = {m: sum(1 for x in won if x == m) for m in labels}
    k = sum(won_counts[m] for m in task_modes)
    fractions = {m: (won_counts[m] / k if k else 0.0) for m in task_modes}
    h = abs(sum(f * math.log2(f) for f in fractions.values() if f > 0))  # never -0.0
    return {
        "episodes": n,
        "success_rate": (len(won) / n) if n else 0.0,
        "fractions": fractions,
        "entropy": h / math.log2(len(task_modes)) if k else 0.0,
        "blocked_rate": (counts[BLOCKED] / n) if n else 0.0,
        "counts": counts,
        "success_counts": won_counts,
    }
