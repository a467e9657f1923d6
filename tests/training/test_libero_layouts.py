"""The two layouts users have LIBERO demonstrations in, read by the same command: the official
robomimic-style HDF5 files (as ``h5py`` writes them, frames bottom-up in the "opengl"
convention) and a LeRobot v3.0 dataset with the community's schema of the hub's LIBERO
datasets (written by ``elasticflow data lerobot``)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from elasticflow.benchmark import lerobot_data
from elasticflow.training.demo_file import DemoDataset

INSTRUCTION = "put the bowl on the plate"


def write_official(path: Path, demos: int = 2, length: int = 12, size: int = 8,
                   convention: str = "opengl") -> Path:  # fmt: skip
    """A file laid out as LIBERO's official datasets are: ``problem_info``, ``env_args`` with
    ``control_freq`` 20, ``macros_image_convention``, per demo ``actions``, ``states``,
    ``obs/{agentview_rgb, eye_in_hand_rgb, ee_pos, ee_ori, ee_states, gripper_states,
    joint_states}``; the frames' pixel (row r, column c) holds the values (r, c, demo)."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps(
            {"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite",
             "language_instruction": INSTRUCTION})  # fmt: skip
        data.attrs["env_args"] = json.dumps(
            {"type": 1, "env_name": "Libero_Tabletop_Manipulation",
             "env_kwargs": {"control_freq": 20, "camera_heights": size}})  # fmt: skip
        data.attrs["macros_image_convention"] = convention
        data.attrs["num_demos"] = demos
        for i in range(demos):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=rng.uniform(-1, 1, (length, 7)))
            g.create_dataset("states", data=rng.normal(size=(length, 79)))
            rows, cols = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
            frame = np.stack([rows, cols, np.full_like(rows, i)], axis=-1).astype(np.uint8)
            for key in ("agentview_rgb", "eye_in_hand_rgb"):
                g.create_dataset(f"obs/{key}", data=np.repeat(frame[None], length, axis=0))
            for key, dim in (("ee_pos", 3), ("ee_ori", 3), ("gripper_states", 2),
                             ("joint_states", 7)):  # fmt: skip
                g.create_dataset(f"obs/{key}", data=rng.normal(size=(length, dim)))
            g.create_dataset("obs/ee_states", data=rng.normal(size=(length, 6)))
            g.attrs["num_samples"] = length
    return path


KEYS = ["ee_pos", "ee_ori", "gripper_states"]
CAMS = ["agentview_rgb", "eye_in_hand_rgb"]


def test_official_files_read_upright_with_their_instruction_and_rate(tmp_path: Path) -> None:
    ds = DemoDataset(write_official(tmp_path / "bowl_demo.hdf5"), state_keys=KEYS,
                     image_keys=CAMS)  # fmt: skip
    assert len(ds) == 2 and ds.control_hz == 20.0 and ds.action_dim == 7 and ds.state_dim == 8
    assert ds.instructions == [INSTRUCTION]
    img = ds.demos[1].obs["agentview_rgb"][0]
    # turned by 180 degrees: the stored last row and column come first
    assert img[0, 0].tolist() == [7, 7, 1] and img[7, 0].tolist() == [0, 7, 1]
    upright = DemoDataset(write_official(tmp_path / "u.hdf5", convention="opencv"),
                          state_keys=KEYS, image_keys=CAMS)  # fmt: skip
    assert upright.demos[1].obs["agentview_rgb"][0][0, 0].tolist() == [0, 0, 1]


def test_an_unknown_image_convention_is_refused(tmp_path: Path) -> None:
    path = write_official(tmp_path / "x.hdf5", convention="directx")
    with pytest.raises(ValueError, match=r"x\.hdf5.*macros_image_convention.*'directx'"):
        DemoDataset(path, state_keys=KEYS, image_keys=CAMS)


@pytest.mark.slow
def test_lerobot_layout_has_the_community_schema(tmp_path: Path) -> None:
    src = write_official(tmp_path / "bowl_demo.hdf5")
    out = tmp_path / "libero_lerobot"
    assert lerobot_data.main([str(src), "--out", str(out)]) == 0
    info = json.loads((out / "meta" / "info.json").read_text())
    feats = info["features"]
    assert feats["observation.state"]["shape"] == [8]
    assert feats["action"]["shape"] == [7]
    assert feats["observation.images.image"]["dtype"] == "video"
    assert feats["observation.images.wrist_image"]["shape"] == [8, 8, 3]
    assert "observation.environment_state" not in feats  # the official files hold no poses
    assert info["fps"] == 20
    # the same training command reads it back: the state is ee_pos, ee_ori, gripper_states
    back = DemoDataset(out, state_keys=["observation.state"],
                       image_keys=["observation.images.image"])  # fmt: skip
    first = DemoDataset(src, state_keys=KEYS)
    np.testing.assert_allclose(back.state(0), first.state(0), atol=1e-6)
    assert back.instructions == [INSTRUCTION]
    frame = back.demos[1].obs["observation.images.image"][0]
    # upright in the dataset (AV1 is lossy: the corner's values within a few levels)
    assert abs(int(frame[0, 0, 0]) - 7) <= 3 and abs(int(frame[7, 7, 0]) - 0) <= 3
