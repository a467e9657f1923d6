"""Checks of what a policy call takes from outside: the observation state and the sampler noise.

A state comes from a robot's sensors, a simulator or a caller's array; a NaN, an infinity, a
value of 1e30, a complex or object array, or a vector of another size would otherwise reach the
network and come back as NaN or garbage knots. :func:`check_states` refuses it before the call
with a ``ValueError`` naming the entry and its value; :func:`check_noise` does the same for the
sampler's ``z_1``, and :func:`check_images` for a pixel policy's camera frames.
:class:`~elasticflow.modeling.inference.ChunkPolicy`,
:class:`~elasticflow.deploy.exported.ExportedPolicy` and the real-time runner's tick (where a
refused state is a sensor fault) use them, so all three refuse the same states with the same
message. The checks cost a few microseconds (a 39-D state: one ``abs``, one comparison).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import torch

__all__ = ["MAX_STATE_ABS", "check_images", "check_noise", "check_states"]

#: Largest magnitude of a state entry, in robot units (m, rad, N ...). A million metres or
#: radians is no physical reading (float32 resolves only 0.06 there): a larger value is a
#: sensor fault, as NaN and inf are.
MAX_STATE_ABS = 1e6


def _where(index: tuple[Any, ...]) -> str:
    return "[" + ", ".join(str(int(i)) for i in index) + "]"


def _plain(v: Any) -> Any:
    """A NumPy scalar as the Python number it holds (so a message shows ``nan``, not
    ``np.float32(nan)``)."""
    return v.item() if isinstance(v, np.generic) else v


def _refuse_dtype(name: str, a: npt.NDArray[Any]) -> ValueError:
    """The error for an array that is not real numbers, naming its first offending entry."""
    flat = a.reshape(-1)
    at = 0
    if a.dtype.kind == "O":  # the first entry that is not a real number
        real = (int, float, np.integer, np.floating)
        at = next(
            (i for i, v in enumerate(flat) if isinstance(v, bool) or not isinstance(v, real)), 0
        )
    elif a.dtype.kind == "c":  # the first entry with an imaginary part
        nz = np.flatnonzero(flat.imag)
        at = int(nz[0]) if nz.size else 0
    where = _where(np.unravel_index(at, a.shape)) if a.size else ""
    value = f" ({_plain(flat[at])!r} at {name}{where})" if a.size else ""
    return ValueError(f"{name}: must be real numbers, got dtype {a.dtype}{value}")


def check_states(
    states: npt.ArrayLike, state_dim: int, *, batch: bool = False, name: str = "state"
) -> npt.NDArray[np.float32]:
    """``states`` as float32, checked: ``[state_dim]`` (``batch=False``) or ``[B, state_dim]``
    (``batch=True``; a single ``[state_dim]`` state becomes ``[1, state_dim]``), every entry a
    finite real number of magnitude at most :data:`MAX_STATE_ABS` (robot units).

    Raises:
        ValueError: not an array of numbers, a non-real dtype (complex, object, bool, str),
            the wrong number of dimensions or entries, or an entry that is NaN, inf or beyond
            the bound; the message names ``name``, the entry's index and its value.
    """
    try:
        a = np.asarray(states)
    except (TypeError, ValueError) as e:  # a ragged list, or something numpy cannot hold
        raise ValueError(f"{name}: not an array of numbers ({e})") from None
    if a.dtype.kind not in "iuf":
        raise _refuse_dtype(name, a)
    if batch and a.ndim == 1:
        a = a[None]
    want = f"[B, {state_dim}]" if batch else f"[{state_dim}]"
    if a.ndim != (2 if batch else 1):
        raise ValueError(f"{name}: expected shape {want}, got {list(a.shape)}")
    if a.shape[-1] != state_dim:
        raise ValueError(f"{name}: expected {state_dim} values, got {a.shape[-1]}")
    if a.size and not np.abs(a).max() <= MAX_STATE_ABS:  # the max of NaN is NaN: refused
        ok = np.abs(a) <= MAX_STATE_ABS
        at = np.unravel_index(int(np.flatnonzero(~ok)[0]), a.shape)
        raise ValueError(
            f"{name}{_where(at)} is {_plain(a[at])!r}: a state entry must be a finite number of"
            f" magnitude <= {MAX_STATE_ABS:g} (robot units)"
        )
    return a.astype(np.float32)


def check_noise(
    noise: torch.Tensor | npt.ArrayLike, shape: tuple[int, ...], *, name: str = "noise"
) -> torch.Tensor:
    """The sampler noise ``z_1`` as a float32 tensor of exactly ``shape`` (``[B, K, D]``),
    every entry finite.

    Raises:
        ValueError: another shape (the message states the expected one), a non-floating
            dtype, or NaN/inf (naming the entry).
    """
    want = "[" + ", ".join(str(n) for n in shape) + "]"
    if not isinstance(noise, torch.Tensor):
        try:
            noise = torch.as_tensor(np.asarray(noise))
        except (TypeError, ValueError, RuntimeError) as e:
            raise ValueError(f"{name}: expected a float tensor of shape {want} ({e})") from None
    if tuple(noise.shape) != tuple(shape):
        raise ValueError(f"{name}: expected shape {want}, got {list(noise.shape)}")
    if not noise.is_floating_point():
        raise ValueError(f"{name}: expected a float tensor of shape {want}, got {noise.dtype}")
    finite = torch.isfinite(noise)
    if not bool(finite.all()):
        at = tuple(int(i) for i in (~finite).nonzero()[0])
        raise ValueError(f"{name}{_where(at)} is {float(noise[at])}: noise must be finite")
    return noise.float()


def check_images(
    images: Any, image_keys: tuple[str, ...], size: int | None, batch: int | None
) -> npt.NDArray[np.uint8] | None:
    """A pixel policy's camera frames, checked: ``[V, H, W, 3]`` (one observation, ``batch``
    None) or ``[B, V, H, W, 3]``, uint8 as cameras give them, views in ``image_keys`` order,
    ``H = W = size`` (any size when None). Returns them as a contiguous array; ``None`` for a
    state policy (no ``image_keys``).

    Raises:
        ValueError: frames missing, given to a state policy, not uint8, or of another shape.
    """
    if not image_keys:
        if images is not None:
            raise ValueError("images: this policy takes no camera frames (a state policy)")
        return None
    side: list[Any] = [size, size] if size is not None else ["H", "W"]
    want = [len(image_keys), *side, 3] if batch is None else [batch, len(image_keys), *side, 3]
    if images is None:
        raise ValueError(f"images: this policy sees {list(image_keys)}; pass frames {want} uint8")
    a = np.asarray(images)
    if a.dtype != np.uint8:
        raise ValueError(f"images: must be uint8 in [0, 255], got {a.dtype}")
    fits = a.ndim == len(want) and all(
        w in ("H", "W") or w == n for w, n in zip(want, a.shape, strict=True)
    )
    if not fits:
        raise ValueError(
            f"images: expected {want} uint8 (views {list(image_keys)}), got {list(a.shape)}"
        )
    return np.ascontiguousarray(a)
