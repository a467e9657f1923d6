"""Checkpoints: safetensors weights and a JSON config, never pickle.

A trained policy is a folder, the layout people share policies in::

    NAME/
      model.safetensors            the network's weights (the EMA weights by default)
      config.json                  what rebuilds and runs it (below)
      training_state.safetensors   training checkpoints only: raw weights, optimiser moments,
      training_state.json          RNG state, optimiser hyper-parameters (``--resume``)

``config.json`` holds ``format`` (:data:`CHECKPOINT_FORMAT`), ``config`` (the typed model /
objective / train config of :mod:`elasticflow.config`; the model section sets the chunk size
``num_knots`` ``K`` and the horizon range ``t_min`` / ``t_max`` in seconds), ``norm_stats``
(per-dimension normalisation statistics), ``control_hz`` (the robot's control rate, Hz),
``language_encoder`` (the instruction encoder's name), ``instructions`` (the training phrasings),
``weights`` (``"ema"`` or ``"raw"``: which set ``model.safetensors`` holds), ``step`` and
``train_seconds`` (training progress), ``commit`` (the git commit that trained it),
``parameters`` and ``source``, and optionally ``operating_point`` (how the policy is deployed
and was measured: :class:`elasticflow.config.OperatingPoint`) and ``camera`` (the render
settings of the frames a pixel policy was trained on:
:class:`elasticflow.benchmark.metaworld.Camera`). Every key is checked on load: an unknown key,
a missing one or a value of the wrong type is an error naming the file and the key.

The same policy also fits in one file, ``NAME.safetensors``: the weights, with ``config.json``'s
text in the safetensors header (``__metadata__["elasticflow"]``). It carries no training state.

Reading uses the ``safetensors`` package and ``json`` only: nothing on a load path unpickles, so
a file from someone else is data, never code. A legacy ``torch.save`` checkpoint (a pickle) is
refused with the command that converts it (``elasticflow convert OLD.pt NEW_DIR``, which reads it
with ``torch.load(weights_only=True)``: plain tensors and containers, no code).

:func:`save_checkpoint` / :func:`load_checkpoint` move the checkpoint as one ``dict`` (the keys of
``config.json`` plus ``"model"`` and ``"ema"``: state dicts, and for training checkpoints
``"optimizer"`` and ``"rng"``); :func:`elasticflow.modeling.loading.load_policy` and
``PolicyBase.from_pretrained`` / ``save_pretrained`` are the typed API on top.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from elasticflow.checks import MAX_CONFIG_BYTES, check_json_depth, check_language_encoder
from elasticflow.outputs import (
    MARKER_FILE,
    check_free_space,
    owned_kind,
    temp_path,
    write_marker,
    write_output,
    writing,
)

__all__ = [
    "CHECKPOINT_FILES",
    "CHECKPOINT_FORMAT",
    "CONFIG_FILE",
    "LEGACY_FORMAT",
    "TRAINING_STATE_FILE",
    "TRAINING_STATE_META",
    "WEIGHTS_FILE",
    "CheckpointError",
    "Expected",
    "load_checkpoint",
    "load_weights",
    "parse_config_json",
    "save_checkpoint",
    "select_weights",
]

#: ``format`` of ``config.json``.
CHECKPOINT_FORMAT = "elasticflow-checkpoint-v2"
#: ``format`` of the pickled ``torch.save`` checkpoints before v2 (``elasticflow convert``).
LEGACY_FORMAT = "elasticflow-checkpoint-v1"
TRAINING_FORMAT = "elasticflow-training-state-v1"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
TRAINING_STATE_FILE = "training_state.safetensors"
TRAINING_STATE_META = "training_state.json"
#: Every file a checkpoint folder consists of (the marker included).
CHECKPOINT_FILES = frozenset(
    {WEIGHTS_FILE, CONFIG_FILE, TRAINING_STATE_FILE, TRAINING_STATE_META, MARKER_FILE}
)
#: Key of the config JSON in a one-file checkpoint's safetensors header.
HEADER_KEY = "elasticflow"
#: The ``kind`` of the marker file (:data:`elasticflow.outputs.MARKER_FILE`) of a checkpoint.
MARKER_KIND = "checkpoint"

#: config.json's fields: name -> (accepted types, required).
_FIELDS: dict[str, tuple[tuple[type, ...], bool]] = {
    "format": ((str,), True),
    "config": ((dict,), True),
    "norm_stats": ((dict,), True),
    "control_hz": ((int, float), True),
    "language_encoder": ((str,), True),
    "instructions": ((list,), True),
    "weights": ((str,), True),
    "step": ((int,), True),
    "train_seconds": ((int, float), True),
    "commit": ((str, type(None)), True),
    "parameters": ((int,), True),
    "source": ((str, type(None)), False),
    "operating_point": ((dict,), False),
    "camera": ((dict,), False),
}
_TENSOR_KEYS = ("model", "ema", "optimizer", "rng")
#: What the loaders expect of a weights file, from the config alone (no data read): the name
#: of every tensor -> (shape, safetensors dtype such as ``"F32"``); None: no expectation.
Expected = Callable[[dict[str, Any]], dict[str, tuple[tuple[int, ...], str]] | None]


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or written; the message names the file and the fault."""


# ------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------


def load_checkpoint(path: str | Path, *, expect: Expected | None = None) -> dict[str, Any]:
    """Reads a checkpoint folder (or one-file ``.safetensors`` checkpoint) into one dict.

    The dict has the keys of ``config.json`` and ``"model"`` / ``"ema"`` (state dicts of
    float tensors; the same tensors when the file has one set of weights). For a training
    checkpoint, also ``"model"`` = the raw weights,
    ``"optimizer"`` (an optimiser ``state_dict``) and ``"rng"`` (``{"torch": uint8 tensor}``).

    ``config.json`` is checked whole first (:func:`parse_config_json`): nothing is allocated
    for a file that fails. ``expect`` (:func:`elasticflow.modeling.loading.expected_weights`)
    gives the tensor names, shapes and dtypes the config builds; they are compared with the
    safetensors header before any tensor data is read.
    Raises :class:`CheckpointError` (a ``ValueError``) naming the file for anything it cannot
    read, and ``FileNotFoundError`` when nothing is there.
    """
    p = Path(path)
    if p.is_dir():
        return _load_folder(p, expect)
    if not p.exists():
        raise FileNotFoundError(f"checkpoint: no file or folder {p}")
    if not p.is_file():
        raise CheckpointError(f"checkpoint: {p} is neither a regular file nor a folder")
    if p.suffix == ".safetensors":
        header = _safetensors_header(p)
        if header is None or HEADER_KEY not in header:
            raise CheckpointError(
                f"checkpoint: {p} holds tensors but no ElasticFlow config in its header "
                f"(__metadata__[{HEADER_KEY!r}]); a policy folder keeps it in {CONFIG_FILE}"
            )
        meta = parse_config_json(header[HEADER_KEY], p)
        tensors = _read_safetensors(p, expect(meta) if expect else None)
        return _assemble(meta, tensors, None, p)
    raise CheckpointError(_refusal(p))


def _load_folder(p: Path, expect: Expected | None) -> dict[str, Any]:
    cfg_path, w_path = p / CONFIG_FILE, p / WEIGHTS_FILE
    if not cfg_path.is_file():
        raise CheckpointError(
            f"checkpoint: {p} is a folder without {CONFIG_FILE} (an ElasticFlow checkpoint "
            f"folder holds {WEIGHTS_FILE} and {CONFIG_FILE})"
        )
    if not w_path.is_file():
        raise CheckpointError(f"checkpoint: {p} has no weights ({WEIGHTS_FILE} is missing)")
    text = _read_json_text(cfg_path)
    if _lerobot_type(text) is not None:
        return _load_lerobot_folder(p, text, expect)
    meta = parse_config_json(text, cfg_path)
    want = expect(meta) if expect else None
    tensors = _read_safetensors(w_path, want)
    train = None
    ts_path, tj_path = p / TRAINING_STATE_FILE, p / TRAINING_STATE_META
    if ts_path.exists() or tj_path.exists():
        train = _read_training_state(ts_path, tj_path, want)
    return _assemble(meta, tensors, train, w_path)


#: The LeRobot policy type of the plugin ``lerobot_policy_elasticflow``.
LEROBOT_TYPE = "elasticflow"
#: Prefix of the network's weights in a LeRobot ``model.safetensors`` (the policy's ``model``).
LEROBOT_PREFIX = "model."


def _lerobot_type(text: str) -> str | None:
    """The ``type`` of a LeRobot policy ``config.json`` (it has one, ours has ``format``)."""
    try:
        d = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        return None
    if isinstance(d, dict) and "format" not in d and isinstance(d.get("type"), str):
        return str(d["type"])
    return None


def _load_lerobot_folder(p: Path, text: str, expect: Expected | None) -> dict[str, Any]:
    """A checkpoint folder LeRobot saved for an ElasticFlow policy (``pretrained_model`` or
    ``pretrained_model_ema`` of ``lerobot-train --policy.type=elasticflow``): its config's
    ``checkpoint_meta`` is ElasticFlow's record, checked like a ``config.json``, and its
    ``model.*`` weights are the network's. The step comes from ``../training_state``."""
    cfg_path = p / CONFIG_FILE
    d = _bounded_json(text, cfg_path)
    kind = d.get("type")
    if kind != LEROBOT_TYPE:
        raise CheckpointError(
            f"checkpoint: {p} is a LeRobot {kind!r} policy, not an ElasticFlow one; evaluate "
            f"it with `elasticflow eval --model lerobot:{p}` (in the LeRobot environment)"
        )
    raw = d.get("checkpoint_meta")
    if not isinstance(raw, str) or not raw:
        raise CheckpointError(f"checkpoint: {cfg_path}: no checkpoint_meta (an untrained policy?)")
    meta = parse_config_json(raw, cfg_path)
    meta["weights"] = "ema" if p.name.endswith("_ema") else "raw"
    step_file = p.parent / "training_state" / "training_step.json"
    if step_file.is_file():
        step = _bounded_json(_read_json_text(step_file), step_file)
        if isinstance(step, dict) and isinstance(step.get("step"), int):
            meta["step"] = int(step["step"])
    want = expect(meta) if expect else None
    tensors = _read_safetensors(p / WEIGHTS_FILE, want, prefix=LEROBOT_PREFIX)
    n = len(LEROBOT_PREFIX)
    weights = {k[n:]: v for k, v in tensors.items() if k.startswith(LEROBOT_PREFIX)}
    return _assemble(meta, weights, None, p / WEIGHTS_FILE)


def _read_json_text(path: Path) -> str:
    """The text of a JSON file of at most :data:`MAX_CONFIG_BYTES` (a larger one is refused
    before it is read)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise CheckpointError(
                f"checkpoint: {path}: larger than {MAX_CONFIG_BYTES:,} bytes; not a file this "
                "project wrote"
            )
        return raw.decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint: cannot read {path}: {e}") from e


def _safetensors_header(p: Path) -> dict[str, str] | None:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(p), framework="pt", device="cpu") as f:
            header: dict[str, str] | None = f.metadata()
            return header
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(
            f"checkpoint: {p} is not a readable safetensors file (truncated or corrupt?): {e}"
        ) from e


def _check_header(
    p: Path, f: Any, want: dict[str, tuple[tuple[int, ...], str]], prefix: str
) -> None:
    """Every tensor of ``want`` is in ``f`` (a ``safe_open`` handle) under ``prefix`` with its
    shape and dtype, and no other tensor of that prefix is; read from the header only."""
    have = {k[len(prefix) :] for k in f.keys() if k.startswith(prefix)}
    missing, unexpected = sorted(set(want) - have), sorted(have - set(want))
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint: {p}: the weights do not match the config "
            f"(missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
            f"unexpected {unexpected[:3]}{'...' if len(unexpected) > 3 else ''})"
        )
    for k, (shape, dtype) in want.items():
        sl = f.get_slice(prefix + k)
        got = tuple(int(n) for n in sl.get_shape())
        if got != tuple(shape):
            raise CheckpointError(
                f"checkpoint: {p}: weight {k!r} has shape {list(got)}, the config builds "
                f"{list(shape)}"
            )
        if sl.get_dtype() != dtype:
            raise CheckpointError(
                f"checkpoint: {p}: weight {k!r} is {sl.get_dtype()}, expected {dtype}"
            )


def _read_safetensors(
    p: Path, want: dict[str, tuple[tuple[int, ...], str]] | None = None, prefix: str = ""
) -> dict[str, torch.Tensor]:
    """The tensors of ``p``; with ``want``, the header is checked against it first
    (:func:`_check_header`), so a file that does not fit its config reads no data."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(p), framework="pt", device="cpu") as f:
            if want is not None:
                _check_header(p, f, want, prefix)
            return {k: f.get_tensor(k) for k in f.keys()}
    except CheckpointError:
        raise
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(
            f"checkpoint: {p} is not a readable safetensors file (truncated or corrupt?): {e}"
        ) from e


def _bounded_json(text: str, where: Path) -> Any:
    """``json.loads`` of a text of at most :data:`MAX_CONFIG_BYTES`, nested at most
    :data:`~elasticflow.checks.MAX_JSON_DEPTH` deep (checked before parsing)."""
    if len(text) > MAX_CONFIG_BYTES:
        raise CheckpointError(
            f"checkpoint: {where}: larger than {MAX_CONFIG_BYTES:,} bytes; not a file this "
            "project wrote"
        )
    try:
        check_json_depth(str(where), text)
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"checkpoint: {where} is not valid JSON: {e}") from e
    except ValueError as e:
        raise CheckpointError(f"checkpoint: {e}") from e


def parse_config_json(text: str, where: Path) -> dict[str, Any]:
    """``config.json``'s text, checked whole against the schema; returns it as a dict (its
    ``config`` completed with :data:`elasticflow.config.ADDED_FIELDS`).

    Checked: the size and nesting of the text; ``format``; every key known and every required
    one present, of its type; ``config`` with every section and field
    (:func:`elasticflow.config.complete_config`), each field's type and range
    (:data:`elasticflow.config.RANGES`) and the parameter count it builds; the top-level
    numbers' ranges; the language encoder spec; the normalisation statistics against the
    state and action sizes; the operating point. A fault is a :class:`CheckpointError` of one
    line naming the file, the key, the value and the allowed range.
    """
    meta = _bounded_json(text, where)
    if not isinstance(meta, dict):
        raise CheckpointError(f"checkpoint: {where} must hold a JSON object")
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint: {where}: format is {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}"
        )
    unknown = sorted(set(meta) - set(_FIELDS))
    if unknown:
        raise CheckpointError(f"checkpoint: {where}: unknown key(s) {unknown}")
    for key, (types, required) in _FIELDS.items():
        if key not in meta:
            if required:
                raise CheckpointError(f"checkpoint: {where}: missing key {key!r}")
            continue
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, types):
            want = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise CheckpointError(
                f"checkpoint: {where}: {key!r} must be {want}, got {type(v).__name__}"
            )
    try:
        _check_fields(meta)
    except ValueError as e:
        raise CheckpointError(f"checkpoint: {where}: {e}") from None
    return meta


def _check_fields(meta: dict[str, Any]) -> None:
    """The checks of :func:`parse_config_json` past the keys' types; completes
    ``meta["config"]`` in place. Raises ValueError naming the key."""
    from elasticflow.config import (
        RANGES,
        OperatingPoint,
        check_range,
        complete_config,
        config_from_dict,
    )
    from elasticflow.modeling.normalization import check_norm_stats

    if meta["weights"] not in ("ema", "raw"):
        raise ValueError(f"weights: must be 'ema' or 'raw', got {meta['weights']!r}")
    for key, rng in RANGES["checkpoint"].items():
        check_range(key, meta[key], rng)
    if not all(isinstance(s, str) for s in meta["instructions"]):
        raise ValueError("instructions: must be a list of strings")
    check_language_encoder("language_encoder", meta["language_encoder"])
    meta["config"] = complete_config(meta["config"])
    cfg = config_from_dict(meta["config"])
    check_norm_stats(meta["norm_stats"], cfg.model.action_dim, cfg.model.state_dim)
    if "operating_point" in meta:
        OperatingPoint.from_dict(meta["operating_point"])
    if "camera" in meta:
        from elasticflow.config import Camera

        Camera.from_dict(meta["camera"], "camera")


def _read_training_state(
    ts_path: Path, tj_path: Path, want: dict[str, tuple[tuple[int, ...], str]] | None
) -> dict[str, Any]:
    if not (ts_path.is_file() and tj_path.is_file()):
        raise CheckpointError(
            f"checkpoint: {ts_path.parent}: training state needs both {TRAINING_STATE_FILE} "
            f"and {TRAINING_STATE_META}"
        )
    meta = _bounded_json(_read_json_text(tj_path), tj_path)
    if not isinstance(meta, dict) or meta.get("format") != TRAINING_FORMAT:
        raise CheckpointError(f"checkpoint: {tj_path}: format must be {TRAINING_FORMAT!r}")
    groups, state_keys = meta.get("param_groups"), meta.get("state")
    if not isinstance(groups, list) or not isinstance(state_keys, dict):
        raise CheckpointError(f"checkpoint: {tj_path}: needs 'param_groups' and 'state'")
    tensors = _read_safetensors(ts_path, want, prefix="model.") if want else None
    if tensors is None:
        tensors = _read_safetensors(ts_path)
    raw = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    opt_state: dict[int, dict[str, Any]] = {}
    try:
        for idx, entry in state_keys.items():
            slot: dict[str, Any] = dict(entry.get("values", {}))
            for name in entry.get("tensors", []):
                slot[name] = tensors[f"optimizer.{idx}.{name}"]
            opt_state[int(idx)] = slot
        rng = {"torch": tensors["rng.torch"]} if "rng.torch" in tensors else {}
    except (KeyError, AttributeError, TypeError, ValueError) as e:
        raise CheckpointError(
            f"checkpoint: {ts_path}: training state is inconsistent with {tj_path.name} ({e})"
        ) from e
    return {"model": raw, "optimizer": {"state": opt_state, "param_groups": groups}, "rng": rng}


def _assemble(
    meta: dict[str, Any],
    weights: dict[str, torch.Tensor],
    train: dict[str, Any] | None,
    where: Path,
) -> dict[str, Any]:
    if not weights:
        raise CheckpointError(f"checkpoint: {where} holds no tensors")
    ck = dict(meta)
    ck["ema"] = weights
    ck["model"] = weights
    if train is not None:
        ck["model"] = train["model"]
        ck["optimizer"] = train["optimizer"]
        ck["rng"] = train["rng"]
    return ck


def _refusal(p: Path) -> str:
    """Why a file that is not a v2 checkpoint is refused, and what to do instead."""
    try:
        with open(p, "rb") as f:
            head = f.read(4)
    except OSError as e:
        return f"checkpoint: cannot read {p}: {e}"
    names: list[str] = []
    if head.startswith(b"PK"):
        try:
            with zipfile.ZipFile(p) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError):
            names = []
    if any(n.endswith("/extra/elasticflow.json") for n in names):
        return (
            f"checkpoint: {p} is an exported model (TorchScript / pt2), not a checkpoint: "
            "deploy it with `elasticflow run --model FILE` or ExportedPolicy; a checkpoint is a "
            f"folder with {WEIGHTS_FILE} and {CONFIG_FILE}"
        )
    if any(n.endswith("data.pkl") for n in names) or head[:1] == b"\x80":
        return (
            f"checkpoint: {p} is a pickle (a legacy torch.save checkpoint); ElasticFlow does not "
            "unpickle files, since unpickling can run code. Convert it once with `elasticflow "
            f"convert {p} NEW_DIR` (it reads only plain tensors, torch.load(weights_only=True))"
        )
    return (
        f"checkpoint: {p} is not an ElasticFlow checkpoint (expected a folder with "
        f"{WEIGHTS_FILE} and {CONFIG_FILE}, or a .safetensors file)"
    )


# ------------------------------------------------------------------------------------------
# Writing
# ------------------------------------------------------------------------------------------


def _config_json(ck: dict[str, Any]) -> str:
    meta: dict[str, Any] = {"format": CHECKPOINT_FORMAT}
    for key, (_, required) in _FIELDS.items():
        if key == "format":
            continue
        if key in ck:
            meta[key] = ck[key]
        elif key == "weights":
            meta[key] = "ema"
        elif key == "source":
            continue
        elif required:
            raise CheckpointError(f"checkpoint: cannot save, the state lacks {key!r}")
    extra = sorted(set(ck) - set(_FIELDS) - set(_TENSOR_KEYS))
    if extra:
        raise CheckpointError(f"checkpoint: cannot save unknown key(s) {extra}")
    try:
        return json.dumps(meta, indent=1, allow_nan=False)
    except (TypeError, ValueError) as e:  # NaN, inf or an object that is not JSON
        raise CheckpointError(f"checkpoint: cannot save the config as JSON ({e})") from None


def _flat(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous().clone() for k, v in state.items()}


def _training_files(ck: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors = {f"model.{k}": v for k, v in _flat(ck["model"]).items()}
    opt = ck["optimizer"]
    state: dict[str, Any] = {}
    for idx, slot in opt["state"].items():
        names, values = [], {}
        for name, v in slot.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optimizer.{idx}.{name}"] = v.detach().cpu().contiguous().clone()
                names.append(name)
            else:
                values[name] = v
        state[str(idx)] = {"tensors": names, "values": values}
    rng = ck.get("rng") or {}
    if "torch" in rng:
        tensors["rng.torch"] = rng["torch"].detach().cpu().contiguous().clone()
    meta = {"format": TRAINING_FORMAT, "param_groups": opt["param_groups"], "state": state}
    return tensors, meta


def _replaceable(p: Path) -> bool:
    """Whether the existing folder ``p`` is recognisably an ElasticFlow checkpoint: its marker
    file says so, or (a folder written before the marker existed) its ``config.json`` has
    :data:`CHECKPOINT_FORMAT` and it holds nothing but :data:`CHECKPOINT_FILES`. A link is
    never replaced."""
    if p.is_symlink() or not p.is_dir():
        return False
    if owned_kind(p) == MARKER_KIND:
        return True
    try:
        entries = list(p.iterdir())
        if any(e.name not in CHECKPOINT_FILES or not e.is_file() or e.is_symlink()
               for e in entries):  # fmt: skip
            return False
        meta = json.loads(_read_json_text(p / CONFIG_FILE))
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and meta.get("format") == CHECKPOINT_FORMAT


def _refuse_existing(p: Path, overwrite: bool, training: bool) -> None:
    """Refuses to replace ``p`` unless ``overwrite`` and it is this project's checkpoint (and,
    when it holds a training state, the new one, ``training``, does too: a policy-only export
    never replaces a run's checkpoint)."""
    if p.is_symlink() and p.suffix != ".safetensors":
        raise CheckpointError(f"checkpoint: {p} is a symbolic link; not replaced")
    if not p.exists():
        return
    if p.suffix == ".safetensors":
        if not p.is_file():
            raise CheckpointError(f"checkpoint: {p} is not a regular file; not replaced")
        try:
            ours = HEADER_KEY in (_safetensors_header(p) or {})
        except CheckpointError:
            ours = False
        what = "a one-file ElasticFlow checkpoint"
    else:
        if not p.is_dir():
            raise CheckpointError(f"checkpoint: {p} exists and is not a folder; not replaced")
        if not any(p.iterdir()):
            return  # an empty folder: nothing to lose
        ours, what = _replaceable(p), "an ElasticFlow checkpoint folder"
        state = (p / TRAINING_STATE_FILE).exists() or (p / TRAINING_STATE_META).exists()
        if ours and not training and state:
            raise CheckpointError(
                f"checkpoint: {p} is a training checkpoint (it holds {TRAINING_STATE_FILE}); "
                "not replaced by a policy-only one"
            )
    if not ours:
        raise CheckpointError(
            f"checkpoint: {p} holds something other than {what} (files this project did not "
            "write); not replaced"
        )
    if not overwrite:
        raise CheckpointError(
            f"checkpoint: {p} already holds a checkpoint; not replaced (pass --overwrite, or "
            "overwrite=True, to replace it)"
        )


def _write_file(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _folder_files(ck: dict[str, Any], text: str) -> dict[str, bytes]:
    """The files of a checkpoint folder, as bytes (written to disk only once all are made)."""
    from safetensors.torch import save

    files = {WEIGHTS_FILE: save(_flat(ck["ema"]))}
    if "optimizer" in ck:
        tensors, meta = _training_files(ck)
        files[TRAINING_STATE_FILE] = save(tensors)
        files[TRAINING_STATE_META] = json.dumps(meta, indent=1).encode()
    files[CONFIG_FILE] = text.encode()
    return files


def save_checkpoint(path: str | Path, ck: dict[str, Any], *, overwrite: bool = False) -> Path:
    """Writes the checkpoint dict ``ck`` (the layout of :func:`load_checkpoint`) to ``path``.

    ``path`` ending in ``.safetensors``: one file with the policy weights (``ck["ema"]``)
    and the config in its header. Anything else: a folder holding the marker file
    (:data:`elasticflow.outputs.MARKER_FILE`, kind ``"checkpoint"``), with the training state
    when ``ck`` has ``"optimizer"``, written in a ``tempfile`` folder next to it and renamed
    into place, so a crash or a full disk leaves the old checkpoint or the new one, never half.

    An existing ``path`` is replaced only with ``overwrite=True`` (``--overwrite``), and only
    when it is recognisably this project's checkpoint: the marker, or for folders written
    before it, a ``config.json`` of :data:`CHECKPOINT_FORMAT` and no other files than
    :data:`CHECKPOINT_FILES`; a one-file checkpoint by the config in its header. Anything else
    (a Hugging Face model folder, a folder of notes, a link) is never replaced. The trainer
    passes ``overwrite=True`` for the ``ckpt_*/`` and ``last/`` folders of its own run.
    A write that fails (a full disk) is one :class:`elasticflow.outputs.OutputError` line
    naming the path, and leaves nothing behind.
    """
    p = Path(path)
    text = _config_json(ck)
    _refuse_existing(p, overwrite, "optimizer" in ck)
    if p.suffix == ".safetensors":
        from safetensors.torch import save

        data = save(_flat(ck["ema"]), metadata={HEADER_KEY: text})
        check_free_space("checkpoint", p, len(data))
        write_output(p, data, "checkpoint")
        return p
    files = _folder_files(ck, text)
    check_free_space("checkpoint", p, sum(len(b) for b in files.values()))
    with writing("checkpoint", p):
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_path(p, folder=True)
    try:
        with writing("checkpoint", p):
            os.chmod(tmp, 0o777 & ~_umask())
            for name, data in files.items():
                _write_file(tmp / name, data)
            write_marker(tmp, MARKER_KIND)
            for f in tmp.iterdir():
                os.chmod(f, 0o666 & ~_umask())
            _swap_in(tmp, p)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return p


def _swap_in(tmp: Path, p: Path) -> None:
    """Renames the folder ``tmp`` to ``p``; an existing ``p`` (checked replaceable) is moved
    aside first and removed after, and put back if the rename fails."""
    if not p.exists():
        os.replace(tmp, p)
        return
    old = temp_path(p, folder=True, suffix=".old")
    os.replace(p, old)  # onto the empty temporary folder
    try:
        os.replace(tmp, p)
    except BaseException:
        os.replace(old, p)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# ------------------------------------------------------------------------------------------
# Weights into a network
# ------------------------------------------------------------------------------------------


def select_weights(ck: dict[str, Any], weights: str) -> dict[str, torch.Tensor]:
    """The state dict of ``weights`` (``"ema"`` or ``"raw"``) of a loaded checkpoint.

    A policy-only checkpoint holds one set, named by its ``weights`` field; asking for the
    other is an error rather than a silent substitute."""
    if weights not in ("ema", "raw"):
        raise CheckpointError(f"weights: must be 'ema' or 'raw', got {weights!r}")
    if "optimizer" in ck:  # a training checkpoint: both sets
        return dict(ck["ema"] if weights == "ema" else ck["model"])
    held = ck.get("weights", "ema")
    if weights != held:
        raise CheckpointError(
            f"weights: this checkpoint holds only its {held} weights (no training state); "
            f"got weights={weights!r}"
        )
    return dict(ck["ema"])


def load_weights(module: torch.nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    """``module.load_state_dict(state)`` after checking every name, shape and dtype, so a file
    that does not match its config is a :class:`CheckpointError` naming the first mismatch."""
    want = module.state_dict()
    missing = sorted(set(want) - set(state))
    unexpected = sorted(set(state) - set(want))
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint: {where}: the weights do not match the config "
            f"(missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
            f"unexpected {unexpected[:3]}{'...' if len(unexpected) > 3 else ''})"
        )
    for k, v in want.items():
        got = state[k]
        if tuple(got.shape) != tuple(v.shape):
            raise CheckpointError(
                f"checkpoint: {where}: weight {k!r} has shape {list(got.shape)}, the config "
                f"builds {list(v.shape)}"
            )
        if got.dtype != v.dtype:
            raise CheckpointError(
                f"checkpoint: {where}: weight {k!r} is {got.dtype}, expected {v.dtype}"
            )
        if got.is_floating_point() and not bool(torch.isfinite(got).all()):
            raise CheckpointError(f"checkpoint: {where}: weight {k!r} holds NaN or inf")
    module.load_state_dict(state)
