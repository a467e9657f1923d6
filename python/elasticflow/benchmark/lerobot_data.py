"""``elasticflow data lerobot``: demonstrations (HDF5) written as a LeRobotDataset v3.0 folder.

    elasticflow data lerobot data/metaworld_mt50.hdf5 --out data/lerobot/metaworld_mt50

Every HDF5 obs key becomes ``observation.<key>``, a camera ``<name>_image`` the AV1 video
``observation.images.<name>``. A Meta-World recording follows LeRobot's convention: the arm's
proprioception (8-D) is ``observation.state``, the whole 39-D observation
``observation.environment_state``;
the instructions become LeRobot tasks, the control rate its ``fps``. A LIBERO recording (the
official files or ``elasticflow data libero``'s) follows the community's schema of the LIBERO
datasets on the hub: ``observation.images.image`` (agentview), ``observation.images.wrist_image``,
the 8-D ``observation.state`` (end-effector position, axis-angle, two gripper joints), 7-D
``action``, frames upright (the official files' bottom-up frames turned by 180 degrees).
The folder loads in lerobot's own ``LeRobotDataset(repo_id, root=...)`` (tests/lerobot) and
in ``elasticflow train`` (``train.data: [folder]``). It is written into a temporary folder
beside ``--out`` and renamed into place, so an interrupted run leaves no half dataset.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from elasticflow.benchmark.metaworld import proprio
from elasticflow.checks import InputError
from elasticflow.outputs import check_free_space, check_output
from elasticflow.training.cameras import HUB_IMAGE_KEYS, IMAGE_KEYS
from elasticflow.training.demo_file import DemoDataset
from elasticflow.training.lerobot_dataset import (
    SIDECAR,
    VIDEO_CODECS,
    is_lerobot_dataset,
    lerobot_key,
    write_lerobot_dataset,
)

__all__ = ["main"]

WRITER = "elasticflow data lerobot"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="elasticflow data lerobot",
        description="Write HDF5 demonstrations as a LeRobotDataset v3.0 folder.",
    )
    p.add_argument("inputs", nargs="+", help="HDF5 demonstration file(s)")
    p.add_argument("--out", required=True, help="the dataset folder to create")
    p.add_argument(
        "--state-keys",
        nargs="+",
        default=None,
        help="HDF5 obs keys to write as low-dim features (default: every one)",
    )
    p.add_argument(
        "--image-keys",
        nargs="*",
        default=None,
        help="HDF5 image keys to write as videos (default: the recorded camera's)",
    )
    p.add_argument(
        "--video-codec",
        choices=sorted(VIDEO_CODECS),
        default="av1",
        help="video codec (default av1, LeRobot's default)",
    )
    p.add_argument("--robot-type", default=None, help="info.json robot_type (default none)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace --out if it is a dataset this command wrote")  # fmt: skip
    return p


def _env_args(paths: list[str]) -> dict[str, object] | None:
    """The first file's recording ``env_args`` (render settings), if any."""
    import h5py  # type: ignore[import-untyped]

    with h5py.File(paths[0], "r") as f:
        raw = f["data"].attrs.get("env_args") if "data" in f else None
    env = json.loads(raw) if isinstance(raw, (str, bytes)) else None
    return env if isinstance(env, dict) else None


def _metaworld_features(ds: DemoDataset) -> dict[str, str] | None:
    """LeRobot's convention for a Meta-World recording: the arm's proprioception (hand
    position and gripper, now and one step earlier) is ``observation.state``, the whole 39-D
    observation (objects and goal included) ``observation.environment_state``, which LeRobot's
    ACT and Diffusion Policy need without a camera. The proprioception is computed from the
    state where the file does not hold it."""
    if ds.state_keys is None or "state" not in ds.state_keys:
        return None
    for demo in ds.demos:
        if "proprio" not in demo.obs:
            demo.obs["proprio"] = proprio(demo.obs["state"])
    names = {"proprio": "observation.state", "state": "observation.environment_state"}
    names |= {k: lerobot_key(k, False) for k in ds.state_keys if k not in names}
    return names


#: LIBERO's obs keys -> the community's LeRobot features (the LIBERO datasets on the hub).
LIBERO_CAMERAS = {IMAGE_KEYS[view]: HUB_IMAGE_KEYS[view] for view in IMAGE_KEYS}
LIBERO_STATE = ("ee_pos", "ee_ori", "gripper_states")


def is_libero_recording(keys: list[str]) -> bool:
    """Whether a file's obs keys are LIBERO's layout (the official files' and ``elasticflow
    data libero``'s)."""
    return set(LIBERO_STATE) <= set(keys)


def _libero_features(ds: DemoDataset) -> dict[str, str]:
    """The community's schema of the LIBERO datasets on the hub: ``observation.state`` is the
    8-D end-effector position, axis-angle and two gripper joints; the object poses of
    ``elasticflow data libero`` (``object_slots``) go to ``observation.environment_state``,
    where LeRobot's policies read a state beyond the robot's; nothing else is written."""
    for demo in ds.demos:
        demo.obs["libero_state"] = np.concatenate([demo.obs[k] for k in LIBERO_STATE], axis=1)
    names = {"libero_state": "observation.state"}
    if ds.demos and "object_slots" in ds.demos[0].obs:
        names["object_slots"] = "observation.environment_state"
    return names


def _obs_keys(path: str) -> list[str]:
    """The obs keys of the first demo of an HDF5 file (empty when it has none)."""
    import h5py

    with h5py.File(path, "r") as f:
        data = f.get("data")
        demos = sorted(data.keys()) if isinstance(data, h5py.Group) else []
        obs = data[demos[0]].get("obs") if demos else None
        return sorted(obs.keys()) if isinstance(obs, h5py.Group) else []


def _check_out(out: Path, inputs: list[str], overwrite: bool) -> None:
    """Refuses an ``--out`` that exists, unless ``--overwrite`` and this command wrote it."""
    check_output("--out", out, inputs=inputs, folder=True, overwrite=overwrite)
    if not out.exists():
        return
    ours = False
    if is_lerobot_dataset(out) and (out / SIDECAR).is_file():
        try:
            ours = json.loads((out / SIDECAR).read_text()).get("written_by") == WRITER
        except (OSError, ValueError, AttributeError):
            ours = False
    if not overwrite:
        raise InputError(f"--out: {out} exists; pass --overwrite to replace it")
    if not ours:
        raise InputError(f"--out: {out} exists and is not a dataset `{WRITER}` wrote; not replaced")


def main(argv: list[str] | None = None) -> int:
    """``elasticflow data lerobot ...``; returns the exit code."""
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    try:
        _check_out(out, args.inputs, args.overwrite)
        env = _env_args(args.inputs)
        image_keys = args.image_keys
        if image_keys is None:
            cam = (env or {}).get("camera")
            image_keys = [f"{cam['name']}_image"] if isinstance(cam, dict) else []
        libero = is_libero_recording(_obs_keys(args.inputs[0]))
        state_keys = args.state_keys
        cameras = None
        if libero:  # the community's schema (module docstring)
            have = _obs_keys(args.inputs[0])
            if args.image_keys is None:
                image_keys = [k for k in LIBERO_CAMERAS if k in have]
            cameras = LIBERO_CAMERAS
            if state_keys is None:
                state_keys = [*LIBERO_STATE, *(["object_slots"] if "object_slots" in have else [])]
        ds = DemoDataset(args.inputs, state_keys=state_keys, image_keys=image_keys)
        low_dim = _metaworld_features(ds) if (env or {}).get("env_name") == "metaworld" else None
        if libero and args.state_keys is None:
            low_dim = _libero_features(ds)
        frames = ds.num_steps * (ds.image_shape[0] * ds.image_shape[1] if ds.image_shape else 0)
        check_free_space("--out", out, ds.num_steps * 4 * (ds.state_dim + 16) + frames // 4)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
        try:
            write_lerobot_dataset(ds, tmp / "ds", env_args=env, video_codec=args.video_codec,
                                  robot_type=args.robot_type, low_dim=low_dim,
                                  cameras=cameras)  # fmt: skip
            if out.exists():
                shutil.rmtree(out)
            (tmp / "ds").rename(out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    except (ValueError, ImportError, OSError) as e:
        print(f"elasticflow data lerobot: {e}", file=sys.stderr)
        return 2
    print(
        f"wrote {out}: LeRobotDataset v3.0, {len(ds.demos)} episodes, {ds.num_steps} frames, "
        f"{len(ds.instructions)} tasks, {ds.control_hz:g} fps, cameras {list(image_keys)}, "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
