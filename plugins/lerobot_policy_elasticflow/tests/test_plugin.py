"""The LeRobot plugin in the LeRobot environment (``bash scripts/lerobot-env.sh``), for real:
a 2-task Meta-World dataset written by ``elasticflow data lerobot`` and read by lerobot's own
``LeRobotDataset``; a 200-step ``lerobot-train --policy.type=elasticflow``; the checkpoint
loaded by LeRobot and by ElasticFlow, exported with ``elasticflow export`` and run in the
``RealtimeRunner``; LeRobot's ACT through the adapter in ``elasticflow eval`` and the runner.

Run: ``.venv-lerobot/bin/python -m pytest plugins/lerobot_policy_elasticflow/tests``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

lerobot = pytest.importorskip("lerobot")

from elasticflow._core import resample_chunk  # noqa: E402
from elasticflow.training.chunks import ChunkSampler, label_grid, window_knots, window_labels  # noqa: E402
from elasticflow.training.demo_file import DemoDataset  # noqa: E402

BIN = Path(sys.executable).parent
TASKS = "reach-v3,drawer-open-v3"
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def _run(*args: str, timeout: int = 600) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(list(args), capture_output=True, text=True, timeout=timeout, env=ENV)
    assert out.returncode == 0, (out.stdout[-3000:], out.stderr[-5000:])
    return out


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("lerobot")


@pytest.fixture(scope="module")
def dataset(work: Path) -> Path:
    """Two Meta-World tasks, 3 scripted demonstrations each, as a LeRobot v3.0 folder."""
    h5 = work / "demos.hdf5"
    _run(str(BIN / "elasticflow"), "data", "metaworld", "--tasks", TASKS,
         "--episodes-per-task", "3", "--seed", "0", "--out", str(h5))  # fmt: skip
    root = work / "ds"
    _run(str(BIN / "elasticflow"), "data", "lerobot", str(h5), "--out", str(root))
    return root


def _train(out: Path, root: Path, *policy: str, steps: int, batch: int = 32) -> Path:
    shutil.rmtree(out, ignore_errors=True)
    _run(str(BIN / "lerobot-train"), f"--dataset.repo_id=local/{root.name}",
         f"--dataset.root={root}", "--policy.device=cpu", "--policy.push_to_hub=false", *policy,
         f"--batch_size={batch}", f"--steps={steps}", f"--save_freq={steps}", "--log_freq=50",
         "--num_workers=0", "--trackio.enable=false", f"--output_dir={out}",
         "--env_eval_freq=0", "--ema.type=constant", "--ema.decay=0.99", timeout=900)  # fmt: skip
    return out / "checkpoints" / f"{steps:06d}"


@pytest.fixture(scope="module")
def elasticflow_ckpt(work: Path, dataset: Path) -> Path:
    """``lerobot-train --policy.type=elasticflow``, 200 steps of the tiny recipe."""
    return _train(work / "ef", dataset, "--policy.type=elasticflow", "--policy.recipe=tiny",
                  '--policy.overrides=["train.steps=200"]', steps=200)  # fmt: skip


@pytest.fixture(scope="module")
def act_ckpt(work: Path, dataset: Path) -> Path:
    """LeRobot's ACT, tiny, 30 steps: a peer policy for the adapter."""
    return _train(work / "act", dataset, "--policy.type=act", "--policy.chunk_size=8",
                  "--policy.n_action_steps=8", "--policy.dim_model=32", "--policy.n_heads=2",
                  "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1",
                  "--policy.n_vae_encoder_layers=1", "--policy.pretrained_backbone_weights=null",
                  steps=30, batch=16)  # fmt: skip


def test_lerobots_own_loader_reads_our_dataset(dataset: Path) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ours = DemoDataset(dataset, state_keys=["observation.environment_state"])
    lr = LeRobotDataset("local/ds", root=dataset,
                        delta_timestamps={"action": [i / 80 for i in range(81)]})  # fmt: skip
    assert lr.num_episodes == len(ours.demos) == 6 and lr.fps == 80
    assert len(lr) == ours.num_steps
    demo = ours.demos[1]
    start = len(ours.demos[0])
    item = lr[start + 3]
    assert item["task"] == demo.instruction
    assert np.allclose(item["observation.environment_state"].numpy(), demo.obs[
        "observation.environment_state"][3])  # fmt: skip
    window = np.minimum(np.arange(3, 3 + 81), len(demo) - 1)  # the last action held
    assert np.array_equal(item["action"].numpy(), demo.actions[window])
    assert bool(item["action_is_pad"][-1]) == (3 + 80 >= len(demo))


def test_lerobot_windows_give_the_chunks_of_elasticflow_train(dataset: Path) -> None:
    """The plugin's labels and knots, from LeRobot's action windows, are those of the sampler
    ``elasticflow train`` uses, bit for bit."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from elasticflow.modeling.normalization import NormStats

    ds = DemoDataset(dataset, state_keys=["observation.environment_state"])
    stats = NormStats.from_dataset(ds)
    sampler = ChunkSampler(ds, stats, num_knots=16, horizon="label", t_min=0.2, t_max=1.0)
    lr = LeRobotDataset("local/ds", root=dataset,
                        delta_timestamps={"action": [i / 80 for i in range(81)]})  # fmt: skip
    idx = [0, 7, 60, len(lr) // 2, len(lr) - 1]
    w = np.stack([stats.normalize_actions(lr[i]["action"].numpy()) for i in idx])
    labels = window_labels(w, 80.0, 16, label_grid(0.2, 1.0, 80.0), 0.02)
    assert np.array_equal(labels, sampler.horizon_labels()[idx])
    assert np.array_equal(window_knots(w, labels, 80.0, 16), sampler.knots_batch(idx, labels))


def test_lerobot_train_saves_a_policy_both_sides_load(elasticflow_ckpt: Path) -> None:
    import torch
    from lerobot_policy_elasticflow import ElasticFlowPolicy

    from elasticflow.modeling.inference import ChunkPolicy

    path = elasticflow_ckpt / "pretrained_model_ema"
    cfg = json.loads((path / "config.json").read_text())
    assert cfg["type"] == "elasticflow" and json.loads(cfg["checkpoint_meta"])["source"]
    lr = ElasticFlowPolicy.from_pretrained(path)
    ef = ChunkPolicy(path)  # ElasticFlow's own loader, no lerobot code on its path
    assert ef.meta["step"] == 200 and ef.meta["weights"] == "ema"
    state = np.random.default_rng(0).normal(0, 0.1, (2, 39)).astype(np.float32)
    tasks = ["reach the goal", "open the drawer"]
    noise = torch.randn(2, ef.num_knots, ef.action_dim, generator=torch.Generator().manual_seed(1))
    got = lr.predict_action_chunk(
        {"observation.environment_state": torch.from_numpy(state), "task": tasks}, noise=noise
    ).numpy()
    c = ef(state, tasks, noise=noise)
    for i in range(2):
        rows = resample_chunk(c.knots[i], float(c.horizon_s[i]), 80.0)
        assert np.allclose(got[i, : len(rows)], rows, atol=1e-5)
    lr.reset()
    a = lr.select_action({"observation.environment_state": torch.from_numpy(state[:1]),
                          "task": tasks[:1]})  # fmt: skip
    assert a.shape == (1, 4) and bool(torch.isfinite(a).all())
    # elsewhere, where the recipe's YAML file does not exist: the record rebuilds the policy
    moved = elasticflow_ckpt.parent / "moved"
    shutil.copytree(path, moved, dirs_exist_ok=True)
    cfg["recipe"] = "/nonexistent/recipe.yaml"
    (moved / "config.json").write_text(json.dumps(cfg))
    again = ElasticFlowPolicy.from_pretrained(moved)
    assert again.config.action_delta_indices == list(range(81))  # 1 s at 80 Hz, plus one


@pytest.mark.parametrize("fmt", ["torchscript"])
def test_the_lerobot_checkpoint_exports_and_runs_in_the_runner(
    elasticflow_ckpt: Path, work: Path, fmt: str
) -> None:
    out = work / f"ef.{'pt'}"
    _run(str(BIN / "elasticflow"), "export", str(elasticflow_ckpt / "pretrained_model_ema"),
         "--out", str(out), "--format", fmt, "--overwrite")  # fmt: skip
    log, report = work / "ef.mcap", work / "ef.json"
    _run(str(BIN / "elasticflow"), "run", "--model", str(out), "--task", "drawer-open-v3",
         "--seconds", "1.5", "--log", str(log), "--json", str(report), "--overwrite")  # fmt: skip
    r = json.loads(report.read_text())
    assert r["steps"] >= 100 and r["chunks"] > 0 and sum(r["failures"].values()) == 0
    assert log.stat().st_size > 0


def test_the_runner_drives_a_lerobot_act_policy(act_ckpt: Path, work: Path) -> None:
    from lerobot_policy_elasticflow.adapter import LeRobotChunkModel

    from elasticflow import RealtimeRunner
    from elasticflow.benchmark.metaworld import MetaWorldRobot

    model = LeRobotChunkModel(act_ckpt / "pretrained_model")
    assert model.chunk_steps() == 8 and model.num_knots == 9
    plan = model.plan(np.zeros(39, np.float32), "open the drawer")
    rows = resample_chunk(plan.knots, plan.horizon_s, 80.0)
    chunk = model.chunks(np.zeros((1, 39), np.float32), ["open the drawer"])[0]
    assert np.allclose(rows, chunk, atol=1e-5)  # the runtime plays the policy's own actions
    robot = MetaWorldRobot("drawer-open-v3", seed=0)
    try:
        runner = RealtimeRunner(model, robot, log=work / "act.mcap", replan_every=4,
                                blend_steps=0)  # fmt: skip
        report = runner.run("open the drawer", seconds=1.5)
    finally:
        robot.close()
    assert report.steps >= 100 and report.chunks > 0 and sum(report.failures.values()) == 0
    assert report.model["objective"] == "lerobot:act"


def test_act_runs_in_elasticflow_eval(act_ckpt: Path, work: Path) -> None:
    out = work / "act_eval.json"
    _run(str(BIN / "elasticflow"), "eval", "--model", f"lerobot:{act_ckpt / 'pretrained_model'}",
         "--tasks", "reach-v3", "--episodes", "2", "--replan-every", "4", "--blend-steps", "0",
         "--json", str(out))  # fmt: skip
    r = json.loads(out.read_text())
    assert r["config"]["objective"] == "lerobot:act" and 0.0 <= r["mean_success"] <= 1.0
    assert r["latency_ms"]["p50"] > 0


def test_bad_settings_are_refused_before_any_work(dataset: Path, work: Path) -> None:
    from lerobot_policy_elasticflow import ElasticFlowConfig

    with pytest.raises(ValueError, match="override"):
        ElasticFlowConfig(overrides=["model.hidden"])
    with pytest.raises(ValueError, match="horizon_s"):
        ElasticFlowConfig(horizon_s=5.0)
    out = subprocess.run(
        [str(BIN / "lerobot-train"), "--dataset.repo_id=local/ds", f"--dataset.root={dataset}",
         "--policy.type=elasticflow", "--policy.recipe=tiny", "--policy.control_hz=50",
         "--policy.device=cpu", "--policy.push_to_hub=false", "--steps=1", "--batch_size=2",
         "--trackio.enable=false", f"--output_dir={work / 'bad'}", "--env_eval_freq=0"],
        capture_output=True, text=True, timeout=600, env=ENV,
    )  # fmt: skip
    assert out.returncode != 0
    assert "pass --policy.control_hz=80" in out.stdout + out.stderr


@pytest.mark.parametrize("use_videos", [False, True], ids=["png-images", "av1-videos"])
def test_our_reader_reads_what_lerobot_writes(work: Path, use_videos: bool) -> None:
    """A dataset LeRobot's own writer made (camera frames as PNG images or AV1 videos) reads
    back through ElasticFlow's reader: the same actions, states, tasks and frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from elasticflow.training.lerobot_dataset import read_lerobot_dataset

    kind = "video" if use_videos else "image"
    feats = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "observation.images.cam": {"dtype": kind, "shape": (64, 64, 3),
                                   "names": ["height", "width", "channels"]},
    }  # fmt: skip
    root = work / f"written-by-lerobot-{kind}"
    shutil.rmtree(root, ignore_errors=True)
    ds = LeRobotDataset.create("local/w", fps=20, features=feats, root=root, use_videos=use_videos)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:64, 0:64]
    frames: list[list[np.ndarray]] = []
    for ep in range(2):
        frames.append([])
        for i in range(6 + ep):
            img = np.stack([(xx * 4 + 9 * i) % 256, yy * 4, np.full_like(xx, 90 * ep)], -1)
            frames[-1].append(img.astype(np.uint8))
            frame = {"observation.state": rng.normal(size=3).astype(np.float32),
                     "action": np.full(2, ep + i / 10, np.float32),
                     "observation.images.cam": frames[-1][-1], "task": f"task {ep}"}  # fmt: skip
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    got = read_lerobot_dataset(root, image_keys=["observation.images.cam"])
    assert got.fps == 20 and [e.instruction for e in got.episodes] == ["task 0", "task 1"]
    for ep, e in enumerate(got.episodes):
        assert np.allclose(e.actions[:, 0], ep + np.arange(len(frames[ep])) / 10)
        want = np.stack(frames[ep])
        err = np.abs(e.obs["observation.images.cam"].astype(int) - want.astype(int)).mean()
        assert err == 0 if not use_videos else err < 12
