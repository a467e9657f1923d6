"""Two-route scripted experts, their average, the route labels and the mode metrics (issue 20)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from elasticflow.benchmark.multimodal import (
    MULTIMODAL_TASKS,
    Expert,
    ModeTracker,
    average_expert,
    dial_angle,
    mode_metrics,
    route_expert,
)

SEEDS = (0, 1)


def _episode(task: str, expert: Expert, i: int) -> tuple[bool, str]:
    """(success, route label) of one episode from initial state ``i`` (real MuJoCo)."""
    from elasticflow.benchmark.metaworld import MAX_EPISODE_STEPS, MetaWorldTask, task_seed

    env = MetaWorldTask(task)
    tracker = ModeTracker(task)
    state = env.reset(task_seed(0, task, i)).state
    tracker.update(state)
    for _ in range(MAX_EPISODE_STEPS):
        r = env.step(expert.get_action(state))
        state = r.state
        tracker.update(state)
        if r.success:
            return True, tracker.mode
    return False, tracker.mode


@pytest.mark.mujoco
@pytest.mark.parametrize("task", list(MULTIMODAL_TASKS))
def test_each_route_succeeds_and_is_labelled_its_mode(task: str) -> None:
    for mode in MULTIMODAL_TASKS[task].modes:
        for i in SEEDS:
            ok, label = _episode(task, route_expert(task, mode), i)
            assert ok, f"{task} {mode} failed from initial state {i}"
            assert label == mode, f"{task} {mode} labelled {label} from initial state {i}"


@pytest.mark.mujoco
def test_average_stalls_at_a_wall_and_succeeds_on_a_control() -> None:
    ok, label = _episode("push-wall-v3", average_expert("push-wall-v3"), 0)
    assert not ok and label == "blocked"
    ok, _ = _episode("drawer-close-v3", average_expert("drawer-close-v3"), 0)
    assert ok


def test_average_is_the_mean_of_the_routes_at_each_state() -> None:
    rng = np.random.default_rng(0)
    for task, tm in MULTIMODAL_TASKS.items():
        for _ in range(20):
            s = np.concatenate([rng.uniform([-0.2, 0.4, 0.05], [0.3, 0.9, 0.3]),
                                rng.uniform(-0.1, 1.0, 36)])  # fmt: skip
            acts = [route_expert(task, m).get_action(s) for m in tm.modes]
            a = average_expert(task).get_action(s)
            assert a.shape == (4,) and np.all(np.abs(a) <= 1.0)
            np.testing.assert_allclose(a, np.mean(acts, axis=0))


def test_unknown_task_or_mode_names_the_valid_ones() -> None:
    with pytest.raises(ValueError, match="reach-wall-v3"):
        route_expert("push-v3", "left")
    with pytest.raises(ValueError, match="cw, ccw"):
        route_expert("dial-turn-v3", "left")
    with pytest.raises(ValueError, match="dial-turn-v3"):
        average_expert("nope")
    with pytest.raises(ValueError, match="left, right"):
        route_expert("reach-wall-v3", "up")
    with pytest.raises(ValueError, match="valid"):
        ModeTracker("reach-v2")


def _state(hand: tuple[float, float, float], obj: tuple[float, float, float] = (0, 0, 0),
           goal: tuple[float, float, float] = (0, 0.88, 0.1)) -> np.ndarray:  # fmt: skip
    s = np.zeros(39)
    s[0:3], s[4:7], s[36:39] = hand, obj, goal
    return s


def test_tracker_labels_the_first_crossing_after_two_states() -> None:
    t = ModeTracker("reach-wall-v3")
    assert t.update(_state((0.0, 0.6, 0.07))) == "blocked"
    assert t.update(_state((0.28, 0.76, 0.07))) == "blocked"  # one state: a stale reset?
    assert t.update(_state((0.0, 0.6, 0.07))) == "blocked"
    t.update(_state((0.29, 0.76, 0.07)))
    assert t.update(_state((0.29, 0.78, 0.07))) == "right"
    assert t.update(_state((-0.09, 0.80, 0.07))) == "right"  # the first crossing decides
    t.reset()
    t.update(_state((-0.09, 0.76, 0.07)))
    assert t.update(_state((-0.09, 0.77, 0.07))) == "left"
    # push-wall reads the puck, not the hand
    p = ModeTracker("push-wall-v3")
    for _ in range(2):
        p.update(_state((0.29, 0.9, 0.05), obj=(-0.09, 0.76, 0.02)))
    assert p.mode == "left"


def test_dial_angle_and_turning_sign() -> None:
    goal = (0.0, 0.78, 0.03)  # the dial's centre is (0, 0.75)
    for a in (-1.0, -0.2, 0.0, 0.5, 2.0):
        tip = (0.05 * math.sin(a), 0.75 - 0.05 * math.cos(a), 0.0)
        assert dial_angle(_state((0, 0.6, 0.2), tip, goal)) == pytest.approx(a)
    for a, want in ((-0.6, "cw"), (0.6, "ccw"), (0.1, "blocked")):
        t = ModeTracker("dial-turn-v3")
        tip = (0.05 * math.sin(a), 0.75 - 0.05 * math.cos(a), 0.0)
        for _ in range(2):
            t.update(_state((0, 0.6, 0.2), tip, goal))
        assert t.mode == want


def test_mode_metrics_on_hand_made_inputs() -> None:
    lr = ("left", "right")
    m = mode_metrics(["left", "right", "left", "right"], [True] * 4, lr)
    assert m["entropy"] == pytest.approx(1.0)
    assert m["fractions"] == {"left": 0.5, "right": 0.5}
    assert m["success_rate"] == 1.0 and m["blocked_rate"] == 0.0
    m = mode_metrics(["left", "left", "right", "blocked"], [True, True, False, False], lr)
    assert m["entropy"] == 0.0  # one mode among the successes
    assert m["fractions"] == {"left": 1.0, "right": 0.0}
    assert m["success_rate"] == 0.5 and m["blocked_rate"] == 0.25
    assert m["counts"] == {"left": 2, "right": 1, "blocked": 1}
    assert m["success_counts"] == {"left": 2, "right": 0, "blocked": 0}
    m = mode_metrics(["blocked"] * 3, [False] * 3, lr)
    assert m["entropy"] == 0.0 and m["blocked_rate"] == 1.0 and m["success_rate"] == 0.0
    m = mode_metrics(["left", "right", "right", "right"], [True] * 4, lr)
    h = -(0.25 * math.log2(0.25) + 0.75 * math.log2(0.75))
    assert m["entropy"] == pytest.approx(h)
    with pytest.raises(ValueError, match="2 modes for 1"):
        mode_metrics(["left", "right"], [True], lr)
