"""Multimodal demonstrations and their evaluation (docs/design.md section 8b), end to end with
real MuJoCo: ``elasticflow data metaworld --modes`` records every initial state once per
scripted strategy, and ``elasticflow eval`` labels the route each episode took."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import h5py
import pytest

from elasticflow.benchmark import demos, evaluate
from elasticflow.training.demo_file import DemoDataset

pytestmark = [pytest.mark.mujoco]

TASK = "reach-wall-v3"


@pytest.fixture(scope="module")
def paired(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("mm") / "paired.hdf5"
    code = demos.main(["metaworld", "--tasks", "reach-wall", "--modes", "all",
                       "--episodes-per-task", "4", "--seed", "0", "--out", str(out),
                       "--workers", "1"])  # fmt: skip
    assert code == 0
    return out


def test_each_initial_state_is_recorded_once_per_strategy(paired: Path) -> None:
    with h5py.File(paired, "r") as f:
        data = f["data"]
        assert json.loads(data.attrs["env_args"])["modes"] == {TASK: ["left", "right"]}
        demos_ = [data[k] for k in sorted(data, key=lambda k: int(k.split("_")[1]))]
        modes = [str(g.attrs["mode"]) for g in demos_]
        assert Counter(modes) == {"left": 2, "right": 2}  # exactly balanced
        by_seed: dict[int, list[h5py.Group]] = {}
        for g in demos_:
            by_seed.setdefault(int(g.attrs["seed"]), []).append(g)
        assert len(by_seed) == 2  # two initial states, each once per strategy
        for pair in by_seed.values():
            assert sorted(str(g.attrs["mode"]) for g in pair) == ["left", "right"]
            # identical observation, the same words: no mode in the instruction
            assert (pair[0]["obs/state"][0] == pair[1]["obs/state"][0]).all()
            assert pair[0].attrs["instruction"] == pair[1].attrs["instruction"]
    assert len(DemoDataset(paired)) > 0  # the training reader takes the file as it is


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--tasks", "button-press", "--modes", "all"], "button-press-v3 has no scripted"),
        (["--tasks", "reach-wall", "--modes", "up"], "is not a set of reach-wall-v3's"),
        (["--tasks", "reach-wall", "--modes", "left,left"], "is not a set of"),
        (["--tasks", "reach-wall", "--modes", "all", "--episodes-per-task", "3"],
         "do not split into whole initial states"),
    ],
)  # fmt: skip
def test_bad_modes_are_one_line(
    tmp_path: Path, args: list[str], needle: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "x.hdf5"
    code = demos.main(["metaworld", *args, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and needle in err and err.strip().count("\n") == 0, err
    assert not out.exists()


def _eval(tmp_path: Path, model: str, *flags: str) -> dict:
    out = tmp_path / f"{model.replace(':', '_')}.json"
    args = ["--model", model, "--tasks", TASK, "--episodes", "3", "--workers", "1",
            "--json", str(out), *flags]  # fmt: skip
    assert evaluate.main(args) == 0
    result: dict = json.loads(out.read_text())["tasks"][TASK]
    return result


def test_eval_labels_each_episodes_route_and_counts_coverage(tmp_path: Path) -> None:
    left = _eval(tmp_path, "expert:left", "--coverage", "2")
    m = left["modes"]
    assert m["success_rate"] == 1.0 and m["fractions"] == {"left": 1.0, "right": 0.0}
    assert m["entropy"] == 0.0 and m["blocked_rate"] == 0.0
    assert left["coverage"]["rollouts"] == 2 and left["coverage"]["seen"] == ["left"]
    assert len(left["paths"]) == 3 and all(p["mode"] == "left" for p in left["paths"])
    assert all(len(p["xy"]) > 2 and len(p["xy"][0]) == 2 for p in left["paths"])
    right = _eval(tmp_path, "expert:right")["modes"]
    assert right["fractions"] == {"left": 0.0, "right": 1.0}
    # the average of the two routes runs into the wall
    average = _eval(tmp_path, "expert:average")["modes"]
    assert average["success_rate"] == 0.0 and average["blocked_rate"] == 1.0


def test_a_strategy_the_task_lacks_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cases = (("expert:left", "button-press", "tasks with strategies"),
             ("expert:cw", "reach-wall", "not a strategy of reach-wall"))  # fmt: skip
    for model, tasks, needle in cases:
        args = ["--model", model, "--tasks", tasks, "--json", str(tmp_path / "x.json")]
        assert evaluate.main(args) == 2
        assert needle in capsys.readouterr().err


def test_modes_first_is_each_tasks_first_strategy() -> None:
    modes = demos.resolve_modes("first", ["dial-turn-v3", "reach-wall-v3"])
    assert modes == {"dial-turn-v3": ("cw",), "reach-wall-v3": ("left",)}
    assert demos.resolve_modes("all", ["dial-turn-v3"]) == {"dial-turn-v3": ("cw", "ccw")}
    assert demos.resolve_modes(None, ["reach-v3"]) is None


@pytest.mark.parametrize("mode", ["left", "right"])
def test_the_robot_reports_the_route_its_episode_took(mode: str) -> None:
    from elasticflow.benchmark.metaworld import MetaWorldRobot
    from elasticflow.benchmark.multimodal import route_expert

    robot = MetaWorldRobot(TASK, seed=5)
    expert = route_expert(TASK, mode)
    obs = robot.reset()
    assert robot.outcome() == {"route": "blocked", "routes": ["left", "right"]}
    while not obs.success and not obs.done:
        robot.act(expert.get_action(obs.state.astype(float)).astype("float32"))
        obs = robot.observe()
    assert obs.success
    assert robot.outcome()["route"] == mode
    robot.reset()  # a new episode forgets the route
    assert robot.outcome()["route"] == "blocked"
    robot.close()


def test_a_task_without_routes_reports_no_outcome() -> None:
    from elasticflow.benchmark.metaworld import MetaWorldRobot

    for task in ("door-open-v3", "reach-v3"):  # reach-v3: a benign control, no route either
        robot = MetaWorldRobot(task, seed=0)
        robot.reset()
        assert robot.outcome() == {}
        robot.close()
