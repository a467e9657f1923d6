"""Normalisation statistics: the per-dimension scales that travel with a trained policy.

:class:`NormStats` maps actions to ``[-1, 1]`` by their min/max and z-scores states; the same
statistics are saved in every checkpoint (``config.json``) and every exported model, so that
training, in-process inference and the deployed graph normalise identically (NumPy arrays or torch
tensors, the dimension last: ``[..., D]`` actions, ``[..., S]`` states).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
import torch

__all__ = ["CONSTANT_RANGE", "NORM_KEYS", "STD_FLOOR", "NormStats", "check_norm_stats"]

F32 = npt.NDArray[np.float32]

#: Floor of the state standard deviation in :meth:`NormStats.normalize_state`.
STD_FLOOR = 1e-6
#: An action dimension whose ``max - min`` is at most this is constant (normalised to 0).
CONSTANT_RANGE = 1e-6


#: The keys of :meth:`NormStats.to_dict`, each a list of numbers.
NORM_KEYS = ("action_min", "action_max", "state_mean", "state_std")


def check_norm_stats(d: Any, action_dim: int, state_dim: int) -> None:
    """Refuses normalisation statistics (:meth:`NormStats.to_dict`'s layout, read from a file)
    that do not fit a model of ``action_dim`` actions and ``state_dim`` state values: every
    key present and no other, each a list of that many finite numbers, ``action_min <=
    action_max`` and ``state_std >= 0``. The ValueError names the key, e.g. ``norm_stats.
    state_mean: must be a list of 39 numbers, got 5``."""
    if not isinstance(d, dict):
        raise ValueError(f"norm_stats: must be an object, got {type(d).__name__}")
    unknown = sorted(set(d) - set(NORM_KEYS))
    if unknown:
        raise ValueError(f"norm_stats: unknown key(s) {unknown}; valid: {list(NORM_KEYS)}")
    sizes = dict(zip(NORM_KEYS, (action_dim, action_dim, state_dim, state_dim), strict=True))
    values: dict[str, np.ndarray] = {}
    for key, n in sizes.items():
        v = d.get(key)
        if not isinstance(v, list) or len(v) != n:
            got = f"{len(v)}" if isinstance(v, list) else type(v).__name__
            raise ValueError(f"norm_stats.{key}: must be a list of {n} numbers, got {got}")
        if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
            raise ValueError(f"norm_stats.{key}: must hold numbers only")
        arr = np.asarray(v, dtype=np.float64)
        if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > np.finfo(np.float32).max):
            raise ValueError(f"norm_stats.{key}: holds NaN, inf or a number beyond float32")
        values[key] = arr
    if np.any(values["action_min"] > values["action_max"]):
        i = int(np.argmax(values["action_min"] > values["action_max"]))
        raise ValueError(f"norm_stats.action_min: exceeds action_max at index {i}")
    if np.any(values["state_std"] < 0):  # 0 for constant entries (floored at STD_FLOOR)
        i = int(np.argmax(values["state_std"] < 0))
        raise ValueError(f"norm_stats.state_std: must be >= 0, got {values['state_std'][i]} at {i}")


class _Steps(Protocol):
    """What :meth:`NormStats.from_dataset` reads of a dataset
    (:class:`elasticflow.training.demo_file.DemoDataset` is one)."""

    @property
    def demos(self) -> Any: ...

    def state(self, i: int) -> npt.NDArray[np.float32]: ...


_T = TypeVar("_T", np.ndarray, torch.Tensor)


def _like(stat: F32, x: np.ndarray | torch.Tensor) -> Any:
    """``stat`` as an array/tensor that broadcasts against ``x`` (same dtype and device)."""
    if isinstance(x, torch.Tensor):
        return torch.as_tensor(
            stat, dtype=x.dtype if x.is_floating_point() else torch.float32, device=x.device
        )
    return stat


@dataclass(eq=False)
class NormStats:
    """Per-dimension normalisation statistics; they travel with the model (:meth:`to_dict`).

    ``action_min``, ``action_max``: float32 ``[D]``, actions map to ``[-1, 1]`` (a dimension
    with ``max - min <= CONSTANT_RANGE`` maps to 0). ``state_mean``, ``state_std``: float32
    ``[S]``, states are z-scored with the std floored at :data:`STD_FLOOR`. The ``normalize_*``
    methods take NumPy arrays (returned as float32) or torch tensors (same dtype and device),
    with the statistics' dimension last (``[..., D]`` / ``[..., S]``).
    """

    action_min: F32
    action_max: F32
    state_mean: F32
    state_std: F32
    _scale: F32 = field(init=False, repr=False, compare=False)
    _constant: npt.NDArray[np.bool_] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.action_min = np.asarray(self.action_min, dtype=np.float32).reshape(-1)
        self.action_max = np.asarray(self.action_max, dtype=np.float32).reshape(-1)
        self.state_mean = np.asarray(self.state_mean, dtype=np.float32).reshape(-1)
        self.state_std = np.asarray(self.state_std, dtype=np.float32).reshape(-1)
        if self.action_min.shape != self.action_max.shape:
            raise ValueError(
                f"action_min {self.action_min.shape} and action_max {self.action_max.shape} differ"
            )
        if self.state_mean.shape != self.state_std.shape:
            raise ValueError(
                f"state_mean {self.state_mean.shape} and state_std {self.state_std.shape} differ"
            )
        for name in ("action_min", "action_max", "state_mean", "state_std"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name} contains NaN/inf")
        if np.any(self.action_max < self.action_min):
            raise ValueError("action_max < action_min in some dimension")
        if np.any(self.state_std < 0):
            raise ValueError("state_std < 0 in some dimension")
        rng = (self.action_max.astype(np.float64) - self.action_min).astype(np.float32)
        self._constant = rng <= CONSTANT_RANGE
        self._scale = np.where(self._constant, np.float32(1.0), rng).astype(np.float32)

    @property
    def action_dim(self) -> int:
        """``D``."""
        return int(self.action_min.shape[0])

    @property
    def state_dim(self) -> int:
        """``S``."""
        return int(self.state_mean.shape[0])

    @classmethod
    def from_arrays(cls, actions: npt.ArrayLike, states: npt.ArrayLike) -> NormStats:
        """Statistics of ``actions`` ``[N, D]`` and ``states`` ``[N', S]`` (rows = steps)."""
        a = np.asarray(actions, dtype=np.float64)
        s = np.asarray(states, dtype=np.float64)
        if a.ndim != 2 or a.shape[0] == 0 or s.ndim != 2 or s.shape[0] == 0:
            raise ValueError(f"need non-empty [N, D] actions and states, got {a.shape}, {s.shape}")
        return cls(a.min(axis=0), a.max(axis=0), s.mean(axis=0), s.std(axis=0))

    @classmethod
    def from_dataset(cls, ds: _Steps) -> NormStats:
        """Statistics over every step of every demo of ``ds``."""
        actions = np.concatenate([d.actions for d in ds.demos], axis=0)
        states = np.concatenate([ds.state(i) for i in range(len(ds.demos))], axis=0)
        return cls.from_arrays(actions, states)

    def _check(self, x: np.ndarray | torch.Tensor, dim: int, what: str) -> None:
        if x.ndim == 0 or x.shape[-1] != dim:
            raise ValueError(f"{what}: last dimension must be {dim}, got shape {tuple(x.shape)}")

    def _prep(self, x: _T | npt.ArrayLike) -> np.ndarray | torch.Tensor:
        return x if isinstance(x, torch.Tensor) else np.asarray(x, dtype=np.float32)

    def normalize_actions(self, a: _T) -> _T:
        """Actions ``[..., D]`` (physical units) -> ``[-1, 1]`` (constant dimensions -> 0)."""
        x = self._prep(a)
        self._check(x, self.action_dim, "actions")
        out = 2.0 * (x - _like(self.action_min, x)) / _like(self._scale, x) - 1.0
        keep = _like((~self._constant).astype(np.float32), x)
        return out * keep  # type: ignore[no-any-return]

    def denormalize_actions(self, a: _T) -> _T:
        """Inverse of :meth:`normalize_actions`: ``[..., D]`` in ``[-1, 1]`` -> physical units
        (constant dimensions -> their constant value)."""
        x = self._prep(a)
        self._check(x, self.action_dim, "actions")
        rng = (self._scale * (~self._constant)).astype(np.float32)
        return (x + 1.0) * 0.5 * _like(rng, x) + _like(self.action_min, x)  # type: ignore[no-any-return]

    def normalize_state(self, s: _T) -> _T:
        """State ``[..., S]`` -> ``(s - mean) / max(std, STD_FLOOR)``."""
        x = self._prep(s)
        self._check(x, self.state_dim, "state")
        std = np.maximum(self.state_std, np.float32(STD_FLOOR))
        return (x - _like(self.state_mean, x)) / _like(std, x)  # type: ignore[no-any-return]

    def denormalize_state(self, s: _T) -> _T:
        """Inverse of :meth:`normalize_state`."""
        x = self._prep(s)
        self._check(x, self.state_dim, "state")
        std = np.maximum(self.state_std, np.float32(STD_FLOOR))
        return x * _like(std, x) + _like(self.state_mean, x)  # type: ignore[no-any-return]

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-able ``{"action_min": [D], "action_max": [D], "state_mean": [S],
        "state_std": [S]}`` (float32 values as Python floats, exact on the way back)."""
        return {
            "action_min": [float(v) for v in self.action_min],
            "action_max": [float(v) for v in self.action_max],
            "state_mean": [float(v) for v in self.state_mean],
            "state_std": [float(v) for v in self.state_std],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NormStats:
        """Inverse of :meth:`to_dict` (extra keys are ignored)."""
        names = ("action_min", "action_max", "state_mean", "state_std")
        missing = [k for k in names if k not in d]
        if missing:
            raise ValueError(f"normalisation statistics lack {missing}; got keys {sorted(d)}")
        return cls(*(np.asarray(d[k], dtype=np.float32) for k in names))


# --------------------------------------------------------------------------------------------
# Training chunks
# --------------------------------------------------------------------------------------------
