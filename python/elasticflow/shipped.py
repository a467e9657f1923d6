"""The files shipped inside the package: the default policy, as a checkpoint and exported.

Installed from the wheel they live in ``elasticflow/models/``; in a source checkout that folder
holds links to the repository's ``models/`` (the model card is ``models/README.md``). Nothing
here imports PyTorch, so the deploy path and the CLI can resolve ``"default"`` cheaply.
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "DEFAULT_CHECKPOINT",
    "DEFAULT_EXPORTED",
    "IN_WHEEL",
    "MODELS_DIR",
    "SHIPPED",
    "missing_from_install",
    "shipped_checkpoint",
    "shipped_export",
    "shipped_model",
]

_PACKAGE = Path(__file__).resolve().parent
#: ``elasticflow/models/`` of the installed package (links into ``models/`` in a checkout).
MODELS_DIR = _PACKAGE / "models"


def shipped_model(name: str) -> Path:
    """The path of the shipped file or folder ``name`` (it may be missing: callers check)."""
    return MODELS_DIR / name


#: The shipped default policy as a checkpoint folder (``config.json`` + ``model.safetensors``):
#: what ``--model default`` means for ``elasticflow eval`` and ``export``.
DEFAULT_CHECKPOINT = shipped_model("elasticflow-mt50")
#: The same policy exported (``elasticflow export``'s default for an MLP policy: an
#: AOTInductor package with the TorchScript export inside): what ``default`` means for
#: ``elasticflow run`` and :class:`elasticflow.RealtimeRunner`.
DEFAULT_EXPORTED = shipped_model("elasticflow-mt50.pt2")

#: The shipped policies by name (what ``--model NAME`` accepts besides paths; ``default`` is
#: ``elasticflow-mt50``): each is a checkpoint folder ``NAME/`` and its export ``NAME.pt2``
#: (``models/README.md`` is their card). A name wins over a file of the same name in the
#: working directory: write ``./NAME`` for that.
SHIPPED: dict[str, str] = {
    "elasticflow-mt50": "the default: ElasticFlow 1-NFE on Meta-World MT50 (state + instruction)",
    "elasticflow-multimodal": "ElasticFlow 1-NFE on the two-route wall and dial tasks"
    " (docs/multimodal.md), a plan every 4 steps",
    "elasticflow-mt10-vision": "ElasticFlow 1-NFE on Meta-World MT10 from one 64 px camera,"
    " proprioception and the instruction (docs/vision.md), a plan every 4 steps",
}


#: The shipped policies the wheel carries (``pyproject.toml`` excludes the others): the default
#: alone, so the wheel stays well under PyPI's 100 MB per file (35 MB of it). The rest live in
#: the repository's ``models/`` (in a checkout ``elasticflow/models/`` links to them, so their
#: names resolve there); an installed wheel names the file to fetch instead
#: (:func:`missing_from_install`).
IN_WHEEL: tuple[str, ...] = ("elasticflow-mt50",)
#: Where the models the wheel does not carry are published.
REPOSITORY_MODELS = "the ElasticFlow repository's models/ folder"


def missing_from_install(name: str, path: Path) -> str:
    """Why the shipped model ``name`` is not at ``path`` in this install, and what to do."""
    if name in IN_WHEEL:
        return f"the shipped policy {path} is missing from this install; reinstall the wheel"
    return (
        f"{name} is not in the wheel, which carries only {', '.join(IN_WHEEL)}: get "
        f"models/{path.name} from {REPOSITORY_MODELS} (models/README.md) and pass its path"
    )


def _shipped_name(spec: object) -> str | None:
    name = str(spec)
    name = "elasticflow-mt50" if name == "default" else name
    return name if name in SHIPPED else None


def shipped_checkpoint(spec: object) -> Path | None:
    """``"default"`` or a :data:`SHIPPED` name -> its checkpoint folder; anything else: None."""
    name = _shipped_name(spec)
    return None if name is None else shipped_model(name)


def shipped_export(spec: object) -> Path | None:
    """``"default"`` or a :data:`SHIPPED` name -> its exported file; anything else: None."""
    name = _shipped_name(spec)
    return None if name is None else shipped_model(f"{name}.pt2")
