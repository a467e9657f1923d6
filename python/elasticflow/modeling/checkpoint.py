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
and was measured: :class:`elasticflow.config.OperatingPoint`). Every key is checked on load:
an unknown key, a missing one or a value of the wrong type is an error naming the file and the key.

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
import math
import os
import shutil
import zipfile
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "CHECKPOINT_FORMAT",
    "CONFIG_FILE",
    "LEGACY_FORMAT",
    "TRAINING_STATE_FILE",
    "TRAINING_STATE_META",
    "WEIGHTS_FILE",
    "CheckpointError",
    "convert_legacy",
    "load_checkpoint",
    "load_weights",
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
#: Key of the config JSON in a one-file checkpoint's safetensors header.
HEADER_KEY = "elasticflow"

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
}
_NORM_KEYS = ("action_min", "action_max", "state_mean", "state_std")
_TENSOR_KEYS = ("model", "ema", "optimizer", "rng")


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or written; the message names the file and the fault."""


# ------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Reads a checkpoint folder (or one-file ``.safetensors`` checkpoint) into one dict.

    The dict has the keys of ``config.json`` and ``"model"`` / ``"ema"`` (state dicts of
    float tensors; the same tensors when the file has one set of weights). For a training
    checkpoint, also ``"model"`` = the raw weights,
    ``"optimizer"`` (an optimiser ``state_dict``) and ``"rng"`` (``{"torch": uint8 tensor}``).
    Raises :class:`CheckpointError` (a ``ValueError``) naming the file for anything it cannot
    read, and ``FileNotFoundError`` when nothing is there.
    """
    p = Path(path)
    if p.is_dir():
        return _load_folder(p)
    if not p.exists():
        raise FileNotFoundError(f"checkpoint: no file or folder {p}")
    if not p.is_file():
        raise CheckpointError(f"checkpoint: {p} is neither a regular file nor a folder")
    if p.suffix == ".safetensors":
        tensors, header = _read_safetensors(p)
        if header is None or HEADER_KEY not in header:
            raise CheckpointError(
                f"checkpoint: {p} holds tensors but no ElasticFlow config in its header "
                f"(__metadata__[{HEADER_KEY!r}]); a policy folder keeps it in {CONFIG_FILE}"
            )
        meta = _parse_config_json(header[HEADER_KEY], p)
        return _assemble(meta, tensors, None, p)
    raise CheckpointError(_refusal(p))


def _load_folder(p: Path) -> dict[str, Any]:
    cfg_path, w_path = p / CONFIG_FILE, p / WEIGHTS_FILE
    if not cfg_path.is_file():
        raise CheckpointError(
            f"checkpoint: {p} is a folder without {CONFIG_FILE} (an ElasticFlow checkpoint "
            f"folder holds {WEIGHTS_FILE} and {CONFIG_FILE})"
        )
    if not w_path.is_file():
        raise CheckpointError(f"checkpoint: {p} has no weights ({WEIGHTS_FILE} is missing)")
    try:
        text = cfg_path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"checkpoint: cannot read {cfg_path}: {e}") from e
    meta = _parse_config_json(text, cfg_path)
    tensors, _ = _read_safetensors(w_path)
    train = None
    ts_path, tj_path = p / TRAINING_STATE_FILE, p / TRAINING_STATE_META
    if ts_path.exists() or tj_path.exists():
        train = _read_training_state(ts_path, tj_path)
    return _assemble(meta, tensors, train, w_path)


def _read_safetensors(p: Path) -> tuple[dict[str, torch.Tensor], dict[str, str] | None]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(p), framework="pt", device="cpu") as f:
            header = f.metadata()
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(
            f"checkpoint: {p} is not a readable safetensors file (truncated or corrupt?): {e}"
        ) from e
    return tensors, header


def _parse_config_json(text: str, where: Path) -> dict[str, Any]:
    from elasticflow.config import ModelConfig, OperatingPoint, config_from_dict

    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"checkpoint: {where} is not valid JSON: {e}") from e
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
    if meta["weights"] not in ("ema", "raw"):
        raise CheckpointError(f"checkpoint: {where}: 'weights' must be 'ema' or 'raw'")
    if not (math.isfinite(meta["control_hz"]) and meta["control_hz"] > 0):
        raise CheckpointError(f"checkpoint: {where}: 'control_hz' must be a finite number > 0")
    if not all(isinstance(s, str) for s in meta["instructions"]):
        raise CheckpointError(f"checkpoint: {where}: 'instructions' must be a list of strings")
    model_section = meta["config"].get("model")
    if not isinstance(model_section, dict):
        raise CheckpointError(f"checkpoint: {where}: config.model is missing")
    from dataclasses import fields

    missing = sorted({f.name for f in fields(ModelConfig)} - set(model_section))
    if missing:  # the architecture must be explicit, never a default of this version
        raise CheckpointError(f"checkpoint: {where}: config.model lacks {missing}")
    try:
        config_from_dict(meta["config"])
        _check_norm_stats(meta["norm_stats"])
        if "operating_point" in meta:
            OperatingPoint.from_dict(meta["operating_point"])
    except ValueError as e:
        raise CheckpointError(f"checkpoint: {where}: {e}") from e
    return meta


def _check_norm_stats(d: dict[str, Any]) -> None:
    from elasticflow.modeling.normalization import NormStats

    unknown = sorted(set(d) - set(_NORM_KEYS))
    if unknown:
        raise ValueError(f"norm_stats: unknown key(s) {unknown}")
    for k in _NORM_KEYS:
        v = d.get(k)
        if not isinstance(v, list) or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
        ):
            raise ValueError(f"norm_stats.{k}: must be a list of numbers")
    NormStats.from_dict(d)


def _read_training_state(ts_path: Path, tj_path: Path) -> dict[str, Any]:
    if not (ts_path.is_file() and tj_path.is_file()):
        raise CheckpointError(
            f"checkpoint: {ts_path.parent}: training state needs both {TRAINING_STATE_FILE} "
            f"and {TRAINING_STATE_META}"
        )
    try:
        meta = json.loads(tj_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint: cannot read {tj_path}: {e}") from e
    if not isinstance(meta, dict) or meta.get("format") != TRAINING_FORMAT:
        raise CheckpointError(f"checkpoint: {tj_path}: format must be {TRAINING_FORMAT!r}")
    groups, state_keys = meta.get("param_groups"), meta.get("state")
    if not isinstance(groups, list) or not isinstance(state_keys, dict):
        raise CheckpointError(f"checkpoint: {tj_path}: needs 'param_groups' and 'state'")
    tensors, _ = _read_safetensors(ts_path)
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
        head = p.read_bytes()[:4]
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
    return json.dumps(meta, indent=1, allow_nan=False)


def _umask_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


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


def save_checkpoint(path: str | Path, ck: dict[str, Any]) -> Path:
    """Writes the checkpoint dict ``ck`` (the layout of :func:`load_checkpoint`) to ``path``.

    ``path`` ending in ``.safetensors``: one file with the policy weights (``ck["ema"]``)
    and the config in its header. Anything else: a folder, replaced as a whole (written next to
    it, then renamed into place), with the training state when ``ck`` has ``"optimizer"``.
    """
    from safetensors.torch import save_file

    p = Path(path)
    text = _config_json(ck)
    weights = _flat(ck["ema"])
    if p.suffix == ".safetensors":
        if p.is_dir():
            raise CheckpointError(f"checkpoint: {p} is a folder; a one-file checkpoint is a file")
        if p.exists() and not p.is_file():
            raise CheckpointError(f"checkpoint: {p} is not a regular file; not replaced")
        given, p = p, Path(os.path.realpath(p))  # through a link, never replacing it
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
        save_file(weights, str(tmp), metadata={HEADER_KEY: text})
        os.chmod(tmp, _umask_mode())  # safetensors creates files readable by the owner only
        os.replace(tmp, p)
        return given
    if p.exists() and not p.is_dir():
        raise CheckpointError(f"checkpoint: {p} exists and is not a folder; not replaced")
    if p.is_dir() and any(p.iterdir()) and not (p / CONFIG_FILE).is_file():
        raise CheckpointError(
            f"checkpoint: {p} is a folder that holds something other than a checkpoint; "
            "not replaced"
        )
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        save_file(weights, str(tmp / WEIGHTS_FILE))
        if "optimizer" in ck:
            tensors, meta = _training_files(ck)
            save_file(tensors, str(tmp / TRAINING_STATE_FILE))
            (tmp / TRAINING_STATE_META).write_text(json.dumps(meta, indent=1))
        (tmp / CONFIG_FILE).write_text(text)
        for f in tmp.iterdir():
            os.chmod(f, _umask_mode())
        old = p.with_name(f".{p.name}.{os.getpid()}.old")
        if p.exists():
            os.replace(p, old)
        os.replace(tmp, p)
        if old.exists():
            shutil.rmtree(old)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return p


# ------------------------------------------------------------------------------------------
# Legacy pickles
# ------------------------------------------------------------------------------------------


def convert_legacy(src: str | Path, dst: str | Path) -> Path:
    """Converts a v1 ``torch.save`` checkpoint to a v2 folder (or ``.safetensors`` file).

    Reads with ``torch.load(weights_only=True)``: only tensors and plain containers
    unpickle, so a file whose unpickling would run code is refused, not run.
    """
    s, d = Path(src), Path(dst)
    if not s.is_file():
        raise FileNotFoundError(f"convert: no file {s}")
    if d.exists():
        raise CheckpointError(f"convert: {d} exists; choose a new path")
    try:
        old = torch.load(s, map_location="cpu", weights_only=True)
    except Exception as e:  # UnpicklingError for code-carrying pickles, zip/EOF errors, ...
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(
            f"convert: {s} is not a plain-tensor checkpoint; refused without running anything "
            f"({type(e).__name__}: {first[:200]})"
        ) from e
    if not isinstance(old, dict) or old.get("format") != LEGACY_FORMAT:
        raise CheckpointError(f"convert: {s} is not an ElasticFlow {LEGACY_FORMAT} checkpoint")
    ck = {k: v for k, v in old.items() if k in _FIELDS or k in _TENSOR_KEYS}
    ck.pop("format", None)
    ck.setdefault("weights", "ema")
    ck.setdefault("source", str(s))
    ck["norm_stats"] = {
        k: [float(x) for x in torch.as_tensor(ck["norm_stats"][k]).flatten().tolist()]
        for k in _NORM_KEYS
    }
    if d.suffix == ".safetensors":  # one file: the policy only
        ck.pop("optimizer", None)
        ck.pop("rng", None)
    _parse_config_json(_config_json(ck), s)  # what is written must load
    return save_checkpoint(d, ck)


def main(argv: list[str] | None = None) -> int:
    """``elasticflow convert OLD.pt NEW_DIR``: a legacy checkpoint to the safetensors format."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(
        prog="elasticflow convert",
        description="Convert a legacy torch.save checkpoint (elasticflow-checkpoint-v1) to a "
        "checkpoint folder (model.safetensors + config.json, and the training state when the "
        "file has one) or, for NEW ending in .safetensors, one file. The old file is read with "
        "torch.load(weights_only=True): a file that needs code to unpickle is refused.",
    )
    ap.add_argument("old", help="legacy checkpoint file (.pt)")
    ap.add_argument("new", help="new checkpoint folder, or NAME.safetensors (must not exist)")
    args = ap.parse_args(argv)
    try:
        out = convert_legacy(args.old, args.new)
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"elasticflow convert: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0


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
