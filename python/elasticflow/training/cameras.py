"""The camera a demonstration file's frames were rendered with (docs/design.md section 8c).

A pixel policy's checkpoint and export keep its camera (:class:`~elasticflow.config.Camera`:
its views and render settings), so the evaluation and the runtime render what it saw. Meta-World
files (``elasticflow data metaworld --images``) record it in ``env_args["camera"]``. LIBERO
files, ours and the official datasets' (and the hub's LeRobot datasets of LIBERO), record no
camera block: their camera is the views their image keys name (:data:`IMAGE_KEYS`,
:data:`HUB_IMAGE_KEYS`) at the frames' size, with the scene's own look (:func:`libero_camera`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from elasticflow.config import Camera, Config
from elasticflow.training.demo_file import DemoDataset
from elasticflow.training.lerobot_dataset import is_lerobot_dataset, lerobot_key, read_sidecar

__all__ = [
    "HUB_IMAGE_KEYS",
    "IMAGE_KEYS",
    "camera_of_file",
    "check_camera",
    "data_camera",
    "libero_camera",
]

#: The cameras of a LIBERO camera policy and the observation keys the official files store
#: their frames under (``obs/agentview_rgb``, ``obs/eye_in_hand_rgb``).
IMAGE_KEYS: dict[str, str] = {"agentview": "agentview_rgb", "robot0_eye_in_hand": "eye_in_hand_rgb"}
#: The same cameras and the state as the community's LeRobot datasets of LIBERO (the hub's
#: schema; ``elasticflow data lerobot`` writes it): a policy trained on those names runs on
#: LIBERO under them.
HUB_IMAGE_KEYS: dict[str, str] = {
    "agentview": "observation.images.image",
    "robot0_eye_in_hand": "observation.images.wrist_image",
}


def libero_camera(size: int, views: Sequence[str] = tuple(IMAGE_KEYS)) -> Camera:
    """The camera settings of LIBERO frames: ``views`` (of :data:`IMAGE_KEYS`) at ``size``
    pixels, with the scene's own look (LIBERO's renders cost the same with shadows, reflections
    and skybox off: docs/libero/render.json), no field-of-view change, no goal marker."""
    views = list(views)
    if not views:
        raise ValueError("camera: a LIBERO camera policy needs at least one view")
    cam = Camera(views[0], int(size), None, 0.0, True, tuple(views[1:]))
    check_camera(cam)
    return cam


def check_camera(camera: Camera) -> None:
    """Raises ValueError unless ``camera`` is one :func:`libero_camera` makes."""
    unknown = [v for v in camera.views if v not in IMAGE_KEYS]
    if unknown:
        raise ValueError(f"camera: LIBERO has no camera {unknown}; it has {list(IMAGE_KEYS)}")
    if camera.fovy_deg is not None or camera.goal_marker_m != 0.0 or not camera.scene_effects:
        raise ValueError(
            "camera: LIBERO frames keep the scene's own field of view and look (fovy_deg None, "
            f"goal_marker_m 0, scene_effects true), got {camera.describe()}"
        )


def camera_of_file(
    image_keys: Sequence[str], frame_shape: Sequence[int], where: str
) -> Camera | None:
    """The camera of a LIBERO recording's frames (ours, the official datasets' or the hub's
    LeRobot ones): the views whose keys ``image_keys`` names (:data:`IMAGE_KEYS` or
    :data:`HUB_IMAGE_KEYS`, in that order) at the frames' size (``frame_shape`` ``[H, W, 3]``);
    ``None`` when the keys are not LIBERO's."""
    for names in (IMAGE_KEYS, HUB_IMAGE_KEYS):
        views = {k: v for v, k in names.items()}
        if image_keys and all(k in views for k in image_keys):
            break
    else:
        return None
    if len(frame_shape) != 3 or frame_shape[0] != frame_shape[1] or frame_shape[2] != 3:
        raise ValueError(
            f"{where}: LIBERO frames must be square RGB [H, H, 3], got {list(frame_shape)}"
        )
    return libero_camera(int(frame_shape[0]), [views[k] for k in image_keys])


def data_camera(cfg: Config) -> dict[str, Any] | None:
    """The render settings of the frames a config trains on, the same in every file, checked;
    ``None`` without image keys or for files that do not record them (robomimic's own). The
    checkpoint keeps them, so the evaluation and the runtime render what the policy saw.

    Meta-World files (``elasticflow data metaworld --images``) record them in
    ``env_args["camera"]``; LIBERO-layout files (ours and the official datasets) are known by
    their image keys (``agentview_rgb``, ``eye_in_hand_rgb``): the camera is those views, in
    ``train.image_keys`` order, at the frames' size (:func:`camera_of_file`)."""
    if not cfg.train.image_keys:
        return None
    found: list[tuple[Path, dict[str, Any] | None, list[str]]] = []
    for path in DemoDataset.expand(cfg.train.data):
        cam, recorded = _file_camera(path, cfg.train.image_keys)
        keys: list[str] = []
        if cam is not None and recorded:  # one camera, recorded with the frames (Meta-World)
            keys = [lerobot_key(cam.image_key, True) if is_lerobot_dataset(path)
                    else cam.image_key]  # fmt: skip
        elif cam is not None:  # LIBERO: the views the image keys name
            keys = list(cfg.train.image_keys)
        found.append((path, cam.describe() if cam is not None else None, keys))
    first = found[0][1]
    for path, cam, _ in found[1:]:
        if cam != first:
            raise ValueError(
                f"train.data: {path} was rendered with camera {cam}, "
                f"{found[0][0]} with {first}; train on frames of one camera"
            )
    if first is not None and cfg.train.image_keys != found[0][2]:
        raise ValueError(
            f"train.image_keys: {cfg.train.image_keys}; the files hold the frames of camera "
            f"{', '.join(map(repr, Camera.from_dict(first, '').views))} as {found[0][2]}"
        )
    return first


def _file_camera(path: Path, image_keys: list[str]) -> tuple[Any, bool]:
    """The :class:`~elasticflow.config.Camera` of one demonstration source (or ``None``), and
    whether the file recorded it (``env_args["camera"]``) rather than its image keys naming
    LIBERO's views."""
    import h5py  # type: ignore[import-untyped]

    shape: tuple[int, ...] = ()
    if is_lerobot_dataset(path):  # a LeRobot folder (`elasticflow data lerobot`'s, the hub's)
        env = read_sidecar(path)
        try:
            feats = json.loads((path / "meta" / "info.json").read_text()).get("features", {})
            got = feats.get(image_keys[0], {}).get("shape")
        except (OSError, ValueError, AttributeError):
            got = None  # the dataset reader has checked the file; not a camera we know
        if isinstance(got, list) and all(isinstance(n, int) for n in got):
            shape = tuple(got)
    else:
        with h5py.File(path, "r") as f:
            raw = f["data"].attrs.get("env_args") if "data" in f else None
            demos = sorted(k for k in f["data"] if k.startswith("demo_")) if "data" in f else []
            at = f"data/{demos[0]}/obs/{image_keys[0]}" if demos else ""
            if at and at in f and isinstance(f[at], h5py.Dataset):
                shape = tuple(f[at].shape[1:])
        try:
            env = json.loads(raw) if isinstance(raw, (str, bytes)) else None
        except ValueError:
            env = None
    cam = env.get("camera") if isinstance(env, dict) else None
    if isinstance(cam, dict):
        return Camera.from_dict(cam, f"{path}: env_args['camera']"), True
    return (camera_of_file(image_keys, shape, str(path)) if shape else None), False
