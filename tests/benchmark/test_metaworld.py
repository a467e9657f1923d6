"""Meta-World: tasks and groups, demonstrations, closed-loop evaluation (real MuJoCo)."""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from elasticflow.benchmark import demos, evaluate
from elasticflow.benchmark.instructions import PARAPHRASE, TRAIN
from elasticflow.benchmark.metaworld import (
    EXPERT_MEAN_STEPS,
    MT10,
    MT50,
    MetaWorldTask,
    group_of,
    resolve_tasks,
)
from elasticflow.config import load_config
from elasticflow.training.demo_file import DemoDataset
from elasticflow.training.train import train

TASKS = "reach,button-press"


@pytest.fixture(scope="module")
def mw_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("mw") / "demos.hdf5"
    with warnings.catch_warnings(record=True) as caught:
        code = demos.main(
            ["metaworld", "--tasks", TASKS, "--episodes-per-task", "3", "--seed", "0",
             "--out", str(out), "--workers", "1"]
        )  # fmt: skip
    assert code == 0
    # Meta-World's experts warn at nearly every step; none of it reaches the user
    assert not [w for w in caught if "may be too high" in str(w.message)]
    return out


@pytest.fixture(scope="module")
def mw_model(mw_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("mwrun")
    cfg = load_config(
        "tiny",
        [f"train.data=[{mw_data}]", f"train.out_dir={out}", "model.action_dim=4",
         "model.state_dim=39", "train.steps=20", "train.ckpt_every=20"],
    )  # fmt: skip
    result = train(cfg, progress=False)
    assert result.checkpoint is not None
    return result.checkpoint


def test_task_lists_and_groups() -> None:
    assert len(MT50) == 50 and len(set(MT50)) == 50 and set(MT10) <= set(MT50)
    assert resolve_tasks("mt10") == list(MT10)
    assert resolve_tasks("reach, door-open-v3") == ["reach-v3", "door-open-v3"]
    assert set(TRAIN) == set(MT50) == set(PARAPHRASE) == set(EXPERT_MEAN_STEPS)
    # docs/design.md section 8's examples
    assert group_of("reach-v3") == "short" and group_of("button-press-v3") == "short"
    assert group_of("drawer-open-v3") == "medium" and group_of("door-open-v3") == "medium"
    assert group_of("push-back-v3") == "long" and group_of("disassemble-v3") == "long"
    with pytest.raises(ValueError, match=r"task: unknown Meta-World task 'nope'.*reach-v3"):
        resolve_tasks("reach,nope")
    # a list accepts the list names, and its message names all three of them
    assert resolve_tasks("multimodal") and resolve_tasks("MT50") == list(MT50)
    with pytest.raises(ValueError, match=r"valid names: mt10, mt50, multimodal, or any of"):
        resolve_tasks("nope")
    with pytest.raises(ValueError, match=r"use mt10, mt50, multimodal or NAME"):
        resolve_tasks(" , ")
    # one task (``run``): a list name is named as a list, not offered back as valid
    from elasticflow.benchmark.metaworld import _check_task

    with pytest.raises(ValueError, match=r"'mt10' is a list of tasks .*this takes one task") as e:
        _check_task("mt10")
    assert "valid names: mt10" not in str(e.value)
    with pytest.raises(ValueError, match=r"valid names: any of assembly-v3") as e:
        _check_task("nope")


@pytest.mark.mujoco
def test_demonstrations_layout(mw_data: Path) -> None:
    with h5py.File(mw_data) as f:
        data = f["data"]
        assert data.attrs["control_hz"] == 80.0
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["tasks"] == ["reach-v3", "button-press-v3"]
        names = sorted(data.keys())
        assert len(names) == 6
        for n in names:
            g = data[n]
            task = str(g.attrs["task"])
            assert str(g.attrs["instruction"]) in TRAIN[task]
            assert str(g.attrs["instruction"]) not in PARAPHRASE[task]
            assert g["actions"].shape[1] == 4 and g["obs/state"].shape[1] == 39
            assert len(g["actions"]) == g.attrs["num_samples"] < 500
            assert np.abs(g["actions"][()]).max() <= 1.0
    ds = DemoDataset(mw_data)
    assert ds.control_hz == 80.0 and len(ds) == 6


@pytest.mark.mujoco
def test_expert_noise_is_seeded_and_changes_actions() -> None:
    clean = demos.collect_task("reach-v3", 1, seed=3)[0]
    noisy = demos.collect_task("reach-v3", 1, seed=3, noise=0.3)[0]
    again = demos.collect_task("reach-v3", 1, seed=3, noise=0.3)[0]
    np.testing.assert_array_equal(clean.states[0], noisy.states[0])  # same initial state
    n = min(len(clean.actions), len(noisy.actions))
    assert np.abs(clean.actions[:n] - noisy.actions[:n]).mean() > 0.05
    np.testing.assert_array_equal(noisy.actions, again.actions)


@pytest.mark.mujoco
def test_perturbation_moves_the_object_or_the_arm() -> None:
    rng = np.random.default_rng(0)
    env = MetaWorldTask("pick-place-v3")
    s0 = env.reset(5).state
    assert env.perturb(rng, 0.04) == "object"
    s1 = env.step(np.zeros(4)).state
    assert np.linalg.norm(s1[4:6] - s0[4:6]) == pytest.approx(0.04, abs=0.005)
    door = MetaWorldTask("door-open-v3")
    d0 = door.reset(5).state
    assert door.perturb(rng, 0.04) == "arm"
    for _ in range(10):
        d1 = door.step(np.zeros(4)).state
    assert np.linalg.norm(d1[:2] - d0[:2]) > 0.02  # the hand followed its shoved target


@pytest.mark.mujoco
def test_expert_evaluation_succeeds(tmp_path: Path) -> None:
    out = tmp_path / "expert.json"
    code = evaluate.main(
        ["--model", "expert", "--tasks", TASKS, "--episodes", "2", "--workers", "1",
         "--json", str(out), "--plot", str(tmp_path / "expert.png")]
    )  # fmt: skip
    assert code == 0
    r = json.loads(out.read_text())
    assert r["mean_success"] == 1.0
    assert set(r["tasks"]) == {"reach-v3", "button-press-v3"}
    t = r["tasks"]["reach-v3"]
    assert t["episodes"] == 2 and t["group"] == "short" and t["steps_mean"] < 100
    assert r["groups"]["short"]["success_rate"] == 1.0
    assert (tmp_path / "expert.png").stat().st_size > 1000


@pytest.mark.slow
@pytest.mark.mujoco
def test_learned_policy_latency_drops_stale_rows(mw_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "lat.json"
    code = evaluate.main(
        ["--model", str(mw_model), "--tasks", "reach", "--episodes", "2", "--workers", "1",
         "--latency", "30", "--latency-calls", "5", "--json", str(out)]
    )  # fmt: skip
    assert code == 0
    r = json.loads(out.read_text())
    assert r["latency_ms"]["calls"] == 5 and r["latency_ms"]["p50"] > 0
    assert r["config"]["objective"] == "meanflow" and r["config"]["nfe"] == 1
    # Direct call: every chunk arrives ceil(30 / 12.5) = 3 steps after its observation, so
    # exactly its first 3 rows are in the past and dropped by the scheduler (a plan every 8
    # steps, so no chunk is replaced before it arrives).
    settings = evaluate.EvalSettings(
        model=str(mw_model), episodes=2, latency="30", max_steps=60, replan_every=8
    )
    policy = evaluate.make_policy(settings)
    raw = evaluate.run_task("reach-v3", settings, policy)
    chunks = len(raw["horizon_s"])
    assert chunks > 2 and raw["dropped"] == 3 * chunks
    standard = evaluate.EvalSettings(model=str(mw_model), episodes=2, max_steps=60)
    assert evaluate.run_task("reach-v3", standard, policy)["dropped"] == 0
    # one noise draw per episode: the closed loop is a deterministic function of the seed
    fixed = evaluate.EvalSettings(model=str(mw_model), episodes=2, max_steps=40, noise="episode")
    first, second = (evaluate.run_task("reach-v3", fixed, policy) for _ in range(2))
    assert first["jerk"] == second["jerk"] and first["steps"] == second["steps"]
    # fresh noise too: a task's episodes do not depend on what the policy sampled before
    fresh = evaluate.EvalSettings(model=str(mw_model), episodes=2, max_steps=40)
    first = evaluate.run_task("reach-v3", fresh, policy)
    evaluate.run_task("push-v3", fresh, policy)  # moves the policy's generator on
    second = evaluate.run_task("reach-v3", fresh, policy)
    assert first["jerk"] == second["jerk"] and first["steps"] == second["steps"]
    zero = evaluate.run_task("reach-v3", dataclasses.replace(fresh, noise="zero"), policy)
    assert zero["jerk"] != first["jerk"]  # the fresh draws do reach the sampler


@pytest.mark.slow
@pytest.mark.mujoco
def test_parallel_workers_and_perturb(mw_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "par.json"
    code = evaluate.main(
        ["--model", str(mw_model), "--tasks", TASKS, "--episodes", "1", "--workers", "2",
         "--perturb", "--instructions", "paraphrase", "--latency-calls", "3", "--json", str(out)]
    )  # fmt: skip
    assert code == 0
    r = json.loads(out.read_text())
    assert r["config"]["perturb"] is True and r["config"]["instructions"] == "paraphrase"
    assert len(r["tasks"]) == 2


@pytest.mark.mujoco
def test_eval_errors(demo_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "x.json")
    assert evaluate.main(["--model", "expert", "--tasks", "reach,nope", "--json", out]) == 2
    assert "unknown Meta-World task 'nope'" in capsys.readouterr().err
    assert evaluate.main(["--model", str(tmp_path / "missing.pt"), "--json", out]) == 2
    assert "no checkpoint file or folder" in capsys.readouterr().err
    assert evaluate.main(["--model", "expert", "--latency", "soon", "--json", out]) == 2
    assert "--latency" in capsys.readouterr().err
    # a model trained on 3-D actions / 5-D states does not fit Meta-World
    cfg = load_config(
        "tiny", [f"train.data=[{demo_file}]", f"train.out_dir={tmp_path}", "train.steps=2",
                 "model.action_dim=3", "model.state_dim=5"]
    )  # fmt: skip
    ck = train(cfg, progress=False).checkpoint
    assert evaluate.main(["--model", str(ck), "--tasks", "reach", "--json", out]) == 2
    err = capsys.readouterr().err
    assert "action size 3" in err and "action size 4" in err
    assert not Path(out).exists()


@pytest.mark.slow
@pytest.mark.mujoco
def test_export_slim_checkpoint_acts_like_the_training_one(mw_model: Path, tmp_path: Path) -> None:
    import torch

    from elasticflow.deploy.export import main as export_main
    from elasticflow.modeling.checkpoint import load_checkpoint
    from elasticflow.modeling.inference import ChunkPolicy

    slim = tmp_path / "slim"
    assert export_main([str(mw_model), "--out", str(slim), "--format", "checkpoint"]) == 0
    ck = load_checkpoint(slim)
    assert "optimizer" not in ck and ck["weights"] == "ema"
    assert {p.name for p in slim.iterdir()} == {"model.safetensors", "config.json", ".elasticflow"}

    def size(d: Path) -> int:
        return sum(f.stat().st_size for f in d.iterdir())

    assert size(slim) < size(mw_model)
    a, b = ChunkPolicy(mw_model), ChunkPolicy(slim)
    state = np.zeros((2, 39))
    noise = torch.randn(2, a.num_knots, 4, generator=torch.Generator().manual_seed(0))
    ca = a(state, ["reach the goal", "press the button"], noise=noise)
    cb = b(state, ["reach the goal", "press the button"], noise=noise)
    np.testing.assert_array_equal(ca.knots, cb.knots)
    np.testing.assert_array_equal(ca.horizon_s, cb.horizon_s)
    assert export_main([str(tmp_path / "nope.pt"), "--out", str(slim), "--format",
                        "checkpoint"]) == 2  # fmt: skip
    unguided = tmp_path / "w1.safetensors"  # the one-file form
    assert (
        export_main([str(mw_model), "--out", str(unguided), "--guidance-scale", "1", "--format",
                     "checkpoint"]) == 0
    )  # fmt: skip
    assert a.guidance_scale == 2.0 and ChunkPolicy(unguided).guidance_scale == 1.0


@pytest.mark.slow
@pytest.mark.mujoco
def test_shipped_default_policy_evaluates(tmp_path: Path) -> None:
    from elasticflow.modeling.inference import ChunkPolicy
    from elasticflow.modeling.loading import DEFAULT_MODEL

    assert (DEFAULT_MODEL / "model.safetensors").is_file(), "models/ must ship the default policy"
    p = ChunkPolicy("default")
    assert (p.action_dim, p.state_dim, p.control_hz) == (4, 39, 80.0)
    assert p.config.objective.kind == "meanflow" and p.nfe == 1
    assert p.meta["language_encoder"] == "minilm"
    out = tmp_path / "default.json"
    code = evaluate.main(
        ["--model", "default", "--tasks", "reach", "--episodes", "1", "--workers", "1",
         "--latency-calls", "3", "--instruction", "move the gripper to the red target",
         "--json", str(out)]
    )  # fmt: skip
    assert code == 0
    r = json.loads(out.read_text())
    assert r["config"]["instruction"] == "move the gripper to the red target"
    assert r["tasks"]["reach-v3"]["episodes"] == 1
    # a horizon outside the model's range is refused before any episode
    assert evaluate.main(["--model", "default", "--horizon", "5", "--json", str(out)]) == 2
