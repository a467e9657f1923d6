"""LeRobotDataset v3.0 folders, read and written without importing ``lerobot``.

The layout (LeRobot 0.6-0.7, ``codebase_version`` "v3.0")::

    meta/info.json                          fps, features (dtype, shape, names), file templates
    meta/stats.json                         per feature: min, max, mean, std, count, q01..q99
    meta/tasks.parquet                      task_index, task (the instruction strings)
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, data/video file and
                                            frame range, per-episode stats
    data/chunk-000/file-000.parquet         one row per frame: observation.*, action, timestamp,
                                            frame_index, episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4     camera frames, many episodes to a file (AV1 here)
    meta/elasticflow.json                   ours, optional: the recording's ``env_args``
                                            (render settings); LeRobot ignores it

:func:`read_lerobot_dataset` returns a folder's episodes (actions, the chosen low-dim
``observation.*`` features, camera frames, the instruction), every file and key checked before
use: a missing file or column, a shape that disagrees with ``info.json``, frame or episode
indices out of order, an episode with several tasks or a frame missing from its video is a
``ValueError`` naming the file and the key. :class:`elasticflow.training.demo_file.DemoDataset`
reads a folder through it, so ``elasticflow train`` takes one wherever it takes an HDF5 file.

:func:`write_lerobot_dataset` writes demonstrations (a ``DemoDataset``) as such a folder
(``elasticflow data lerobot``): HDF5 obs key ``k`` becomes ``observation.k``, an image key
``<camera>_image`` becomes the video ``observation.images.<camera>``.

Parquet is read and written with ``pyarrow``, videos with PyAV (``av``): the ``lerobot`` extra.
Units: ``fps`` and control rates in Hz, timestamps in seconds.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from elasticflow.checks import MAX_CONTROL_HZ

if TYPE_CHECKING:
    from elasticflow.training.demo_file import DemoDataset

__all__ = [
    "CODEBASE_VERSION",
    "LeRobotEpisode",
    "LeRobotEpisodes",
    "is_lerobot_dataset",
    "lerobot_key",
    "read_lerobot_dataset",
    "read_sidecar",
    "write_lerobot_dataset",
]

#: The dataset format version read and written.
CODEBASE_VERSION = "v3.0"
#: Columns every frame carries besides its features (LeRobot's "default features").
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
#: LeRobot's quantile statistics (``q01`` ... ``q99``).
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
#: The file name pattern of data, episode and video files.
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
#: Our own sidecar file (the recording's env_args); LeRobot ignores files it does not know.
SIDECAR = "meta/elasticflow.json"
#: Video codecs ``write_lerobot_dataset`` offers: LeRobot's default AV1 (SVT-AV1) and H.264.
VIDEO_CODECS = {"av1": "libsvtav1", "h264": "libx264"}
_LOW_DIM_DTYPES = ("float32", "float64", "int32", "int64")
_PANDAS_META = {
    "index_columns": ["task"],
    "column_indexes": [],
    "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
         "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode",
         "numpy_type": "object", "metadata": None},
    ],
    "creator": {"library": "pyarrow"},
}  # fmt: skip


def _pyarrow() -> tuple[Any, Any]:
    try:
        import pyarrow as pa  # type: ignore[import-untyped]
        import pyarrow.parquet as pq  # type: ignore[import-untyped]
    except ImportError as e:
        raise ImportError(
            "LeRobot datasets need pyarrow: pip install 'elasticflow[lerobot]'"
        ) from e
    return pa, pq


def _av() -> Any:
    try:
        import av
    except ImportError as e:
        raise ImportError(
            "LeRobot camera videos need PyAV: pip install 'elasticflow[lerobot]'"
        ) from e
    return av


def is_lerobot_dataset(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding ``meta/info.json`` (a LeRobot dataset)."""
    p = Path(path)
    return p.is_dir() and (p / "meta" / "info.json").is_file()


def lerobot_key(hdf5_key: str, image: bool) -> str:
    """The LeRobot feature name of an HDF5 obs key: ``state`` -> ``observation.state``,
    the image key ``corner3_image`` -> ``observation.images.corner3``."""
    if image:
        return "observation.images." + re.sub(r"_image$", "", hdf5_key)
    return "observation." + hdf5_key


@dataclass
class LeRobotEpisode:
    """One episode: ``actions`` ``[L, D]``, ``obs`` per feature (low-dim ``[L, S_key]`` in the
    file's dtype, frames uint8 ``[L, H, W, 3]``), its instruction."""

    index: int
    actions: np.ndarray
    obs: dict[str, np.ndarray]
    instruction: str


@dataclass
class LeRobotEpisodes:
    """What :func:`read_lerobot_dataset` returns."""

    root: Path
    fps: float
    state_keys: tuple[str, ...]
    image_keys: tuple[str, ...]
    episodes: list[LeRobotEpisode] = field(default_factory=list)
    env_args: dict[str, Any] | None = None


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise ValueError(f"{path}: missing (a LeRobot v3.0 dataset has meta/info.json, ...)")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not readable JSON: {e}") from None


def _read_info(root: Path) -> dict[str, Any]:
    """``meta/info.json``, checked: version, fps, the features' dtypes and shapes."""
    path = root / "meta" / "info.json"
    info = _load_json(path)
    if not isinstance(info, dict):
        raise ValueError(f"{path}: must hold a JSON object")
    version = info.get("codebase_version")
    if version != CODEBASE_VERSION:
        raise ValueError(
            f"{path}: codebase_version {version!r}; only {CODEBASE_VERSION!r} is read (convert "
            "an older dataset with lerobot's convert_dataset_v21_to_v30)"
        )
    fps = info.get("fps")
    if (
        isinstance(fps, bool)
        or not isinstance(fps, int | float)
        or not (math.isfinite(fps) and 0 < fps <= MAX_CONTROL_HZ)
    ):
        raise ValueError(f"{path}: fps must be a number in (0, {MAX_CONTROL_HZ:g}], got {fps!r}")
    feats = info.get("features")
    if not isinstance(feats, dict) or "action" not in feats:
        raise ValueError(f"{path}: features must be an object with an 'action' feature")
    for key, f in feats.items():
        shape = f.get("shape") if isinstance(f, dict) else None
        if (
            not isinstance(f, dict)
            or not isinstance(f.get("dtype"), str)
            or not (
                isinstance(shape, list)
                and shape
                and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape)
            )
        ):
            raise ValueError(
                f"{path}: features[{key!r}] needs a dtype and a shape of positive integers"
            )
    return info


def _files(root: Path, sub: str) -> list[Path]:
    """The ``chunk-*/file-*.parquet`` files under ``root/sub``, in order."""
    files = sorted((root / sub).glob("chunk-*/file-*.parquet"))
    if not files:
        raise ValueError(f"{root / sub}: no chunk-*/file-*.parquet files")
    return files


def _read_table(path: Path, columns: Sequence[str] | None = None) -> Any:
    _, pq = _pyarrow()
    try:
        table = pq.read_table(path)
    except Exception as e:  # pyarrow raises ArrowInvalid / OSError for damaged files
        raise ValueError(f"{path}: cannot read as parquet (truncated or corrupt?): {e}") from None
    missing = [c for c in columns or () if c not in table.column_names]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing}; it has {table.column_names}")
    return table


def _column(path: Path, table: Any, key: str, shape: Sequence[int]) -> np.ndarray:
    """Column ``key`` as an array ``[N, *shape]`` (a list column flattened), checked."""
    col = table.column(key).combine_chunks()
    try:
        if len(shape) == 1 and shape[0] >= 1 and hasattr(col, "flatten") and col.null_count == 0:
            values = np.asarray(col.flatten().to_numpy(zero_copy_only=False))
            arr = values.reshape(len(col), -1) if len(col) else values.reshape(0, shape[0])
        else:
            arr = np.asarray(col.to_numpy(zero_copy_only=False))
    except (ValueError, TypeError) as e:
        raise ValueError(f"{path}: column {key!r} is not numeric: {e}") from None
    if arr.dtype == object:
        raise ValueError(f"{path}: column {key!r} holds nulls or ragged rows")
    want = tuple(shape) if tuple(shape) != (1,) else ()
    if arr.shape[1:] != want and not (want == () and arr.shape[1:] == (1,)):
        raise ValueError(
            f"{path}: column {key!r} has rows of shape {arr.shape[1:]}, info.json says {shape}"
        )
    return arr.reshape(len(arr), *want) if want else arr.reshape(len(arr))


def _read_tasks(root: Path) -> dict[int, str]:
    path = root / "meta" / "tasks.parquet"
    if not path.is_file():
        raise ValueError(f"{path}: missing (the task strings)")
    table = _read_table(path, ["task_index", "task"])
    idx = _column(path, table, "task_index", [1])
    names = table.column("task").to_pylist()
    if any(not isinstance(n, str) or not n.strip() for n in names):
        raise ValueError(f"{path}: column 'task' must hold non-empty strings")
    if len(set(idx.tolist())) != len(idx):
        raise ValueError(f"{path}: task_index values repeat")
    return {int(i): str(n).strip() for i, n in zip(idx, names, strict=True)}


def _choose_keys(
    path: Path, feats: dict[str, Any], state_keys: Sequence[str] | None, image_keys: Sequence[str]
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The low-dim and camera features read: the given ones, checked to exist with the right
    kind, or by default every low-dim ``observation.*`` feature (sorted) and no camera."""
    cams = [k for k, f in feats.items() if f["dtype"] in ("video", "image")]
    low = sorted(
        k for k, f in feats.items()
        if k.startswith("observation.") and f["dtype"] in _LOW_DIM_DTYPES and len(f["shape"]) == 1
    )  # fmt: skip
    chosen = tuple(low) if state_keys is None else tuple(state_keys)
    for k in chosen:
        if k not in low:
            raise ValueError(f"{path}: state key {k!r} is not a low-dim feature; low-dim: {low}")
    for k in image_keys:
        if k not in cams:
            raise ValueError(f"{path}: image key {k!r} is not a camera feature; cameras: {cams}")
    return chosen, tuple(image_keys)


def read_lerobot_dataset(
    root: str | Path,
    state_keys: Sequence[str] | None = None,
    image_keys: Sequence[str] = (),
    load_images: bool = True,
) -> LeRobotEpisodes:
    """Every episode of the LeRobot v3.0 dataset at ``root``, checked (see the module doc).

    ``state_keys``: low-dim features concatenated into the state (``None``: every low-dim
    ``observation.*`` feature, sorted); ``image_keys``: camera features (``video`` or
    ``image`` dtype) whose frames are read (``load_images=False``: checked, not decoded)."""
    root = Path(root)
    info = _read_info(root)
    feats: dict[str, Any] = info["features"]
    info_path = root / "meta" / "info.json"
    if feats["action"]["dtype"] not in _LOW_DIM_DTYPES or len(feats["action"]["shape"]) != 1:
        raise ValueError(f"{info_path}: features['action'] must be a 1-D numeric vector")
    keys, cams = _choose_keys(info_path, feats, state_keys, image_keys)
    tasks = _read_tasks(root)
    columns = ["action", *keys, *INDEX_COLUMNS]
    for k in columns:
        if k not in feats and k not in INDEX_COLUMNS:
            raise ValueError(f"{info_path}: features lack {k!r}")
    out = LeRobotEpisodes(root, float(info["fps"]), keys, cams, env_args=read_sidecar(root))
    rows = _read_frames(root, feats, columns)
    episodes = _episode_table(root, cams)
    for ep, (start, stop) in _episode_ranges(root, rows).items():
        out.episodes.append(_episode(root, rows, ep, start, stop, keys, tasks))
    if cams and load_images:
        _attach_frames(root, out, episodes, feats)
    elif cams:
        for cam in cams:
            if feats[cam]["dtype"] == "video":
                _episode_video(root, episodes, cam, out.episodes[0].index)  # present, indexed
    return out


def read_sidecar(root: Path) -> dict[str, Any] | None:
    """The recording's ``env_args`` from ``meta/elasticflow.json``; ``None`` without one."""
    path = root / SIDECAR
    if not path.is_file():
        return None
    data = _load_json(path)
    env = data.get("env_args") if isinstance(data, dict) else None
    if env is not None and not isinstance(env, dict):
        raise ValueError(f"{path}: env_args must be an object")
    return env


def _read_frames(root: Path, feats: dict[str, Any], columns: list[str]) -> dict[str, np.ndarray]:
    """The frame columns of every data file, concatenated in ``index`` order."""
    parts: dict[str, list[np.ndarray]] = {c: [] for c in columns}
    for path in _files(root, "data"):
        table = _read_table(path, columns)
        for c in columns:
            shape = feats[c]["shape"] if c in feats else [1]
            parts[c].append(_column(path, table, c, shape))
    rows = {c: np.concatenate(v) for c, v in parts.items()}
    order = np.argsort(rows["index"], kind="stable")
    rows = {c: v[order] for c, v in rows.items()}
    if rows["index"].size == 0:
        raise ValueError(f"{root / 'data'}: the data files hold no frames")
    if np.any(np.diff(rows["index"]) != 1) or rows["index"][0] != 0:
        raise ValueError(f"{root / 'data'}: column 'index' must run 0, 1, 2, ... without gaps")
    return rows


def _episode_ranges(root: Path, rows: dict[str, np.ndarray]) -> dict[int, tuple[int, int]]:
    """Each episode's frame range, checked contiguous with ``frame_index`` 0..L-1."""
    ep = rows["episode_index"].astype(np.int64)
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
    stops = np.r_[starts[1:], ep.size]
    ranges: dict[int, tuple[int, int]] = {}
    for a, b in zip(starts, stops, strict=True):
        e = int(ep[a])
        if e in ranges:
            raise ValueError(f"{root / 'data'}: the frames of episode {e} are not contiguous")
        fi = rows["frame_index"][a:b]
        if not np.array_equal(fi, np.arange(b - a)):
            raise ValueError(
                f"{root / 'data'}: episode {e}: frame_index must run 0..{b - a - 1} in order"
            )
        ranges[e] = (int(a), int(b))
    return ranges


def _episode(
    root: Path, rows: dict[str, np.ndarray], ep: int, a: int, b: int,
    keys: tuple[str, ...], tasks: dict[int, str],
) -> LeRobotEpisode:  # fmt: skip
    task_ids = np.unique(rows["task_index"][a:b])
    if task_ids.size != 1:
        raise ValueError(
            f"{root / 'data'}: episode {ep} has {task_ids.size} tasks {task_ids.tolist()[:5]}; "
            "ElasticFlow conditions a demonstration on one instruction"
        )
    task = int(task_ids[0])
    if task not in tasks:
        raise ValueError(
            f"{root / 'data'}: episode {ep}: task_index {task} is not in meta/tasks.parquet"
        )
    obs = {k: np.asarray(rows[k][a:b]).reshape(b - a, -1) for k in keys}
    return LeRobotEpisode(ep, np.asarray(rows["action"][a:b]), obs, tasks[task])


def _episode_table(root: Path, cams: tuple[str, ...]) -> dict[int, dict[str, Any]]:
    """``meta/episodes``: per episode its row (the video file and start time per camera)."""
    want = ["episode_index", "length"]
    for cam in cams:
        want += [f"videos/{cam}/chunk_index", f"videos/{cam}/file_index",
                 f"videos/{cam}/from_timestamp"]  # fmt: skip
    out: dict[int, dict[str, Any]] = {}
    for path in _files(root, "meta/episodes"):
        table = _read_table(path, ["episode_index", "length"])
        names = [c for c in want if c in table.column_names]
        for row in table.select(names).to_pylist():
            out[int(row["episode_index"])] = row
    return out


def _episode_video(
    root: Path, episodes: dict[int, dict[str, Any]], cam: str, ep: int
) -> tuple[Path, float]:
    row = episodes.get(ep)
    where = root / "meta" / "episodes"
    if row is None:
        raise ValueError(f"{where}: no row for episode {ep}")
    keys = [f"videos/{cam}/{k}" for k in ("chunk_index", "file_index", "from_timestamp")]
    if any(row.get(k) is None for k in keys):
        raise ValueError(f"{where}: episode {ep} lacks {keys} (its video of {cam!r})")
    path = root / VIDEO_PATH.format(
        video_key=cam, chunk_index=int(row[keys[0]]), file_index=int(row[keys[1]])
    )
    if not path.is_file():
        raise ValueError(f"{path}: missing (the video of {cam!r} for episode {ep})")
    return path, float(row[keys[2]])


def _decode(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of a video file, uint8 ``[N, H, W, 3]``, and its time (s)."""
    av = _av()
    frames: list[np.ndarray] = []
    times: list[float] = []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                frames.append(frame.to_ndarray(format="rgb24"))
                times.append(float(frame.time if frame.time is not None else len(times)))
    except (av.error.FFmpegError, IndexError, OSError) as e:
        raise ValueError(f"{path}: cannot decode as video: {e}") from None
    if not frames:
        raise ValueError(f"{path}: holds no video frames")
    return np.stack(frames), np.asarray(times)


def _attach_frames(
    root: Path, out: LeRobotEpisodes, episodes: dict[int, dict[str, Any]],
    feats: dict[str, Any],
) -> None:  # fmt: skip
    """Decodes each camera's frames into the episodes (``obs[cam]`` uint8 ``[L, H, W, 3]``)."""
    fps = out.fps
    for cam in out.image_keys:
        shape = tuple(feats[cam]["shape"])
        if feats[cam]["dtype"] == "image":
            _attach_images(root, out, cam, shape)
            continue
        cache: dict[Path, tuple[np.ndarray, np.ndarray]] = {}
        for e in out.episodes:
            path, start = _episode_video(root, episodes, cam, e.index)
            if path not in cache:
                cache[path] = _decode(path)
            frames, times = cache[path]
            want = start + np.arange(len(e.actions)) / fps
            idx = np.clip(np.searchsorted(times, want - 0.5 / fps), 0, len(times) - 1)
            gap = np.abs(times[idx] - want)
            if np.any(gap > 0.5 / fps):
                step = int(np.argmax(gap > 0.5 / fps))
                raise ValueError(
                    f"{path}: no frame of {cam!r} at {want[step]:.4f} s (episode {e.index}, "
                    f"frame {step}); the video ends at {times[-1]:.4f} s"
                )
            pixels = frames[idx]
            if pixels.shape[1:] != shape:
                raise ValueError(
                    f"{path}: frames of {cam!r} are {pixels.shape[1:]}, info.json says {shape}"
                )
            e.obs[cam] = pixels


def _attach_images(root: Path, out: LeRobotEpisodes, cam: str, shape: tuple[int, ...]) -> None:
    """Frames of an ``image`` feature: PNG/JPEG bytes in the data files' ``cam`` column."""
    try:
        import io

        from PIL import Image
    except ImportError as err:
        raise ImportError("image features need Pillow: pip install pillow") from err
    pngs: list[Any] = []
    for path in _files(root, "data"):
        pngs += _read_table(path, [cam]).column(cam).to_pylist()
    for e in out.episodes:
        start = sum(len(x.actions) for x in out.episodes if x.index < e.index)
        frames = []
        for i, cell in enumerate(pngs[start : start + len(e.actions)]):
            data = cell.get("bytes") if isinstance(cell, dict) else None
            if not data:
                raise ValueError(f"{root / 'data'}: {cam!r} of episode {e.index} frame {i} holds "
                                 "no image bytes (images kept as files are not read)")  # fmt: skip
            frames.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
        pixels = np.stack(frames)
        if pixels.shape[1:] != shape:
            raise ValueError(f"{root / 'data'}: {cam!r} frames are {pixels.shape[1:]}, not {shape}")
        e.obs[cam] = pixels


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _stats(x: np.ndarray) -> dict[str, list[Any]]:
    """LeRobot's statistics of ``x`` ``[N, ...]`` over its first axis."""
    x64 = x.astype(np.float64)
    out: dict[str, list[Any]] = {
        "min": x64.min(axis=0).tolist(),
        "max": x64.max(axis=0).tolist(),
        "mean": x64.mean(axis=0).tolist(),
        "std": x64.std(axis=0).tolist(),
        "count": [int(x.shape[0])],
    }
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x64, q, axis=0).tolist()
    return out


def _image_stats(frames: np.ndarray) -> dict[str, list[Any]]:
    """Per-channel statistics of uint8 frames ``[N, H, W, 3]`` in ``[0, 1]``, shaped
    ``[3, 1, 1]`` as LeRobot keeps them (from about 2,000 frames evenly spaced; count: all)."""
    step = max(1, len(frames) // 2000)
    px = frames[::step].reshape(-1, frames.shape[-1]).astype(np.float64) / 255.0
    return {k: [[[v]] for v in vals] if k != "count" else vals
            for k, vals in (_stats(px) | {"count": [len(frames)]}).items()}  # fmt: skip


def _features(
    ds: DemoDataset, keys: list[str], names: dict[str, str], fps: float, codec: str,
    cameras: dict[str, str],
) -> dict[str, Any]:  # fmt: skip
    feats: dict[str, Any] = {}
    for key in keys:
        dim = int(ds.demos[0].obs[key].shape[1])
        feats[names[key]] = {"dtype": "float32", "shape": [dim],
                                          "names": [f"{key}_{i}" for i in range(dim)]}  # fmt: skip
    d = ds.action_dim
    feats["action"] = {"dtype": "float32", "shape": [d], "names": [f"action_{i}" for i in range(d)]}
    if ds.image_keys:
        assert ds.image_shape is not None
        h, w, c = ds.image_shape
        for key in ds.image_keys:
            feats[cameras[key]] = {
                "dtype": "video", "shape": [h, w, c], "names": ["height", "width", "channels"],
                "info": {"video.height": h, "video.width": w, "video.codec": codec,
                         "video.pix_fmt": "yuv420p", "video.fps": fps, "video.channels": c,
                         "has_audio": False, "video.g": 2, "video.crf": 30,
                         "is_depth_map": False},
            }  # fmt: skip
    for name, dtype in zip(INDEX_COLUMNS, ("float32", "int64", "int64", "int64", "int64"),
                           strict=True):  # fmt: skip
        feats[name] = {"dtype": dtype, "shape": [1], "names": None}
    return feats


def _encode(path: Path, frames: np.ndarray, fps: float, codec: str) -> None:
    """Writes uint8 frames ``[N, H, W, 3]`` as one MP4 (``codec``: a key of VIDEO_CODECS)."""
    av = _av()
    from fractions import Fraction

    rate = Fraction(fps).limit_denominator(1000)
    options = {"crf": "30", "g": "2"} | ({"preset": "12"} if codec == "av1" else {})
    with av.open(str(path), "w") as container:
        stream = container.add_stream(VIDEO_CODECS[codec], rate=rate, options=options)
        stream.width, stream.height = int(frames.shape[2]), int(frames.shape[1])
        stream.pix_fmt = "yuv420p"
        for i, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


@dataclass
class _Columns:
    """The frame table being built, and each episode's range."""

    frames: dict[str, list[np.ndarray]]
    ranges: list[tuple[int, int]]
    task_ids: list[int]


def _frame_columns(
    ds: DemoDataset, keys: list[str], names: dict[str, str], tasks: dict[str, int], fps: float
) -> _Columns:
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("action", *INDEX_COLUMNS)}
    for key in keys:
        cols[names[key]] = []
    ranges, task_ids, start = [], [], 0
    for e, demo in enumerate(ds.demos):
        n = len(demo)
        cols["action"].append(demo.actions.astype(np.float32))
        for key in keys:
            cols[names[key]].append(demo.obs[key].astype(np.float32))
        cols["timestamp"].append((np.arange(n) / fps).astype(np.float32))
        cols["frame_index"].append(np.arange(n, dtype=np.int64))
        cols["episode_index"].append(np.full(n, e, dtype=np.int64))
        cols["index"].append(np.arange(start, start + n, dtype=np.int64))
        cols["task_index"].append(np.full(n, tasks[demo.instruction], dtype=np.int64))
        ranges.append((start, start + n))
        task_ids.append(tasks[demo.instruction])
        start += n
    return _Columns(cols, ranges, task_ids)


def _arrow_table(columns: dict[str, np.ndarray]) -> Any:
    pa, _ = _pyarrow()
    arrays = {}
    for k, v in columns.items():
        if v.ndim == 2:
            flat = pa.array(v.reshape(-1))
            arrays[k] = pa.FixedSizeListArray.from_arrays(flat, v.shape[1])
        else:
            arrays[k] = pa.array(v)
    return pa.table(arrays)


def write_lerobot_dataset(
    ds: DemoDataset,
    out: str | Path,
    *,
    env_args: dict[str, Any] | None = None,
    video_codec: str = "av1",
    robot_type: str | None = None,
    low_dim: dict[str, str] | None = None,
    cameras: dict[str, str] | None = None,
) -> Path:
    """Writes ``ds``'s demonstrations as a LeRobot v3.0 dataset in the new folder ``out``
    (which must not exist; the caller checks and names the option). One data file, one
    episodes file, one video file per camera; ``env_args`` goes to ``meta/elasticflow.json``.

    ``low_dim``: the low-dim obs keys written, each to its LeRobot feature name (default:
    every state key ``k`` of ``ds`` to ``observation.k``); ``cameras``: each image key's
    feature name (default: :func:`lerobot_key`, ``corner3_image`` ->
    ``observation.images.corner3``)."""
    if video_codec not in VIDEO_CODECS:
        raise ValueError(f"video_codec: {video_codec!r}; choose from {sorted(VIDEO_CODECS)}")
    assert ds.state_keys is not None
    names = low_dim or {k: lerobot_key(k, False) for k in ds.state_keys}
    keys = list(names)
    if len(set(names.values())) != len(names) or "action" in names.values():
        raise ValueError(f"low_dim: feature names must be distinct, not 'action': {names}")
    cams = {k: (cameras or {}).get(k) or lerobot_key(k, True) for k in ds.image_keys}
    if len(set(cams.values())) != len(cams) or set(cams.values()) & set(names.values()):
        raise ValueError(f"cameras: feature names must be distinct: {cams}")
    _, pq = _pyarrow()
    root = Path(out)
    fps = float(ds.control_hz)
    instructions = sorted({d.instruction for d in ds.demos})
    tasks = {t: i for i, t in enumerate(instructions)}
    feats = _features(ds, keys, names, fps, video_codec, cams)
    cols = _frame_columns(ds, keys, names, tasks, fps)
    frames = {k: np.concatenate(v) for k, v in cols.frames.items()}
    (root / "meta").mkdir(parents=True)
    data_file = root / DATA_PATH.format(chunk_index=0, file_index=0)
    data_file.parent.mkdir(parents=True)
    pq.write_table(_arrow_table(frames), data_file)
    stats = {k: _stats(v.reshape(len(v), -1)) for k, v in frames.items()}
    video_rows = _write_videos(root, ds, fps, video_codec, cols, stats, cams)
    _write_episodes(root, frames, cols, instructions, video_rows, fps)
    _write_tasks(root, instructions)
    info = {
        "codebase_version": CODEBASE_VERSION, "fps": int(fps) if fps.is_integer() else fps,
        "features": feats, "total_episodes": len(ds.demos),
        "total_frames": len(frames["index"]),
        "total_tasks": len(instructions), "chunks_size": 1000, "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200, "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if ds.image_keys else None, "robot_type": robot_type,
        "splits": {"train": f"0:{len(ds.demos)}"},
    }  # fmt: skip
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4), encoding="utf-8")
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=4), encoding="utf-8")
    side = {"env_args": env_args, "written_by": "elasticflow data lerobot"}
    (root / SIDECAR).write_text(json.dumps(side, indent=1), encoding="utf-8")
    return root


def _write_videos(
    root: Path, ds: DemoDataset, fps: float, codec: str, cols: _Columns,
    stats: dict[str, Any], cameras: dict[str, str],
) -> dict[str, list[float]]:  # fmt: skip
    """One MP4 per camera (every episode in order); returns each camera's episode start times
    and adds its statistics to ``stats``."""
    starts: dict[str, list[float]] = {}
    for key in ds.image_keys:
        cam = cameras[key]
        pixels = np.concatenate([d.obs[key] for d in ds.demos])
        path = root / VIDEO_PATH.format(video_key=cam, chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True)
        _encode(path, pixels, fps, codec)
        starts[cam] = [a / fps for a, _ in cols.ranges]
        stats[cam] = _image_stats(pixels)
    return starts


def _write_episodes(
    root: Path, frames: dict[str, np.ndarray], cols: _Columns, names: list[str],
    video_starts: dict[str, list[float]], fps: float,
) -> None:  # fmt: skip
    pa, pq = _pyarrow()
    n = len(cols.ranges)
    table: dict[str, Any] = {
        "episode_index": pa.array(np.arange(n, dtype=np.int64)),
        "tasks": pa.array([[names[t]] for t in cols.task_ids], type=pa.list_(pa.string())),
        "length": pa.array([b - a for a, b in cols.ranges], type=pa.int64()),
        "data/chunk_index": pa.array([0] * n, type=pa.int64()),
        "data/file_index": pa.array([0] * n, type=pa.int64()),
        "dataset_from_index": pa.array([a for a, _ in cols.ranges], type=pa.int64()),
        "dataset_to_index": pa.array([b for _, b in cols.ranges], type=pa.int64()),
    }
    for cam, starts in video_starts.items():
        lengths = [(b - a) for a, b in cols.ranges]
        table[f"videos/{cam}/chunk_index"] = pa.array([0] * n, type=pa.int64())
        table[f"videos/{cam}/file_index"] = pa.array([0] * n, type=pa.int64())
        table[f"videos/{cam}/from_timestamp"] = pa.array(starts, type=pa.float64())
        table[f"videos/{cam}/to_timestamp"] = pa.array(
            [s + n_ / fps for s, n_ in zip(starts, lengths, strict=True)], type=pa.float64()
        )
    for key in ("action", *(k for k in frames if k.startswith("observation."))):
        per = [_stats(frames[key][a:b].reshape(b - a, -1)) for a, b in cols.ranges]
        for stat in per[0]:
            kind = pa.int64() if stat == "count" else pa.float64()
            table[f"stats/{key}/{stat}"] = pa.array([p[stat] for p in per], type=pa.list_(kind))
    table["meta/episodes/chunk_index"] = pa.array([0] * n, type=pa.int64())
    table["meta/episodes/file_index"] = pa.array([0] * n, type=pa.int64())
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True)
    pq.write_table(pa.table(table), path)


def _write_tasks(root: Path, names: list[str]) -> None:
    pa, pq = _pyarrow()
    table = pa.table({"task_index": pa.array(range(len(names)), type=pa.int64()),
                      "task": pa.array(names, type=pa.string())})  # fmt: skip
    # pandas metadata: LeRobot reads tasks.parquet with pandas and expects the task strings as
    # the index (the layout pandas writes for a DataFrame indexed by "task")
    table = table.replace_schema_metadata({"pandas": json.dumps(_PANDAS_META)})
    pq.write_table(table, root / "meta" / "tasks.parquet")
