"""``elasticflow convert``: a legacy ``torch.save`` checkpoint (``elasticflow-checkpoint-v1``,
a pickle) to the safetensors + JSON format of :mod:`elasticflow.modeling.checkpoint`.

The old file is read with ``torch.load(weights_only=True)``: only tensors and plain containers
unpickle, so a file whose unpickling would run code is refused, not run. Every key is checked,
and what is written passes every check of a load first (the ``config.json`` schema, the weight
shapes and the parameter count of the network the config builds), so ``convert`` never writes
a checkpoint that loading refuses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from elasticflow.modeling.checkpoint import (
    _FIELDS,
    _TENSOR_KEYS,
    LEGACY_FORMAT,
    CheckpointError,
    _config_json,
    parse_config_json,
    save_checkpoint,
)
from elasticflow.modeling.loading import network_for
from elasticflow.outputs import check_output

__all__ = ["convert_legacy", "main"]


def _legacy_state(v: Any, key: str) -> dict[str, torch.Tensor]:
    """A state dict of a legacy file: str -> finite tensor. Raises ValueError naming the key."""
    if not isinstance(v, dict) or not v:
        raise ValueError(f"{key!r} must be a non-empty dict of tensors, got {type(v).__name__}")
    for k, t in v.items():
        if not isinstance(k, str) or not isinstance(t, torch.Tensor):
            raise ValueError(f"{key}[{k!r}] must be a tensor, got {type(t).__name__}")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise ValueError(f"{key}[{k!r}] holds NaN or inf")
    return v


def _legacy_optimizer(v: Any) -> dict[str, Any]:
    if not isinstance(v, dict) or not isinstance(v.get("state"), dict):
        raise ValueError("'optimizer' must be a dict with a dict 'state'")
    if not isinstance(v.get("param_groups"), list) or not all(
        isinstance(g, dict) for g in v["param_groups"]
    ):
        raise ValueError("optimizer.param_groups must be a list of dicts")
    for idx, slot in v["state"].items():
        if not isinstance(idx, int) or not isinstance(slot, dict):
            raise ValueError(f"optimizer.state[{idx!r}] must be a dict under an integer index")
        for name, x in slot.items():
            where = f"optimizer.state[{idx}][{name!r}]"
            if isinstance(x, torch.Tensor):
                if x.is_floating_point() and not bool(torch.isfinite(x).all()):
                    raise ValueError(f"{where} holds NaN or inf")
            elif isinstance(x, bool) or not isinstance(x, int | float):
                raise ValueError(f"{where} must be a tensor or a number, got {type(x).__name__}")
    return v


def _legacy_norm_stats(v: Any) -> dict[str, list[float]]:
    from elasticflow.modeling.normalization import NORM_KEYS

    if not isinstance(v, dict):
        raise ValueError(f"'norm_stats' must be a dict, got {type(v).__name__}")
    out = {}
    for k in NORM_KEYS:
        if k not in v:
            raise ValueError(f"norm_stats lacks {k!r}")
        x = v[k]
        if isinstance(x, str | bytes | dict) or x is None:
            raise ValueError(f"norm_stats.{k} must be a tensor or list, got {type(x).__name__}")
        try:
            out[k] = [float(e) for e in torch.as_tensor(x, dtype=torch.float64).flatten()]
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"norm_stats.{k} must hold numbers, got {type(x).__name__}") from None
    return out


def _legacy_ck(old: dict[str, Any], s: Path) -> dict[str, Any]:
    """The v2 checkpoint dict of a v1 one, every key checked (ValueError naming it)."""
    ck = {k: v for k, v in old.items() if k in _FIELDS or k in _TENSOR_KEYS}
    ck.pop("format", None)
    ck.setdefault("weights", "ema")
    ck.setdefault("source", str(s))
    if "ema" not in ck:
        raise ValueError("lacks key 'ema' (the policy's weights)")
    ck["ema"] = _legacy_state(ck["ema"], "ema")
    ck["model"] = _legacy_state(ck.get("model", ck["ema"]), "model")
    if "optimizer" in ck:
        ck["optimizer"] = _legacy_optimizer(ck["optimizer"])
    rng = ck.get("rng", {})
    if not isinstance(rng, dict) or not all(isinstance(t, torch.Tensor) for t in rng.values()):
        raise ValueError("'rng' must be a dict of tensors")
    for key, (_types, required) in _FIELDS.items():
        if required and key not in ck and key != "format":
            raise ValueError(f"lacks key {key!r}")
    ck["norm_stats"] = _legacy_norm_stats(ck["norm_stats"])
    return ck


def convert_legacy(src: str | Path, dst: str | Path) -> Path:
    """Converts a v1 ``torch.save`` checkpoint to a v2 folder (or ``.safetensors`` file).

    Reads with ``torch.load(weights_only=True)``: only tensors and plain containers
    unpickle, so a file whose unpickling would run code is refused, not run. Every key is
    checked (a list where a dict belongs, a string where a tensor belongs, a missing key, NaN
    weights: one :class:`CheckpointError` line naming the key) and the result must pass the
    schema of every load (:func:`parse_config_json`) before anything is written.
    """
    s, d = Path(src), Path(dst)
    if not s.is_file():
        raise FileNotFoundError(f"convert: no file {s}")
    if d.exists() or d.is_symlink():
        raise CheckpointError(f"convert: {d} exists; choose a new path")
    check_output("NEW", d, inputs=[s], folder=d.suffix != ".safetensors")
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
    try:
        ck = _legacy_ck(old, s)
    except ValueError as e:
        raise CheckpointError(f"convert: {s}: {e}") from None
    if d.suffix == ".safetensors":  # one file: the policy only
        ck.pop("optimizer", None)
        ck.pop("rng", None)
    meta = parse_config_json(_config_json(ck), s)  # what is written must load
    ck["config"] = meta["config"]
    _check_network(meta, ck["ema"], s)
    return save_checkpoint(d, ck)


def _check_network(meta: dict[str, Any], weights: dict[str, torch.Tensor], s: Path) -> None:
    """The weights are those of the network the config builds (names, shapes, dtypes), and
    ``parameters`` is its trainable count; built on the ``meta`` device (no memory)."""
    net = network_for(meta)
    if net is None:  # a SigLIP encoder: its folder alone knows the sizes; checked at load
        return
    want = net.state_dict()
    for k in sorted(set(want) | set(weights)):
        if k not in weights or k not in want:
            where = "lacks" if k not in weights else "has the unexpected weight"
            raise CheckpointError(f"convert: {s}: 'ema' {where} {k!r} (the config's network)")
        if tuple(weights[k].shape) != tuple(want[k].shape) or weights[k].dtype != want[k].dtype:
            raise CheckpointError(
                f"convert: {s}: ema[{k!r}] is {list(weights[k].shape)} {weights[k].dtype}, the "
                f"config builds {list(want[k].shape)} {want[k].dtype}"
            )
    n = sum(p.numel() for p in net.parameters() if p.requires_grad)
    if meta["parameters"] != n:
        raise CheckpointError(
            f"convert: {s}: parameters is {meta['parameters']!r}, the config builds {n:,}"
        )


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
        print(f"elasticflow convert: {str(e).removeprefix('convert: ')}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
