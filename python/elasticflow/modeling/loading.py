"""Loading a trained policy: the one place where a checkpoint becomes a network.

- :data:`DEFAULT_MODEL` and :func:`resolve_model_path` -- what ``"default"`` means (the shipped
  checkpoint, inside the installed package).
- :func:`build_policy` -- the network a config names (``model.backbone``), untrained.
- :func:`load_policy` -- a checkpoint folder or file to a :class:`LoadedPolicy`: the network in
  eval mode with its weights, its language encoder, its config and its checkpoint record.

``PolicyBase.from_pretrained``, :class:`~elasticflow.modeling.inference.ChunkPolicy`, export and
training's ``--resume`` all load through here. The backbones register themselves by name when
their class is defined (``class MLPPolicy(PolicyBase, backbone="mlp")``), so this module never
imports them and the imports inside :mod:`elasticflow.modeling` stay free of cycles.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from elasticflow.checks import MAX_PARAMETERS
from elasticflow.config import Config, OperatingPoint, config_from_dict
from elasticflow.modeling.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_weights,
    select_weights,
)
from elasticflow.modeling.language import LanguageEncoder, language_dim, make_language_encoder
from elasticflow.modeling.vision import make_vision_encoder
from elasticflow.shipped import (
    DEFAULT_CHECKPOINT,
    SHIPPED,
    missing_from_install,
    shipped_checkpoint,
)

if TYPE_CHECKING:  # type names only: the backbones import this module, not the reverse
    from elasticflow.modeling.base import PolicyBase

__all__ = [
    "DEFAULT_MODEL",
    "LoadedPolicy",
    "build_policy",
    "expected_weights",
    "load_policy",
    "network_for",
    "read_checkpoint",
    "register_backbone",
    "resolve_model_path",
]

#: The policy shipped with the package (``--model default``): a checkpoint folder.
DEFAULT_MODEL = DEFAULT_CHECKPOINT

#: ``model.backbone`` name -> network class (filled by :func:`register_backbone`).
_BACKBONES: dict[str, type[PolicyBase]] = {}


def register_backbone(name: str, cls: type[PolicyBase]) -> None:
    """Makes ``cls`` the network of ``model.backbone: name`` (``PolicyBase`` subclasses call it
    through ``backbone=`` in their class statement)."""
    if name in _BACKBONES and _BACKBONES[name] is not cls:
        raise ValueError(f"backbone {name!r} is already {_BACKBONES[name].__qualname__}")
    _BACKBONES[name] = cls


def resolve_model_path(spec: str | Path) -> Path:
    """``"default"`` or a shipped name (:data:`elasticflow.shipped.SHIPPED`) -> that shipped
    policy folder; anything else is a checkpoint folder or file that must exist."""
    shipped = shipped_checkpoint(spec)
    if shipped is not None:
        if not shipped.is_dir():
            name = "elasticflow-mt50" if str(spec) == "default" else str(spec)
            raise FileNotFoundError(f"model: {missing_from_install(name, shipped)}")
        return shipped
    p = Path(spec)
    if not p.exists():
        names = ", ".join(["default", *SHIPPED])
        raise FileNotFoundError(
            f"model: no checkpoint file or folder {p} (the shipped models are {names})"
        )
    return p


def build_policy(cfg: Config, language: LanguageEncoder) -> PolicyBase:
    """The untrained network of ``cfg`` (its ``model.backbone``) for a language encoder (and
    the configured vision one)."""
    cls = _BACKBONES.get(cfg.model.backbone)  # elasticflow.modeling imports every backbone
    if cls is None:
        raise ValueError(
            f"model.backbone: no network {cfg.model.backbone!r}; known: {sorted(_BACKBONES)}"
        )
    vision = make_vision_encoder(cfg.model.vision_encoder, cfg.model.image_dim)
    return cls(cfg.model, language.dim, vision)


#: safetensors' names of the torch dtypes a network holds.
_SAFETENSORS_DTYPES = {
    torch.float32: "F32", torch.float64: "F64", torch.float16: "F16", torch.bfloat16: "BF16",
    torch.int64: "I64", torch.int32: "I32", torch.int16: "I16", torch.int8: "I8",
    torch.uint8: "U8", torch.bool: "BOOL",
}  # fmt: skip


def network_for(meta: dict[str, Any]) -> PolicyBase | None:
    """The network that the checkpoint record ``meta`` (a checked ``config.json``) builds,
    on PyTorch's ``meta`` device: its names, shapes and parameter count, with no memory
    allocated and no data read. None for a SigLIP or MobileNet vision encoder, whose size only
    its own files know (its weights are then checked after reading).

    Raises:
        CheckpointError: more than :data:`~elasticflow.checks.MAX_PARAMETERS` parameters,
            naming the sizes.
    """
    config = config_from_dict(meta["config"])
    spec = config.model.vision_encoder
    if spec is not None and spec.strip().lower().startswith(("siglip", "mobilenet")):
        return None
    lang = language_dim(str(meta["language_encoder"]))
    cls = _BACKBONES.get(config.model.backbone)
    if cls is None:
        raise CheckpointError(f"model.backbone: no network {config.model.backbone!r}")
    with torch.device("meta"):
        vision = make_vision_encoder(spec, config.model.image_dim)
        net = cls(config.model, lang, vision)
    n = sum(p.numel() for p in net.parameters())
    if n > MAX_PARAMETERS:
        m = config.model
        raise CheckpointError(
            f"config.model: hidden={m.hidden}, depth={m.depth}, mlp_ratio={m.mlp_ratio} with "
            f"{lang}-D language tokens build {n:,} parameters; the limit is {MAX_PARAMETERS:,}"
        )
    return net


def expected_weights(meta: dict[str, Any]) -> dict[str, tuple[tuple[int, ...], str]] | None:
    """The tensors (name -> shape, safetensors dtype) that the checkpoint record ``meta``
    builds (:func:`network_for`; None for a SigLIP vision encoder)."""
    net = network_for(meta)
    if net is None:
        return None
    return {k: (tuple(v.shape), _SAFETENSORS_DTYPES.get(v.dtype, str(v.dtype)))
            for k, v in net.state_dict().items()}  # fmt: skip


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """:func:`~elasticflow.modeling.checkpoint.load_checkpoint` with every check of a load:
    ``config.json`` against the schema, then the weights' names, shapes and dtypes in the
    safetensors header against the network the config builds (:func:`expected_weights`),
    all before any tensor data is read. What ``load_policy``, export and ``--resume`` use."""
    return load_checkpoint(path, expect=expected_weights)


@dataclass
class LoadedPolicy:
    """A checkpoint, loaded: ``network`` (eval mode, its :attr:`~PolicyBase.checkpoint_info`
    set), the ``language`` encoder it was trained with, its whole ``config``, the ``path`` it
    came from and its :class:`~elasticflow.config.OperatingPoint` (the checkpoint's own, or
    replanning at every step, 4 blend steps and the objective's guidance scale for a checkpoint
    that records none)."""

    network: PolicyBase
    language: LanguageEncoder
    config: Config
    path: Path
    operating_point: OperatingPoint

    @property
    def info(self) -> dict[str, Any]:
        """The checkpoint record: ``config.json``'s fields (no tensors)."""
        info = self.network.checkpoint_info
        assert info is not None  # set by load_policy
        return info


def default_operating_point(config: Config) -> OperatingPoint:
    """The operating point of a checkpoint that records none: a plan at every control step,
    4 blend steps, and the training config's guidance scale (1 for folded guidance)."""
    obj = config.objective
    w = 1.0 if obj.guidance == "folded" else obj.guidance_scale
    return OperatingPoint(guidance_scale=w)


def load_policy(path: str | Path, weights: str = "ema") -> LoadedPolicy:
    """Loads a checkpoint folder, a one-file ``.safetensors`` checkpoint or ``"default"``.

    ``weights``: ``"ema"`` (default) or ``"raw"`` (training checkpoints hold both). Reads
    safetensors and JSON only: nothing is fetched or unpickled. Raises ``FileNotFoundError``
    when nothing is at ``path`` and :class:`~elasticflow.modeling.checkpoint.CheckpointError`
    naming the file and the fault for anything it cannot use.
    """
    p = resolve_model_path(path)
    ck = read_checkpoint(p)
    config = config_from_dict(ck["config"])
    language = make_language_encoder(str(ck["language_encoder"]))
    net = build_policy(config, language)
    load_weights(net, select_weights(ck, weights), str(p))
    if ck["parameters"] != net.num_parameters():  # the record must describe its network
        raise CheckpointError(
            f"checkpoint: {p}: parameters is {ck['parameters']!r}, the config builds "
            f"{net.num_parameters():,} trainable parameters"
        )
    info = {k: v for k, v in ck.items() if k not in ("model", "ema", "optimizer", "rng")}
    info["weights"] = weights
    net.checkpoint_info = info
    if "operating_point" in ck:
        op = OperatingPoint.from_dict(ck["operating_point"])
    else:
        op = default_operating_point(config)
    return LoadedPolicy(net.eval(), language, config, p, op)
