"""The files shipped inside the package: the default policy, as a checkpoint and exported.

Installed from the wheel they live in ``elasticflow/models/``; in a source checkout that folder
holds links to the repository's ``models/`` (the model card is ``models/README.md``). Nothing
here imports PyTorch, so the deploy path and the CLI can resolve ``"default"`` cheaply.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["DEFAULT_CHECKPOINT", "DEFAULT_EXPORTED", "MODELS_DIR", "shipped_model"]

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
