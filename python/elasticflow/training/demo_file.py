"""Demonstrations on disk: reading the robomimic / LIBERO HDF5 layout into memory.

Layout read (robomimic, also used by LIBERO; docs/design.md section 5)::

    data/                      attrs: env_args (JSON), total, [problem_info (JSON)],
                                      [instruction], [control_hz],
                                      [macros_image_convention: "opengl" | "opencv"]
    data/demo_<i>/actions      [L, D] float
    data/demo_<i>/obs/<key>    [L, ...]  low-dim [L, S_key] or images uint8 [L, H, W, C]
    data/demo_<i>/...          attrs: num_samples, [instruction], [language_instruction]
    mask/<split>               optional robomimic filter key: list of demo names

:class:`DemoDataset` opens one or more files (a directory stands for its ``*.hdf5`` / ``*.h5``
files), lists their demos (in natural order, or those a robomimic filter key names), reads each
demo's actions, low-dim and image observations and language instruction into a :class:`Demo`, and
resolves the control rate the files declare. Every field is checked as it is read: a missing
key, a truncated file, NaN/inf, inconsistent shapes raise a :class:`ValueError` naming the file,
the demo and, where it applies, the key and the first bad step.

Frames of a file whose ``macros_image_convention`` is ``"opengl"`` (LIBERO's official files:
rows bottom-up, as MuJoCo renders) are turned by 180 degrees as they are read, the convention of
the community's LIBERO pipelines and LeRobot datasets, and of
:meth:`elasticflow.benchmark.libero.LiberoTask.render`.

Turning the loaded demos into training samples is :mod:`elasticflow.training.chunks`; their
normalisation statistics are :class:`elasticflow.modeling.normalization.NormStats`.

Bounds: every action and low-dim state value is real (integer or float, not complex),
finite and at most :data:`MAX_ABS_VALUE` in magnitude; a declared control rate is in
``(0, MAX_CONTROL_HZ]``; a data file is a regular file (a FIFO would block the open forever).

Units: rates in Hz; a demo step lasts ``1 / control_hz`` seconds.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py  # type: ignore[import-untyped]
import numpy as np
import numpy.typing as npt

from elasticflow.checks import MAX_CONTROL_HZ
from elasticflow.training.lerobot_dataset import is_lerobot_dataset, read_lerobot_dataset

__all__ = ["MAX_ABS_VALUE", "Demo", "DemoDataset"]

F32 = npt.NDArray[np.float32]

#: Largest magnitude of an action or low-dim state value read from a demonstration file (in the
#: file's units). Robot actions and states (joint angles, positions, velocities, forces) are far
#: below it; a value beyond it is a corrupt or mis-scaled file, and would overflow the float32
#: normalisation statistics.
MAX_ABS_VALUE = 1e6


@dataclass(eq=False)
class Demo:
    """One demonstration, fully in memory.

    ``actions``: float32 ``[L, D]``, one row per control step. ``obs``: per key ``[L, ...]``;
    low-dim keys float32 ``[L, S_key]`` (1-D keys become ``[L, 1]``), image keys uint8
    ``[L, H, W, C]`` as stored (absent when the dataset was built with ``load_images=False``).
    """

    file: Path
    name: str
    actions: F32
    obs: dict[str, np.ndarray]
    instruction: str

    def __len__(self) -> int:
        """Number of steps ``L``."""
        return int(self.actions.shape[0])


def _natural_key(name: str) -> tuple[str, int, str]:
    """Sort key putting ``demo_2`` before ``demo_10``."""
    m = re.fullmatch(r"(.*?)(\d+)", name)
    return (m.group(1), int(m.group(2)), name) if m else (name, -1, name)


def _attr_str(value: Any) -> str | None:
    """An HDF5 attribute as a stripped ``str`` (bytes decoded, 1-element arrays unwrapped);
    ``None`` when absent or empty."""
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        if value.size != 1:
            return None
        value = value.reshape(-1)[0]
    if isinstance(value, (bytes, np.bytes_)):
        value = value.decode("utf-8", errors="replace")
    if not isinstance(value, str):
        value = str(value)
    value = value.strip()
    return value or None


def _attr_json(value: Any, where: str) -> dict[str, Any] | None:
    """An attribute holding a JSON object (``env_args``, ``problem_info``)."""
    text = _attr_str(value)
    if text is None:
        return None
    try:
        out = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{where} is not valid JSON: {e}") from e
    return out if isinstance(out, dict) else None


def _first_bad_row(x: np.ndarray) -> tuple[int, int] | None:
    """``(step, count)`` of the first row of ``x`` (``[L, ...]``) with NaN/inf, and how many."""
    bad = ~np.isfinite(x.reshape(x.shape[0], -1)).all(axis=1)
    rows = np.flatnonzero(bad)
    return (int(rows[0]), int(rows.size)) if rows.size else None


def _is_real(dtype: np.dtype[Any]) -> bool:
    """Integer or floating point (not bool, complex, strings or objects)."""
    return bool(np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating))


def _check_values(at: str, what: str, raw: np.ndarray) -> F32:
    """``raw`` (``[L, N]``, real) as float32, checked finite and within ±:data:`MAX_ABS_VALUE`
    (in float64, before the cast could turn 1e39 into inf); the error names ``what`` (the
    key) and the first bad step."""
    wide = raw.astype(np.float64, copy=False)
    bad = _first_bad_row(wide)
    if bad is not None:
        raise ValueError(
            f"{at}: {what} contains NaN/inf, first at step {bad[0]} ({bad[1]} bad steps)"
        )
    big = np.abs(wide).max(axis=1) > MAX_ABS_VALUE if wide.size else np.zeros(0, bool)
    rows = np.flatnonzero(big)
    if rows.size:
        value = float(np.abs(wide[rows[0]]).max())
        raise ValueError(
            f"{at}: {what} has a value of magnitude {value:.3g} at step {int(rows[0])} "
            f"({rows.size} such steps); values must be within ±{MAX_ABS_VALUE:g}"
        )
    return wide.astype(np.float32)


def _attr_count(g: h5py.Group, key: str, at: str) -> int | None:
    """Integer attribute ``key`` of ``g`` (a scalar or 1-element array), ``None`` if absent."""
    if key not in g.attrs:
        return None
    v = np.asarray(g.attrs[key])
    first = v.reshape(-1)[0] if v.size == 1 else None
    whole = first is not None and (
        np.issubdtype(v.dtype, np.integer)
        or (np.issubdtype(v.dtype, np.floating) and float(first).is_integer())
    )
    if not whole:
        raise ValueError(f"{at}: attrs[{key!r}] must be a whole number, got {v.tolist()!r:.60}")
    return int(v.reshape(-1)[0])


def _file_control_hz(data: h5py.Group, path: Path) -> tuple[float | None, str]:
    """The control rate a file declares: ``data.attrs["control_hz"]``, else robomimic's
    ``env_args["env_kwargs"]["control_freq"]``; ``(None, "")`` if neither."""
    if "control_hz" in data.attrs:
        v = np.asarray(data.attrs["control_hz"])
        if v.size != 1 or not _is_real(v.dtype):
            raise ValueError(
                f"{path}: data.attrs['control_hz'] must be a number (Hz), got {v.tolist()!r:.60}"
            )
        return float(v.reshape(-1)[0]), "data.attrs['control_hz']"
    env = _attr_json(data.attrs.get("env_args"), f"{path}: data.attrs['env_args']")
    if env is not None:
        kwargs = env.get("env_kwargs")
        if isinstance(kwargs, dict) and isinstance(kwargs.get("control_freq"), (int, float)):
            return float(kwargs["control_freq"]), "env_args['env_kwargs']['control_freq']"
    return None, ""


def _image_flip(data: h5py.Group, path: Path) -> bool:
    """Whether the file's frames are stored bottom-up: LIBERO's official files say so with
    ``data.attrs["macros_image_convention"] = "opengl"`` (robosuite's convention, as MuJoCo
    renders). Such frames are turned by 180 degrees on reading, as the community's LIBERO
    pipelines and LeRobot datasets do, so every frame a policy sees is upright ("opencv")."""
    conv = _attr_str(data.attrs.get("macros_image_convention"))
    if conv is None or conv == "opencv":
        return False
    if conv == "opengl":
        return True
    raise ValueError(
        f"{path}: data.attrs['macros_image_convention'] must be 'opengl' or 'opencv', got "
        f"{conv!r:.40}"
    )


def _read_actions(at: str, g: h5py.Group) -> F32:
    """A demo's ``actions`` as float32 ``[L, D]``, checked: numeric, 2-D, ``L >= 1``, ``L``
    equal to ``attrs['num_samples']`` when given, finite (``at``: "<file>: demo <name>")."""
    if "actions" not in g or not isinstance(g["actions"], h5py.Dataset):
        raise ValueError(f"{at}: no 'actions' dataset; keys in the demo: {sorted(g.keys())}")
    ds = g["actions"]
    if ds.ndim != 2 or not _is_real(ds.dtype) or ds.shape[1] < 1:
        raise ValueError(
            f"{at}: actions must be a real [L, D] array (D >= 1), got {ds.dtype} {ds.shape}"
        )
    length = int(ds.shape[0])
    if length == 0:
        raise ValueError(f"{at}: actions has no steps")
    num_samples = _attr_count(g, "num_samples", at)
    if num_samples is not None and num_samples != length:
        raise ValueError(
            f"{at}: attrs['num_samples'] = {num_samples} but actions has "
            f"{length} rows (truncated demo?)"
        )
    return _check_values(at, "actions", np.asarray(ds[()]))


def _low_dim_keys(
    obs_group: Any, obs_keys: list[str], image_keys: tuple[str, ...]
) -> tuple[str, ...]:
    """The state keys chosen when none are given: the (sorted) ``obs_keys`` that are real
    2-D datasets, not uint8 and not image keys."""
    return tuple(
        k
        for k in obs_keys
        if k not in image_keys
        and isinstance(obs_group[k], h5py.Dataset)
        and obs_group[k].ndim == 2
        and obs_group[k].dtype != np.uint8
        and _is_real(obs_group[k].dtype)
    )


def _obs_dataset(
    at: str, obs_group: Any, obs_keys: list[str], key: str, length: int
) -> h5py.Dataset:
    """A demo's ``obs/<key>`` dataset, checked to exist and to have ``length`` steps."""
    if key not in obs_keys or not isinstance(obs_group[key], h5py.Dataset):
        raise ValueError(f"{at}: obs key {key!r} missing; available obs keys: {obs_keys}")
    ds = obs_group[key]
    if ds.ndim < 1:
        raise ValueError(f"{at}: obs/{key} is a scalar, not one row per step")
    if ds.shape[0] != length:
        raise ValueError(f"{at}: obs/{key} has {ds.shape[0]} steps but actions has {length}")
    return ds


class DemoDataset:
    """All demonstrations of one or more robomimic / LIBERO HDF5 files, loaded and checked.

    Args:
        paths: HDF5 file(s); a directory stands for its ``*.hdf5`` / ``*.h5`` files (sorted).
        state_keys: low-dim obs keys concatenated (in this order) into the state vector; ``None``
            takes every low-dim key (2-D, not uint8, not an image key) of the first demo, sorted.
        image_keys: image obs keys (uint8 ``[L, H, W, C]``, the same ``H, W, C`` for all).
        control_hz: the demos' control rate (Hz) for files that do not declare one; a file
            declares it in ``data.attrs["control_hz"]`` (or robomimic's
            ``env_args["env_kwargs"]["control_freq"]``). Every file must end up with the same
            rate, and a declared rate must equal this argument when both are given.
        filter_key: robomimic filter key (``mask/<filter_key>``, e.g. "train"): only those demos.
        default_instruction: instruction for demos without one (else that is an error).
        load_images: read the image arrays (``False``: check their keys/shapes only, no pixels).

    Instruction precedence per demo: ``demo.attrs["instruction"]``,
    ``demo.attrs["language_instruction"]``, ``data.attrs["problem_info"]["language_instruction"]``
    (LIBERO), ``data.attrs["instruction"]``, ``default_instruction``.

    Every problem raises a ``ValueError`` naming the file (and the demo, key, first bad step):
    a missing ``data`` group, ``actions`` or obs key (listing the available keys), a truncated
    or unreadable file, NaN/inf in actions or state, lengths or dimensions that disagree.
    """

    def __init__(
        self,
        paths: str | Path | Sequence[str | Path],
        state_keys: Sequence[str] | None = None,
        image_keys: Sequence[str] = (),
        control_hz: float | None = None,
        filter_key: str | None = None,
        default_instruction: str | None = None,
        load_images: bool = True,
    ) -> None:
        self.files: list[Path] = self.expand(paths)
        self.state_keys: tuple[str, ...] | None
        self.image_keys: tuple[str, ...]
        self.state_keys, self.image_keys = self._key_tuples(state_keys, image_keys)
        self.filter_key = filter_key
        self.default_instruction = default_instruction
        self.load_images = load_images
        self.demos: list[Demo] = []
        self.action_dim: int = -1
        self._key_dims: dict[str, int] = {}
        self._image_shape: tuple[int, int, int] | None = None  # (H, W, C)
        self._first: tuple[Path, str] | None = None
        self._flip = False  # the file being read stores frames bottom-up (LIBERO's "opengl")
        #: LeRobot folders read -> the recording's env_args of their meta/elasticflow.json
        self.env_args: dict[Path, dict[str, Any] | None] = {}
        rates = [self._read_file(path, control_hz) for path in self.files]
        if not self.demos:
            sel = f" with filter key {filter_key!r}" if filter_key else ""
            raise ValueError(f"no demos found{sel} in {[str(p) for p in self.files]}")
        self.control_hz: float = self._resolve_rate(rates, control_hz)
        assert self.state_keys is not None
        self.state_dim: int = sum(self._key_dims[k] for k in self.state_keys)
        self.instructions: list[str] = sorted({d.instruction for d in self.demos})

    # -- public -------------------------------------------------------------------------------

    def __len__(self) -> int:
        """Number of demos."""
        return len(self.demos)

    @property
    def num_steps(self) -> int:
        """Total number of demo steps (sum of ``L``)."""
        return sum(len(d) for d in self.demos)

    @property
    def image_shape(self) -> tuple[int, int, int] | None:
        """``(H, W, C)`` shared by all image keys, ``None`` without image keys."""
        return self._image_shape

    def state(self, demo_index: int) -> F32:
        """float32 ``[L, S]``: the demo's ``state_keys`` concatenated in order (``S`` may be 0)."""
        demo = self.demos[demo_index]
        assert self.state_keys is not None
        if not self.state_keys:
            return np.zeros((len(demo), 0), dtype=np.float32)
        return np.concatenate([demo.obs[k] for k in self.state_keys], axis=1).astype(
            np.float32, copy=False
        )

    def __repr__(self) -> str:
        return (
            f"DemoDataset({len(self.files)} files, {len(self.demos)} demos, "
            f"{self.num_steps} steps, D={self.action_dim}, S={self.state_dim}, "
            f"{self.control_hz} Hz, {len(self.instructions)} instructions)"
        )

    # -- loading ------------------------------------------------------------------------------

    @staticmethod
    def _key_tuples(
        state_keys: Sequence[str] | None, image_keys: Sequence[str]
    ) -> tuple[tuple[str, ...] | None, tuple[str, ...]]:
        """``(state_keys, image_keys)`` as tuples, checked: sequences of names, no key in both."""
        state = None if state_keys is None else tuple(state_keys)
        images = tuple(image_keys)
        if isinstance(image_keys, str) or isinstance(state_keys, str):
            raise TypeError("state_keys / image_keys must be sequences of key names, not a str")
        if state is not None and set(state) & set(images):
            raise ValueError(
                f"keys in both state_keys and image_keys: {sorted(set(state) & set(images))}"
            )
        return state, images

    @staticmethod
    def expand(paths: str | Path | Sequence[str | Path]) -> list[Path]:
        """The HDF5 files of ``paths`` (a directory stands for its sorted ``*.hdf5`` / ``*.h5``)."""
        items = [paths] if isinstance(paths, (str, Path)) else list(paths)
        if not items:
            raise ValueError("paths: no HDF5 files given")
        files: list[Path] = []
        for item in items:
            p = Path(item)
            if is_lerobot_dataset(p):  # a LeRobot v3.0 folder is one source, read as a whole
                files.append(p)
                continue
            if p.is_dir():
                found = sorted([*p.glob("*.hdf5"), *p.glob("*.h5")])
                if not found:
                    raise ValueError(f"{p}: directory holds no *.hdf5 / *.h5 files")
                files.extend(found)
            elif p.exists():
                files.append(p)
            else:
                raise FileNotFoundError(f"{p}: no such demonstration file")
        for f in files:  # a FIFO would block the open forever, a device never ends
            if is_lerobot_dataset(f):
                continue
            try:
                mode = os.stat(f).st_mode
            except OSError as e:
                raise ValueError(f"{f}: cannot read: {(e.strerror or str(e)).lower()}") from None
            if not stat.S_ISREG(mode):
                raise ValueError(f"{f}: not a regular file (a FIFO, device or socket?)")
        return files

    def _read_file(self, path: Path, control_hz: float | None) -> tuple[Path, float, str]:
        where = str(path)
        if is_lerobot_dataset(path):
            return self._read_lerobot(path)
        try:
            f = h5py.File(path, "r")
        except OSError as e:
            raise ValueError(
                f"{path}: cannot open as HDF5 (truncated, corrupt or not an HDF5 file): {e}"
            ) from e
        demo = ""
        try:
            with f:
                if "data" not in f or not isinstance(f["data"], h5py.Group):
                    raise ValueError(
                        f"{path}: no 'data' group (robomimic/LIBERO layout expected); "
                        f"top-level keys: {sorted(f.keys())}"
                    )
                data = f["data"]
                rate, source = _file_control_hz(data, path)
                file_instr = self._file_instruction(data, path)
                self._flip = _image_flip(data, path)
                for demo in self._demo_names(f, data, path):
                    self.demos.append(self._read_demo(path, demo, data[demo], file_instr))
        except (OSError, RuntimeError, KeyError) as e:  # h5py's errors for damaged files
            part = f"demo {demo}" if demo else "the file's groups and attributes"
            raise ValueError(
                f"{path}: read error in {part} (truncated or corrupt file?): {e}"
            ) from e
        if rate is None:
            if control_hz is None:
                raise ValueError(
                    f"{where}: control rate unknown: no data.attrs['control_hz'] (or env_args "
                    "control_freq) in the file and no control_hz argument"
                )
            return path, float(control_hz), "the control_hz argument"
        return path, rate, source

    def _read_lerobot(self, root: Path) -> tuple[Path, float, str]:
        """The episodes of a LeRobot v3.0 folder (:mod:`elasticflow.training.lerobot_dataset`)
        as demos ``episode_<i>``, with the same value checks as an HDF5 file's."""
        if self.filter_key is not None:
            raise ValueError(f"{root}: a LeRobot dataset has no robomimic filter keys")
        got = read_lerobot_dataset(root, self.state_keys, self.image_keys, self.load_images)
        if self.state_keys is None:
            self.state_keys = got.state_keys
        elif tuple(self.state_keys) != got.state_keys:
            raise ValueError(f"{root}: state keys {got.state_keys}, expected {self.state_keys}")
        for e in got.episodes:
            at = f"{root}: episode {e.index}"
            actions = _check_values(at, "action", e.actions.reshape(len(e.actions), -1))
            if actions.shape[0] == 0:
                raise ValueError(f"{at}: no frames")
            self._check_action_dim(at, root, f"episode_{e.index}", actions.shape[1])
            obs: dict[str, np.ndarray] = {}
            for key in got.state_keys:
                value = _check_values(at, f"state {key}", e.obs[key])
                dim = self._key_dims.setdefault(key, value.shape[1])
                if value.shape[1] != dim:
                    raise ValueError(f"{at}: {key} has dimension {value.shape[1]}, expected {dim}")
                obs[key] = value
            for key in got.image_keys:
                if key in e.obs:
                    self._check_image_shape(at, key, e.obs[key].shape)
                    obs[key] = e.obs[key]
            self.demos.append(Demo(root, f"episode_{e.index}", actions, obs, e.instruction))
        self.env_args[root] = got.env_args
        return root, got.fps, "meta/info.json fps"

    def _demo_names(self, f: h5py.File, data: h5py.Group, path: Path) -> list[str]:
        names = [k for k in data.keys() if isinstance(data[k], h5py.Group)]
        if self.filter_key is None:
            return sorted(names, key=_natural_key)
        mask = f.get("mask")
        available = sorted(mask.keys()) if isinstance(mask, h5py.Group) else []
        if self.filter_key not in available:
            raise ValueError(
                f"{path}: no filter key mask/{self.filter_key}; available filter keys: {available}"
            )
        selected = [_attr_str(v) or "" for v in np.asarray(mask[self.filter_key][()]).reshape(-1)]
        missing = [s for s in selected if s not in names]
        if missing:
            raise ValueError(
                f"{path}: mask/{self.filter_key} names demos that are not in data/: {missing[:5]}"
            )
        return sorted(set(selected), key=_natural_key)

    @staticmethod
    def _file_instruction(data: h5py.Group, path: Path) -> str | None:
        info = _attr_json(data.attrs.get("problem_info"), f"{path}: data.attrs['problem_info']")
        if info is not None:
            text = _attr_str(info.get("language_instruction"))
            if text is not None:
                return text
        return _attr_str(data.attrs.get("instruction"))

    def _read_demo(self, path: Path, name: str, g: h5py.Group, file_instr: str | None) -> Demo:
        """Demo ``name`` of ``path`` (group ``g``): its actions, state and image obs and
        instruction, checked against each other and against the demos read before."""
        at = f"{path}: demo {name}"
        actions = _read_actions(at, g)
        self._check_action_dim(at, path, name, actions.shape[1])
        length = actions.shape[0]
        obs_group = g.get("obs")
        obs_keys = sorted(obs_group.keys()) if isinstance(obs_group, h5py.Group) else []
        if self.state_keys is None:  # resolved on the first demo
            self.state_keys = _low_dim_keys(obs_group, obs_keys, self.image_keys)
        obs: dict[str, np.ndarray] = {}
        for key in self.state_keys:
            ds = _obs_dataset(at, obs_group, obs_keys, key, length)
            obs[key] = self._read_state_key(at, key, ds)
        for key in self.image_keys:
            ds = _obs_dataset(at, obs_group, obs_keys, key, length)
            pixels = self._read_image_key(at, key, ds)
            if pixels is not None:
                obs[key] = pixels
        instruction = self._demo_instruction(at, g, file_instr)
        return Demo(file=path, name=name, actions=actions, obs=obs, instruction=instruction)

    def _check_action_dim(self, at: str, path: Path, name: str, dim: int) -> None:
        """The first demo sets :attr:`action_dim`; every later one must have the same ``D``."""
        if self._first is None:
            self._first = (path, name)
            self.action_dim = dim
        elif dim != self.action_dim:
            raise ValueError(
                f"{at}: action dimension {dim} differs from {self.action_dim} "
                f"(demo {self._first[1]} of {self._first[0]})"
            )

    def _read_state_key(self, at: str, key: str, ds: h5py.Dataset) -> F32:
        """Low-dim ``obs/<key>`` as float32 ``[L, S_key]`` (1-D becomes ``[L, 1]``), checked:
        numeric, finite, and ``S_key`` the same as in the demos read before."""
        if ds.ndim not in (1, 2) or not _is_real(ds.dtype):
            raise ValueError(
                f"{at}: obs/{key} is not low-dim ({ds.dtype} {ds.shape}); a state key is a "
                "real [L, S] array, images belong in image_keys"
            )
        raw = np.asarray(ds[()])
        if raw.ndim == 1:
            raw = raw[:, None]
        value = _check_values(at, f"state obs/{key}", raw)
        dim = self._key_dims.setdefault(key, value.shape[1])
        if value.shape[1] != dim:
            raise ValueError(f"{at}: obs/{key} has dimension {value.shape[1]}, expected {dim}")
        return value

    def _read_image_key(self, at: str, key: str, ds: h5py.Dataset) -> np.ndarray | None:
        """Checks image ``obs/<key>`` (uint8 ``[L, H, W, C]``, the ``(H, W, C)`` of every other
        image); returns its pixels, or ``None`` without ``load_images``."""
        if ds.ndim != 4 or ds.dtype != np.uint8:
            raise ValueError(
                f"{at}: image obs/{key} must be uint8 [L, H, W, C], got {ds.dtype} {ds.shape}"
            )
        self._check_image_shape(at, f"obs/{key}", ds.shape)
        if not self.load_images:
            return None
        pixels = np.asarray(ds[()])
        return np.ascontiguousarray(pixels[:, ::-1, ::-1]) if self._flip else pixels

    def _check_image_shape(self, at: str, key: str, shape: tuple[int, ...]) -> None:
        """The first image sets :attr:`image_shape`; every later one must have the same."""
        hwc = (int(shape[1]), int(shape[2]), int(shape[3]))
        if self._image_shape is None:
            self._image_shape = hwc
        elif hwc != self._image_shape:
            raise ValueError(
                f"{at}: image {key} is {hwc} (H, W, C); other images are {self._image_shape}"
            )

    def _demo_instruction(self, at: str, g: h5py.Group, file_instr: str | None) -> str:
        """The demo's instruction, by the precedence of the class docstring."""
        instruction = (
            _attr_str(g.attrs.get("instruction"))
            or _attr_str(g.attrs.get("language_instruction"))
            or file_instr
            or self.default_instruction
        )
        if instruction is None:
            raise ValueError(
                f"{at}: no language instruction (demo attrs 'instruction' / "
                "'language_instruction', data.attrs['problem_info'] / 'instruction'); "
                "pass default_instruction= to use one for such demos"
            )
        return instruction

    @staticmethod
    def _resolve_rate(rates: list[tuple[Path, float, str]], argument: float | None) -> float:
        path0, hz, source0 = rates[0]
        for path, rate, source in rates:
            if not (math.isfinite(rate) and 0 < rate <= MAX_CONTROL_HZ):
                raise ValueError(
                    f"{path}: control rate {rate} Hz ({source}) is not in (0, {MAX_CONTROL_HZ:g}]"
                )
            if argument is not None and not math.isclose(rate, argument, rel_tol=1e-9):
                raise ValueError(
                    f"{path}: control rate {rate} Hz ({source}) differs from the control_hz "
                    f"argument {argument} Hz"
                )
            if not math.isclose(rate, hz, rel_tol=1e-9):
                raise ValueError(
                    f"control rates disagree: {path0} is {hz} Hz ({source0}), "
                    f"{path} is {rate} Hz ({source})"
                )
        return hz
