"""Pixel policies end to end on real MuJoCo: camera demonstrations, training, evaluation,
export and the real-time runner with a camera thread (docs/vision.md)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from elasticflow.benchmark import demos, evaluate
from elasticflow.benchmark.metaworld import (
    PROPRIO_DIM,
    PROPRIO_INDEX,
    MetaWorldRobot,
    MetaWorldTask,
    proprio,
)
from elasticflow.config import Camera, load_config
from elasticflow.deploy.export import export_model
from elasticflow.deploy.exported import ExportedPolicy
from elasticflow.deploy.runner import RealtimeRunner
from elasticflow.modeling.checkpoint import load_checkpoint
from elasticflow.modeling.inference import ChunkPolicy
from elasticflow.training.train import train

pytestmark = pytest.mark.mujoco

SIZE = 32  # small frames keep the tests fast; the shipped policy sees 64 x 64
KEY = "corner3_image"


@pytest.fixture(scope="module")
def image_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("vision") / "demos.hdf5"
    code = demos.main(
        [
            "metaworld",
            "--tasks",
            "reach",
            "--episodes-per-task",
            "2",
            "--seed",
            "0",
            "--images",
            "--image-size",
            str(SIZE),
            "--out",
            str(out),
            "--workers",
            "1",
        ]
    )
    assert code == 0
    return out


@pytest.fixture(scope="module")
def pixel_model(image_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("visionrun")
    cfg = load_config(
        "tiny",
        [
            f"train.data=[{image_data}]",
            f"train.out_dir={out}",
            "model.backbone=mlp",
            "model.action_dim=4",
            f"model.state_dim={PROPRIO_DIM}",
            "model.vision_encoder=keypoints",
            "model.image_dim=16",
            "train.state_keys=[proprio]",
            f"train.image_keys=[{KEY}]",
            "train.steps=6",
            "train.ckpt_every=6",
            "train.batch_size=8",
        ],
    )
    result = train(cfg, progress=False)
    assert result.checkpoint is not None
    return result.checkpoint


@pytest.fixture(scope="module")
def pixel_export(pixel_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("visionexport") / "pixels.pt"
    export_model(pixel_model, out, "torchscript", replan_every=4)
    return out


def test_camera_settings_are_checked() -> None:
    cam = Camera()
    assert cam.describe() == Camera.from_dict(cam.describe(), "x").describe()
    assert cam.image_key == KEY and not cam.scene_effects
    for bad in ({"size": 4}, {"fovy_deg": 0.0}, {"goal_marker_m": -0.1}):
        with pytest.raises(ValueError, match="camera"):
            Camera(**bad)  # type: ignore[arg-type]
    d = cam.describe()
    with pytest.raises(ValueError, match=r"f.hdf5: camera settings must have the keys"):
        Camera.from_dict({**d, "extra": 1}, "f.hdf5")
    with pytest.raises(ValueError, match=r"f.hdf5: camera size must be an integer"):
        Camera.from_dict({**d, "size": "64"}, "f.hdf5")
    with pytest.raises(ValueError, match=r"f.hdf5: camera size: must be in \[8, 1024\]"):
        Camera.from_dict({**d, "size": 2}, "f.hdf5")
    # several views: written only when there are some, so a one-camera record reads as before
    assert "more_views" not in d
    two = Camera.from_dict({**d, "more_views": ["corner2"]}, "f.hdf5")
    assert two.views == ("corner3", "corner2") and two.describe()["more_views"] == ["corner2"]
    for bad_views in ("corner2", [1], ["corner3"], [""]):
        with pytest.raises(ValueError, match=r"f.hdf5: camera (more_)?views"):
            Camera.from_dict({**d, "more_views": bad_views}, "f.hdf5")


def test_proprio_is_the_hand_and_gripper_now_and_one_step_earlier() -> None:
    s = np.arange(39, dtype=np.float64)
    np.testing.assert_array_equal(proprio(s), [0, 1, 2, 3, 18, 19, 20, 21])
    assert proprio(np.stack([s, s])).shape == (2, PROPRIO_DIM) == (2, len(PROPRIO_INDEX))
    with pytest.raises(ValueError, match=r"expected states \[\.\.\., 39\]"):
        proprio(np.zeros(8))


def test_render_is_upright_and_shows_the_goal_marker() -> None:
    plain = MetaWorldTask("reach-v3", camera=Camera(size=SIZE, goal_marker_m=0.0))
    marked = MetaWorldTask("reach-v3", camera=Camera(size=SIZE))
    for env in (plain, marked):
        env.reset(3)
    a, b = plain.render(), marked.render()
    assert a.shape == b.shape == (SIZE, SIZE, 3) and a.dtype == np.uint8
    # the bigger marker changes pixels; upright: grey floor top left, brown table at the bottom
    assert int((a != b).any(axis=2).sum()) >= 2
    floor = b[:4, :4].reshape(-1, 3).astype(float).mean(0)
    table = b[-6:, 8:16].reshape(-1, 3).astype(float).mean(0)
    assert floor.min() > 150 and floor.max() - floor.min() < 10
    assert table[0] - table[2] > 20
    with pytest.raises(ValueError, match="has no camera 'nope'"):
        MetaWorldTask("reach-v3", camera=Camera(name="nope"))
    with pytest.raises(ValueError, match="Meta-World policies see one camera"):
        MetaWorldTask("reach-v3", camera=Camera(more_views=("corner2",)))
    np.testing.assert_array_equal(marked.frames(), b[None])
    with pytest.raises(RuntimeError, match="without a camera"):
        MetaWorldTask("reach-v3").render()
    for env in (plain, marked):
        env.close()


def test_image_demonstrations_layout(image_data: Path) -> None:
    with h5py.File(image_data) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        assert env_args["camera"] == Camera(size=SIZE).describe() and env_args["images"]
        g = f["data/demo_0"]
        img, state = g[f"obs/{KEY}"], g["obs/state"][()]
        assert img.dtype == np.uint8 and img.shape[1:] == (SIZE, SIZE, 3)
        assert img.chunks == (1, SIZE, SIZE, 3) and img.compression == "gzip"
        assert len(img) == len(state) == len(g["actions"])
        np.testing.assert_array_equal(g["obs/proprio"][()], state[:, list(PROPRIO_INDEX)])


def test_pixel_checkpoint_records_its_camera(pixel_model: Path) -> None:
    ck = load_checkpoint(pixel_model)
    assert ck["camera"] == Camera(size=SIZE).describe()
    assert ck["config"]["train"]["image_keys"] == [KEY]


def test_chunk_policy_takes_and_checks_frames(pixel_model: Path) -> None:
    policy = ChunkPolicy(pixel_model)
    assert policy.image_keys == (KEY,) and policy.state_dim == PROPRIO_DIM
    s = np.tile(policy.stats.state_mean, (2, 1))
    frames = np.random.default_rng(0).integers(0, 256, (2, 1, SIZE, SIZE, 3), dtype=np.uint8)
    z = torch.randn(2, policy.num_knots, 4)
    out = policy(s, ["reach the goal"] * 2, noise=z, images=frames)
    assert out.knots.shape == (2, policy.num_knots, 4)
    # the frames matter, and the null instruction is another conditioning
    other = policy(s, ["reach the goal"] * 2, noise=z, images=255 - frames)
    assert not np.allclose(other.knots, out.knots)
    with pytest.raises(ValueError, match=r"images: this policy sees \['corner3_image'\]"):
        policy(s, ["reach the goal"] * 2, noise=z)
    with pytest.raises(ValueError, match="must be uint8"):
        policy(s, ["reach the goal"] * 2, noise=z, images=frames.astype(np.float32))
    with pytest.raises(ValueError, match=r"expected \[2, 1, 32, 32, 3\] .*got \[2, 1, 16, 16, 3\]"):
        policy(s, ["reach the goal"] * 2, noise=z, images=frames[:, :, :16, :16])
    with pytest.raises(ValueError, match=r"expected \[2, 1, 32, 32, 3\] uint8"):
        policy(s, ["reach the goal"] * 2, noise=z, images=frames[:1])
    state_policy = ChunkPolicy("default")
    with pytest.raises(ValueError, match="takes no camera frames"):
        state_policy(np.zeros((1, 39)), ["open the drawer"], images=frames[:1])


def test_exported_pixel_policy_equals_eager(pixel_model: Path, pixel_export: Path) -> None:
    eager = ChunkPolicy(pixel_model)
    exported = ExportedPolicy(pixel_export)
    assert exported.image_keys == (KEY,) and exported.camera == Camera(size=SIZE).describe()
    rng = np.random.default_rng(1)
    s = eager.stats.state_mean + 0.1 * rng.standard_normal((3, PROPRIO_DIM)).astype(np.float32)
    frames = rng.integers(0, 256, (3, 1, SIZE, SIZE, 3), dtype=np.uint8)
    z = torch.randn(3, eager.num_knots, 4)
    want = eager(s, ["reach the goal"] * 3, noise=z, images=frames)
    knots, horizon = exported.plan_batch(s, ["reach the goal"] * 3, z, images=frames)
    np.testing.assert_allclose(knots, want.knots, atol=1e-5)
    np.testing.assert_allclose(horizon, want.horizon_s, atol=1e-6)
    one = exported.plan(s[0], "reach the goal", z[:1], images=frames[0])
    np.testing.assert_allclose(one.knots, want.knots[0], atol=1e-5)
    # the pt2 program (torch.export, dynamic batch) takes the frames as its last input too
    pt2 = ExportedPolicy(export_model(pixel_model, pixel_export.with_suffix(".pt2"), "pt2"))
    knots2, _ = pt2.plan_batch(s, ["reach the goal"] * 3, z, images=frames)
    np.testing.assert_allclose(knots2, want.knots, atol=1e-5)
    with pytest.raises(ValueError, match=r"images: this policy sees \['corner3_image'\]"):
        exported.plan(s[0], "reach the goal")
    with pytest.raises(ValueError, match=r"images: expected \[1, 32, 32, 3\] uint8"):
        exported.plan(s[0], "reach the goal", images=frames[0, :, :8])


def test_pixel_policy_evaluates_from_rendered_frames(pixel_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    code = evaluate.main(
        [
            "--model",
            str(pixel_model),
            "--tasks",
            "reach",
            "--episodes",
            "2",
            "--lockstep",
            "2",
            "--replan-every",
            "8",
            "--workers",
            "1",
            "--latency-calls",
            "3",
            "--null-language",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    r = json.loads(out.read_text())
    assert r["config"]["image_keys"] == [KEY] and r["config"]["null_language"]
    assert r["latency_ms"]["p50"] > 0


def test_camera_thread_never_blocks_the_tick() -> None:
    robot = MetaWorldRobot("reach-v3", camera=Camera(size=SIZE), camera_hz=20.0)
    try:
        obs = robot.reset()
        assert robot.state_dim == PROPRIO_DIM and obs.state.shape == (PROPRIO_DIM,)
        assert obs.images is not None and obs.images[KEY].shape == (SIZE, SIZE, 3)
        assert obs.frame_step == 0
        # the thread's frame is the frame the evaluation renders of the same state
        same = MetaWorldTask("reach-v3", camera=Camera(size=SIZE))
        same.reset(0)
        np.testing.assert_array_equal(obs.images[KEY], same.render())
        same.close()
        worst = 0.0
        t_end = time.perf_counter() + 0.6
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            robot.act(np.zeros(4, dtype=np.float32))
            obs = robot.observe()
            worst = max(worst, time.perf_counter() - t0)
            time.sleep(0.0125)
        stats = robot.camera_stats()
        assert stats["frames"] >= 5  # about 20 Hz over 0.6 s
        assert obs.frame_step is not None and obs.frame_step <= robot.steps
        assert worst < 0.5  # a step never waits for a render (a render is 5-30 ms)
        assert "camera" in robot.outcome()
        # a second episode's first frame shows its own initial state, not the last one's
        obs = robot.reset()
        again = MetaWorldTask("reach-v3", camera=Camera(size=SIZE))
        again.reset(1)
        assert obs.images is not None and obs.frame_step == 0
        np.testing.assert_array_equal(obs.images[KEY], again.render())
        again.close()
    finally:
        robot.close()


def test_runner_plans_from_camera_frames(pixel_export: Path) -> None:
    robot = MetaWorldRobot("reach-v3", camera=Camera(size=SIZE))
    try:
        runner = RealtimeRunner(str(pixel_export), robot)
        report = runner.run("reach the goal", seconds=0.5)
    finally:
        robot.close()
    assert report.chunks >= 2 and sum(report.failures.values()) == 0
    assert report.outcome["camera"]["frames"] >= 2


def test_bad_camera_settings_are_refused_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "x.hdf5"
    code = demos.main(["metaworld", "--tasks", "reach", "--episodes-per-task", "1", "--images",
                       "--camera", "nope", "--out", str(out)])  # fmt: skip
    assert code == 2 and not out.exists()
    assert "reach-v3 has no camera 'nope'; it has [" in capsys.readouterr().err
    from elasticflow.benchmark import run

    assert run.main(["--model", "default", "--task", "reach-v3", "--camera-hz", "10"]) == 2
    assert "--camera-hz: the model is a state policy" in capsys.readouterr().err


def test_training_refuses_frames_of_two_cameras(image_data: Path, tmp_path: Path) -> None:
    import shutil

    from elasticflow.training.cameras import data_camera

    other = tmp_path / "other.hdf5"
    shutil.copy(image_data, other)
    with h5py.File(other, "r+") as f:
        env = json.loads(f["data"].attrs["env_args"])
        env["camera"]["fovy_deg"] = 45.0
        f["data"].attrs["env_args"] = json.dumps(env)
    base = [f"model.state_dim={PROPRIO_DIM}", "model.vision_encoder=keypoints",
            "train.state_keys=[proprio]", f"train.image_keys=[{KEY}]"]  # fmt: skip
    cfg = load_config("tiny", [*base, f"train.data=[{image_data},{other}]"])
    with pytest.raises(ValueError, match=r"other.hdf5 was rendered with camera .*one camera"):
        data_camera(cfg)
    cfg = load_config("tiny", [*base, f"train.data=[{image_data}]", "train.image_keys=[x_image]"])
    with pytest.raises(ValueError, match=r"the files hold the frames of camera 'corner3'"):
        data_camera(cfg)
