"""LeRobotDataset v3.0 folders without lerobot: ``elasticflow data lerobot`` writes them, the
reader (``DemoDataset``, so ``elasticflow train``) takes them back, and bad folders are refused
naming the file and the key. lerobot's own loader reading these folders is tested in the
LeRobot environment (plugins/lerobot_policy_elasticflow/tests)."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from elasticflow.training.demo_file import DemoDataset
from elasticflow.training.lerobot_dataset import is_lerobot_dataset, read_lerobot_dataset

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

RunCli = Callable[[list[str], pytest.CaptureFixture[str]], tuple[int, str]]


def _write(run_cli: RunCli, capsys: pytest.CaptureFixture[str], src: Path, out: Path,
           *extra: str) -> Path:  # fmt: skip
    code, text = run_cli(["data", "lerobot", str(src), "--out", str(out), *extra], capsys)
    assert code == 0, text
    return out


@pytest.fixture
def lerobot_folder(
    demo_file: Path, tmp_path: Path, run_cli: RunCli, capsys: pytest.CaptureFixture[str]
) -> Path:
    return _write(run_cli, capsys, demo_file, tmp_path / "ds")


def test_round_trip_keeps_every_value(lerobot_folder: Path, demo_file: Path) -> None:
    a = DemoDataset(demo_file)
    b = DemoDataset(lerobot_folder, state_keys=["observation.goal", "observation.state"])
    assert is_lerobot_dataset(lerobot_folder)
    assert b.control_hz == a.control_hz and b.instructions == a.instructions
    assert len(a.demos) == len(b.demos)
    for x, y in zip(a.demos, b.demos, strict=True):
        assert np.array_equal(x.actions, y.actions) and x.instruction == y.instruction
        assert np.array_equal(x.obs["state"], y.obs["observation.state"])
        assert np.array_equal(x.obs["goal"], y.obs["observation.goal"])
    assert np.array_equal(a.state(1), b.state(1))  # the same keys, in the same order


def test_the_layout_is_lerobots(lerobot_folder: Path) -> None:
    info = json.loads((lerobot_folder / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["total_episodes"] == 9 and info["total_frames"] == 540
    assert {"action", "observation.state", "timestamp", "frame_index", "episode_index", "index",
            "task_index"} <= set(info["features"])  # fmt: skip
    data = pq.read_table(lerobot_folder / "data/chunk-000/file-000.parquet")
    assert data.column("index").to_pylist() == list(range(540))
    assert data.schema.field("action").type == pa.list_(pa.float32(), 3)
    tasks = pq.read_table(lerobot_folder / "meta/tasks.parquet")
    meta = json.loads(tasks.schema.metadata[b"pandas"])  # pandas restores "task" as the index
    assert meta["index_columns"] == ["task"] and tasks.num_rows == 3
    eps = pq.read_table(lerobot_folder / "meta/episodes/chunk-000/file-000.parquet")
    assert eps.column("dataset_to_index").to_pylist()[:3] == [60, 120, 180]
    stats = json.loads((lerobot_folder / "meta/stats.json").read_text())
    assert set(stats["action"]) >= {"min", "max", "mean", "std", "count", "q01", "q99"}


def _image_file(path: Path, length: int = 12) -> Path:
    import h5py

    yy, xx = np.mgrid[0:64, 0:64]
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["control_hz"] = 10.0
        for i in range(2):
            g = data.create_group(f"demo_{i}")
            g.attrs["instruction"] = f"task {i}"
            g.create_dataset("actions", data=np.full((length, 2), i, np.float32))
            g.create_dataset("obs/state", data=np.zeros((length, 3), np.float32))
            frames = np.stack(
                [np.stack([(xx * 4 + t * 8) % 256, yy * 4, np.full_like(xx, 40 * i)], axis=-1)
                 for t in range(length)]
            ).astype(np.uint8)  # fmt: skip
            g.create_dataset("obs/cam_image", data=frames)
    return path


@pytest.mark.slow
@pytest.mark.parametrize("codec", ["av1", "h264"])
def test_camera_frames_go_through_a_video(
    tmp_path: Path, run_cli: RunCli, capsys: pytest.CaptureFixture[str], codec: str
) -> None:
    src = _image_file(tmp_path / "img.hdf5")
    out = _write(run_cli, capsys, src, tmp_path / "ds", "--image-keys", "cam_image",
                 "--video-codec", codec)  # fmt: skip
    assert (out / "videos/observation.images.cam/chunk-000/file-000.mp4").is_file()
    a = DemoDataset(src, image_keys=["cam_image"])
    b = DemoDataset(out, image_keys=["observation.images.cam"])
    for x, y in zip(a.demos, b.demos, strict=True):
        got, want = y.obs["observation.images.cam"], x.obs["cam_image"]
        assert got.shape == want.shape and got.dtype == np.uint8
        assert np.abs(got.astype(int) - want.astype(int)).mean() < 12  # lossy, same frames
    # without load_images the video is found, not decoded
    assert (
        "observation.images.cam"
        not in DemoDataset(out, image_keys=["observation.images.cam"], load_images=False)
        .demos[0]
        .obs
    )


# -- bad folders ------------------------------------------------------------------------------


def _rewrite(path: Path, fn: Callable[[dict[str, list[object]]], dict[str, list[object]]]) -> None:
    table = pq.read_table(path)
    cols = fn({k: table.column(k).to_pylist() for k in table.column_names})
    pq.write_table(pa.table(cols), path)


DATA = "data/chunk-000/file-000.parquet"


def _drop_action(c: dict[str, list[object]]) -> dict[str, list[object]]:
    return {k: v for k, v in c.items() if k != "action"}


def _gap(c: dict[str, list[object]]) -> dict[str, list[object]]:
    c["frame_index"][3] = 7
    return c


def _two_tasks(c: dict[str, list[object]]) -> dict[str, list[object]]:
    c["task_index"][5] = 1 - int(c["task_index"][5])  # type: ignore[call-overload]
    return c


def _nan(c: dict[str, list[object]]) -> dict[str, list[object]]:
    c["action"][4] = [float("nan")] * 3
    return c


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: (d / "meta/info.json").write_text(
            (d / "meta/info.json").read_text().replace('"v3.0"', '"v2.1"')),
         "codebase_version 'v2.1'"),
        (lambda d: (d / "meta/info.json").write_text(
            (d / "meta/info.json").read_text().replace('"fps": 20', '"fps": -3')), "fps"),
        (lambda d: (d / "meta/tasks.parquet").unlink(), "tasks.parquet: missing"),
        (lambda d: _rewrite(d / DATA, _drop_action), "missing column(s) ['action']"),
        (lambda d: _rewrite(d / DATA, _gap), "frame_index must run"),
        (lambda d: _rewrite(d / DATA, _two_tasks), "has 2 tasks"),
        (lambda d: _rewrite(d / DATA, _nan), "action contains NaN/inf"),
        (lambda d: (d / DATA).write_bytes((d / DATA).read_bytes()[:100]), "cannot read as parquet"),
        (lambda d: shutil.rmtree(d / "data"), "no chunk-*/file-*.parquet"),
    ],
    ids=["version", "fps", "tasks", "column", "frame-gap", "two-tasks", "nan", "truncated",
         "no-data"],
)  # fmt: skip
def test_bad_folders_are_refused_naming_file_and_key(
    lerobot_folder: Path, edit: Callable[[Path], object], message: str
) -> None:
    edit(lerobot_folder)
    with pytest.raises(ValueError) as e:
        DemoDataset(lerobot_folder)
    assert message in str(e.value) and str(lerobot_folder) in str(e.value)


def test_unknown_keys_and_missing_videos_are_refused(
    tmp_path: Path, run_cli: RunCli, capsys: pytest.CaptureFixture[str], lerobot_folder: Path
) -> None:
    with pytest.raises(ValueError, match="not a low-dim feature"):
        DemoDataset(lerobot_folder, state_keys=["observation.nope"])
    with pytest.raises(ValueError, match="not a camera feature"):
        read_lerobot_dataset(lerobot_folder, image_keys=["observation.images.nope"])
    src = _image_file(tmp_path / "img.hdf5", length=6)
    out = _write(run_cli, capsys, src, tmp_path / "img", "--image-keys", "cam_image",
                 "--video-codec", "h264")  # fmt: skip
    shutil.rmtree(out / "videos")
    with pytest.raises(ValueError, match=r"file-000.mp4: missing \(the video of"):
        DemoDataset(out, image_keys=["observation.images.cam"])


def test_an_existing_out_is_kept(
    tmp_path: Path, run_cli: RunCli, capsys: pytest.CaptureFixture[str], lerobot_folder: Path,
    demo_file: Path,
) -> None:  # fmt: skip
    src = demo_file
    before = (lerobot_folder / "meta/info.json").read_bytes()
    code, text = run_cli(["data", "lerobot", str(src), "--out", str(lerobot_folder)], capsys)
    assert code == 2 and "exists; pass --overwrite" in text
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    code, text = run_cli(["data", "lerobot", str(src), "--out", str(other), "--overwrite"], capsys)
    assert code == 2 and "not a dataset" in text and (other / "notes.txt").read_text() == "keep me"
    code, text = run_cli(["data", "lerobot", str(src), "--out", str(lerobot_folder),
                          "--overwrite"], capsys)  # fmt: skip
    assert code == 0, text
    assert (lerobot_folder / "meta/info.json").read_bytes() == before  # same input, same output
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ds.")]  # no temporaries


@pytest.mark.slow
def test_elasticflow_train_reads_a_lerobot_folder(
    lerobot_folder: Path, tmp_path: Path, run_cli: RunCli, capsys: pytest.CaptureFixture[str]
) -> None:
    from elasticflow.modeling.inference import ChunkPolicy

    out = tmp_path / "run"
    code, text = run_cli(["train", "--config", "tiny", "--no-progress", "train.steps=4",
                          f"train.data=[{lerobot_folder}]", f"train.out_dir={out}",
                          "train.state_keys=[observation.state]", "model.action_dim=3",
                          "model.state_dim=4", "model.t_max=1.0"], capsys)  # fmt: skip
    assert code == 0, text
    p = ChunkPolicy(out / "last")
    assert p.meta["config"]["train"]["data"] == [str(lerobot_folder)]
    assert sorted(p.meta["instructions"]) == sorted(DemoDataset(lerobot_folder).instructions)
