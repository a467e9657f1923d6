"""LIBERO behind the suite protocol: tasks, official initial states, the scripted expert,
demonstrations in the official layout, evaluation and its refusals (real robosuite / MuJoCo)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest

from elasticflow.benchmark import demos, evaluate
from elasticflow.benchmark.libero import (
    LIBERO,
    OBSERVATION_KEYS,
    SETTLE_STEPS,
    SLOT_WIDTH,
    STATE_KEYS,
    STEP_LIMITS,
    LiberoTask,
    axis_angle,
    slot_names,
    suite_tasks,
)
from elasticflow.benchmark.suites import get_suite
from elasticflow.config import load_config
from elasticflow.training.demo_file import DemoDataset
from elasticflow.training.train import train

pytest.importorskip("libero.libero")

SOUP = "libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket"


def test_tasks_resolve_by_suite_index_and_name() -> None:
    assert len(LIBERO.resolve_tasks("libero_object")) == 10
    assert LIBERO.resolve_tasks("libero_object/0") == [SOUP]
    assert LIBERO.resolve_tasks(f"{SOUP},libero_object/0") == [SOUP]  # no duplicates
    assert len(LIBERO.resolve_tasks("libero_spatial,libero_goal")) == 20
    assert LIBERO.group_of(SOUP) == "libero_object"
    assert LIBERO.max_steps(SOUP) == STEP_LIMITS["libero_object"]
    assert LIBERO.max_steps("libero_object_swap/" + SOUP.partition("/")[2]) == 280
    for bad, said in (("libero_nope", "unknown LIBERO suite"), ("libero_object/10", "0-9"),
                      ("libero_object/pick_up_nothing", "no task"), (" , ", "empty")):  # fmt: skip
        with pytest.raises(ValueError, match=said):
            LIBERO.resolve_tasks(bad)
    assert get_suite("libero") is LIBERO
    with pytest.raises(ValueError, match="unknown suite"):
        get_suite("calvin")


def test_instructions_and_goals_come_from_the_suite() -> None:
    tasks = suite_tasks("libero_object")
    assert tasks[0].instruction == "pick up the alphabet soup and place it in the basket"
    assert tasks[0].goal == (("in", "alphabet_soup_1", "basket_1_contain_region"),)
    # the language-perturbed suite says the same task in other words (its BDDL's language)
    reworded = suite_tasks("libero_object_lan")[0].instruction
    assert reworded != tasks[0].instruction and "soup" in reworded
    with pytest.raises(ValueError, match="_lan"):
        LIBERO.instructions(SOUP, "paraphrase")
    long = suite_tasks("libero_10")[3].goal
    assert {p[0] for p in long} == {"close", "in"}


def test_axis_angle_is_robosuites() -> None:
    from robosuite.utils.transform_utils import quat2axisangle
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    for q in rng.normal(size=(20, 4)):
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(axis_angle(q), quat2axisangle(q.copy()), atol=1e-9)
        # the same rotation as the quaternion (scipy: x, y, z, w)
        back = Rotation.from_rotvec(axis_angle(q)).as_matrix()
        np.testing.assert_allclose(back, Rotation.from_quat(q).as_matrix(), atol=1e-9)
    np.testing.assert_array_equal(axis_angle([0, 0, 0, 1]), np.zeros(3))
    # continuous through w = 0, where the gripper points down
    a, b = axis_angle([1, 0, 0, 1e-6]), axis_angle([1, 0, 0, -1e-6])
    assert np.linalg.norm(a - b) < 1e-5


@pytest.mark.mujoco
def test_official_initial_states_reset_exactly() -> None:
    env = LiberoTask(SOUP)
    try:
        a, b = env.reset(3), env.reset(3)
        np.testing.assert_allclose(a.state, b.state, atol=1e-9)
        other = env.reset(4)
        assert not np.allclose(other.state, a.state)
        assert env.steps == 0  # the settling steps are not the episode's
        assert a.state.size == LIBERO.state_dim("libero_object") == env.state_dim
        assert a.obs is not None and set(a.obs) == set(OBSERVATION_KEYS)
        hub = np.concatenate([a.obs["ee_pos"], a.obs["ee_ori"], a.obs["gripper_states"]])
        np.testing.assert_array_equal(a.obs["observation.state"], hub)
        slots = a.obs["object_slots"].reshape(len(slot_names("libero_object")), SLOT_WIDTH)
        assert slots[:, -1].sum() == 7  # seven of the suite's eleven objects are in this scene
        soup = slots[slot_names("libero_object").index("alphabet_soup_1")]
        assert soup[-1] == 1 and 0.3 < np.linalg.norm(soup[3:7]) < 1.5
        assert not a.success
        fresh = env.reset_random(0)
        assert not np.allclose(fresh.state, a.state)
        start = env.reset(3)
        assert start.obs is not None
        assert not start.obs["ee_vel"].any() and not start.obs["gripper_vel"].any()
        last = start
        for _ in range(5):
            r = env.step(np.array([0, 0, 1, 0, 0, 0, 1]))  # +z at full speed, closing
            assert r.obs is not None and last.obs is not None
            # the velocities are the last control step's change, in m/s
            np.testing.assert_allclose(
                r.obs["ee_vel"], (r.obs["ee_pos"] - last.obs["ee_pos"]) * 20.0, atol=1e-12
            )
            np.testing.assert_allclose(
                r.obs["gripper_vel"],
                (r.obs["gripper_states"] - last.obs["gripper_states"]) * 20.0,
                atol=1e-12,
            )
            last = r
        assert r.obs is not None
        assert r.obs["ee_pos"][2] - start.obs["ee_pos"][2] > 0.02  # the hand rose
        assert r.obs["ee_vel"][2] > 0.1  # rising, at more than 10 cm/s
        assert r.obs["gripper_vel"][0] < 0  # the fingers closing
        again = env.reset(3)  # a reset forgets the last episode's motion
        assert again.obs is not None and not again.obs["ee_vel"].any()
    finally:
        env.close()
    assert SETTLE_STEPS == 10


@pytest.mark.mujoco
@pytest.mark.slow
def test_expert_evaluation_on_official_states(tmp_path: Path) -> None:
    out = tmp_path / "expert.json"
    code = evaluate.main(["--suite", "libero", "--model", "expert", "--tasks", "libero_object/0",
                          "--episodes", "2", "--lockstep", "2", "--workers", "1",
                          "--json", str(out), "--plot", str(tmp_path / "e.png")])  # fmt: skip
    assert code == 0
    r = json.loads(out.read_text())
    assert r["tasks"][SOUP]["success_rate"] == 1.0
    assert r["groups"] == {"libero_object": {"success_rate": 1.0, "tasks": 1}}
    assert r["config"]["suite"] == "libero" and "--suite libero" in r["config"]["command"]
    assert (tmp_path / "e.png").stat().st_size > 1000


@pytest.fixture(scope="module")
def libero_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("libero") / "libero_object"
    code = demos.main(["libero", "--tasks", "libero_object/0", "--episodes-per-task", "2",
                       "--workers", "1", "--out", str(out)])  # fmt: skip
    assert code == 0
    return out


@pytest.mark.mujoco
@pytest.mark.slow
def test_demonstrations_in_the_official_layout(libero_data: Path) -> None:
    files = sorted(libero_data.glob("*.hdf5"))
    assert [f.name for f in files] == [SOUP.partition("/")[2] + "_demo.hdf5"]
    with h5py.File(files[0]) as f:
        data = f["data"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == (
            "pick up the alphabet soup and place it in the basket"
        )
        assert json.loads(data.attrs["env_args"])["env_kwargs"]["control_freq"] == 20
        assert data.attrs["macros_image_convention"] == "opengl"
        g = data["demo_0"]
        n = g["actions"].shape[0]
        assert g["actions"].shape == (n, 7) and g["states"].shape[0] == n
        for key, dim in (("ee_pos", 3), ("ee_ori", 3), ("ee_states", 6), ("gripper_states", 2),
                         ("joint_states", 7)):  # fmt: skip
            assert g["obs"][key].shape == (n, dim), key
        assert g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0
        # the recorded state replays: the first MuJoCo state is the observation's
        np.testing.assert_allclose(g["obs/ee_states"][:, :3], g["obs/ee_pos"][:])
    ds = DemoDataset(libero_data, state_keys=list(STATE_KEYS))
    assert len(ds) == 2 and ds.control_hz == 20.0 and ds.action_dim == 7
    assert ds.state_dim == LIBERO.state_dim("libero_object")
    summary = json.loads((libero_data / ".elasticflow-libero-data").read_text())
    assert summary["tasks"][SOUP]["kept"] == 2


@pytest.mark.mujoco
@pytest.mark.slow
def test_data_refuses_a_foreign_folder_and_keeps_its_own(
    libero_data: Path, tmp_path: Path, tree_bytes: Callable[[Path], dict[str, bytes]]
) -> None:
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    args = ["libero", "--tasks", "libero_object/0", "--episodes-per-task", "1", "--workers", "1"]
    assert demos.main([*args, "--out", str(foreign)]) == 2
    assert demos.main([*args, "--out", str(foreign), "--overwrite"]) == 2
    assert (foreign / "notes.txt").read_text() == "keep me"
    before = tree_bytes(libero_data)
    assert demos.main([*args, "--out", str(libero_data)]) == 2  # ours, but no --overwrite
    assert tree_bytes(libero_data) == before
    assert demos.main(["libero", "--tasks", "libero_nope", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


@pytest.mark.mujoco
@pytest.mark.slow
@pytest.mark.realtime
def test_state_policy_trains_evaluates_runs_and_bad_settings_are_refused(
    libero_data: Path, tmp_path: Path
) -> None:
    cfg = load_config(
        "libero-state",
        [f"train.data=[{libero_data}]", f"train.out_dir={tmp_path / 'run'}", "train.steps=30",
         "train.batch_size=16", "train.log_every=10", "train.ckpt_every=30", "train.threads=1",
         "model.hidden=32", "model.depth=1", "model.language_encoder=hash:32"],
    )  # fmt: skip
    train(cfg)
    ck = str(tmp_path / "run" / "last")
    out = tmp_path / "ev.json"
    base = ["--suite", "libero", "--model", ck, "--lockstep", "1", "--workers", "1"]
    code = evaluate.main([*base, "--tasks", "libero_object/0", "--episodes", "1",
                          "--json", str(out)])  # fmt: skip
    assert code == 0
    r = json.loads(out.read_text())
    assert r["tasks"][SOUP]["episodes"] == 1 and r["latency_ms"]["p50"] > 0
    bad = tmp_path / "bad.json"
    # another suite's objects make another state size
    assert evaluate.main([*base, "--tasks", "libero_spatial/0", "--json", str(bad)]) == 2
    assert evaluate.main([*base, "--tasks", "libero_object/0", "--perturb",
                          "--json", str(bad)]) == 2  # fmt: skip
    assert evaluate.main([*base, "--tasks", "libero_object/0", "--instructions", "paraphrase",
                          "--json", str(bad)]) == 2  # fmt: skip
    assert evaluate.main(["--suite", "libero", "--model", "expert:left", "--tasks",
                          "libero_object/0", "--json", str(bad)]) == 2  # fmt: skip
    assert not bad.exists()
    # a Meta-World policy has 4-D actions
    assert evaluate.main(["--suite", "libero", "--model", "default", "--tasks",
                          "libero_object/0", "--json", str(bad)]) == 2  # fmt: skip
    # and a LIBERO policy does not run on Meta-World
    assert evaluate.main(["--model", ck, "--tasks", "reach", "--json", str(bad)]) == 2
    assert not bad.exists()
    # the export drives the LIBERO robot through the RealtimeRunner at 20 Hz
    from elasticflow.benchmark import run
    from elasticflow.deploy import export

    model = tmp_path / "libero.pt"
    assert export.main([ck, "--out", str(model), "--format", "torchscript"]) == 0
    report = tmp_path / "run.json"
    assert run.main(["--model", str(model), "--task", "libero_object/0", "--seconds", "1",
                     "--json", str(report)]) == 0  # fmt: skip
    r = json.loads(report.read_text())
    assert r["steps"] >= 15 and r["failures"]["error"] == 0
    assert run.main(["--model", str(model), "--task", "libero_object/0", "--control-hz", "80",
                     "--seconds", "1"]) == 2  # fmt: skip
    assert run.main(["--model", str(model), "--task", "libero_object/99", "--seconds", "1"]) == 2


@pytest.fixture(scope="module")
def libero_image_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("libero_img") / "libero_object"
    code = demos.main(["libero", "--tasks", "libero_object/0", "--episodes-per-task", "1",
                       "--images", "--image-size", "32", "--workers", "1",
                       "--out", str(out)])  # fmt: skip
    assert code == 0
    return out


@pytest.mark.mujoco
def test_camera_thread_frames_equal_the_tasks_render() -> None:
    """The runner's camera thread renders with a plain ``mujoco.Renderer`` on its own copy of
    the state; its frames of both views are robosuite's offscreen render, pixel for pixel."""
    from elasticflow.benchmark.libero import PROPRIO_KEYS, LiberoRobot
    from elasticflow.training.cameras import libero_camera

    cam = libero_camera(32)
    task = LiberoTask(SOUP, camera=cam)
    robot = LiberoRobot(SOUP, seed=3, state_keys=PROPRIO_KEYS, camera=cam, camera_hz=5.0)
    try:
        task.reset(3)
        want = task.frames()
        obs = robot.reset()
        assert obs.images is not None and sorted(obs.images) == ["agentview_rgb", "eye_in_hand_rgb"]
        assert obs.state.shape == (8,) and obs.frame_step == 0
        got = np.stack([obs.images["agentview_rgb"], obs.images["eye_in_hand_rgb"]])
        assert got.shape == want.shape == (2, 32, 32, 3)
        assert want.std() > 5  # a scene, not a blank frame
        np.testing.assert_array_equal(got, want)
        # the wrist view is not the agentview
        assert np.abs(want[0].astype(int) - want[1].astype(int)).mean() > 5
    finally:
        robot.close()
        task.close()
    with pytest.raises(ValueError, match="LIBERO has no camera"):
        libero_camera(32, ["corner3"])
    from elasticflow.config import Camera

    with pytest.raises(ValueError, match="scene's own field of view"):
        LiberoTask(SOUP, camera=Camera("agentview", 32))


@pytest.mark.mujoco
@pytest.mark.slow
def test_camera_policy_trains_evaluates_and_runs_from_both_views(
    libero_image_data: Path, tmp_path: Path
) -> None:
    """The official layout's two views at 32 px -> a camera policy (8-D proprioception, no
    object poses) -> evaluation rendering both views -> export -> ``elasticflow run`` with the
    LIBERO camera thread."""
    files = sorted(libero_image_data.glob("*.hdf5"))
    with h5py.File(files[0]) as f:
        g = f["data/demo_0/obs"]
        assert g["agentview_rgb"].shape[1:] == (32, 32, 3)
        assert g["eye_in_hand_rgb"].shape[1:] == (32, 32, 3)
        env = json.loads(f["data"].attrs["env_args"])["env_kwargs"]
        assert env["camera_names"] == ["agentview", "robot0_eye_in_hand"]
        assert env["camera_heights"] == 32
    cfg = load_config(
        "libero-vision",
        [f"train.data=[{libero_image_data}]", f"train.out_dir={tmp_path / 'run'}",
         "train.steps=20", "train.batch_size=8", "train.log_every=10", "train.ckpt_every=20",
         "train.threads=1", "model.hidden=32", "model.depth=1", "model.image_dim=16",
         "model.language_encoder=hash:32"],
    )  # fmt: skip
    train(cfg)
    ck = tmp_path / "run" / "last"
    saved = json.loads((ck / "config.json").read_text())
    assert saved["camera"]["name"] == "agentview"
    assert saved["camera"]["more_views"] == ["robot0_eye_in_hand"]
    assert saved["camera"]["size"] == 32
    out = tmp_path / "ev.json"
    code = evaluate.main(["--suite", "libero", "--model", str(ck), "--tasks", "libero_object/0",
                          "--episodes", "1", "--lockstep", "1", "--workers", "1",
                          "--latency-calls", "3", "--json", str(out)])  # fmt: skip
    assert code == 0
    r = json.loads(out.read_text())
    assert r["tasks"][SOUP]["episodes"] == 1 and r["latency_ms"]["p50"] > 0
    # the camera is the views the image keys name, in their order
    from elasticflow.training.cameras import data_camera

    for keys, views in (
        ("[eye_in_hand_rgb]", ["robot0_eye_in_hand"]),
        ("[eye_in_hand_rgb, agentview_rgb]", ["robot0_eye_in_hand", "agentview"]),
    ):
        cam = data_camera(
            load_config(
                "libero-vision", [f"train.data=[{libero_image_data}]", f"train.image_keys={keys}"]
            )
        )
        assert cam is not None and [cam["name"], *cam.get("more_views", [])] == views
    from elasticflow.benchmark import run
    from elasticflow.deploy import export

    model = tmp_path / "libero_cam.pt"
    assert export.main([str(ck), "--out", str(model), "--format", "torchscript"]) == 0
    report = tmp_path / "run.json"
    assert run.main(["--model", str(model), "--task", "libero_object/0", "--seconds", "2",
                     "--camera-hz", "10", "--json", str(report)]) == 0  # fmt: skip
    r = json.loads(report.read_text())
    assert r["steps"] >= 20 and r["failures"]["error"] == 0
    cam = r["outcome"]["camera"]
    assert cam["frames"] >= 2 and cam["camera"]["more_views"] == ["robot0_eye_in_hand"]
    # a Meta-World camera policy does not run on LIBERO
    assert run.main(["--model", "elasticflow-mt10-vision", "--task", "libero_object/0",
                     "--seconds", "1"]) == 2  # fmt: skip


@pytest.mark.mujoco
@pytest.mark.slow
def test_camera_policy_of_the_hubs_lerobot_schema_evaluates(
    libero_image_data: Path, tmp_path: Path
) -> None:
    """A camera policy trained on the hub's LeRobot names (``observation.images.image``,
    ``observation.images.wrist_image``, 8-D ``observation.state``) gets the LIBERO camera from
    the dataset's features and is evaluated on LIBERO, fed the same names."""
    from elasticflow.benchmark import lerobot_data

    hub = tmp_path / "hub"
    assert lerobot_data.main([*map(str, sorted(libero_image_data.glob("*.hdf5"))),
                              "--out", str(hub)]) == 0  # fmt: skip
    keys = "[observation.images.image, observation.images.wrist_image]"
    cfg = load_config(
        "libero-vision",
        [f"train.data=[{hub}]", f"train.out_dir={tmp_path / 'run'}", "train.steps=10",
         "train.batch_size=8", "train.log_every=10", "train.ckpt_every=10", "train.threads=1",
         "model.hidden=32", "model.depth=1", "model.image_dim=16",
         "model.language_encoder=hash:32", "train.state_keys=[observation.state]",
         f"train.image_keys={keys}"],
    )  # fmt: skip
    train(cfg)
    ck = tmp_path / "run" / "last"
    cam = json.loads((ck / "config.json").read_text())["camera"]
    assert (cam["name"], cam["more_views"], cam["size"]) == (
        "agentview",
        ["robot0_eye_in_hand"],
        32,
    )
    out = tmp_path / "ev.json"
    code = evaluate.main(["--suite", "libero", "--model", str(ck), "--tasks", "libero_object/0",
                          "--episodes", "1", "--lockstep", "1", "--workers", "1",
                          "--latency-calls", "3", "--json", str(out)])  # fmt: skip
    assert code == 0 and json.loads(out.read_text())["tasks"][SOUP]["episodes"] == 1
    # and `elasticflow run` feeds it its own names from the camera thread
    from elasticflow.benchmark import run
    from elasticflow.deploy import export

    model = tmp_path / "hub.pt"
    assert export.main([str(ck), "--out", str(model), "--format", "torchscript"]) == 0
    report = tmp_path / "run.json"
    assert run.main(["--model", str(model), "--task", "libero_object/0", "--seconds", "1",
                     "--json", str(report)]) == 0  # fmt: skip
    r = json.loads(report.read_text())
    assert r["failures"]["error"] == 0 and r["outcome"]["camera"]["frames"] >= 1
