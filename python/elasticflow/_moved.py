"""Old module names (before the package was split by role) kept as aliases of the new ones.

Every module that moved in the split (``elasticflow.runner`` -> :mod:`elasticflow.deploy.runner`,
...) keeps a one-line module at its old path that calls :func:`alias`, so imports written
against the old layout keep working and get the very same module object.
"""

from __future__ import annotations

import importlib
import sys

#: old module name -> the module it now is (or, for a module that was split, the new home of
#: most of it); ``tests/test_layout.py`` imports every pair.
MOVED: dict[str, str] = {
    "elasticflow.time_embedding": "elasticflow.modeling.time_embedding",
    "elasticflow.encoders": "elasticflow.modeling.encoders",
    "elasticflow.policy": "elasticflow.modeling.dit",
    "elasticflow.mlp_policy": "elasticflow.modeling.mlp",
    "elasticflow.objectives": "elasticflow.modeling.objectives",
    "elasticflow.checkpoint": "elasticflow.modeling.checkpoint",
    "elasticflow.inference": "elasticflow.modeling.inference",
    "elasticflow.data": "elasticflow.training.data",
    "elasticflow.train": "elasticflow.training.train",
    "elasticflow.export": "elasticflow.deploy.export",
    "elasticflow.exported": "elasticflow.deploy.exported",
    "elasticflow.robot": "elasticflow.deploy.robot",
    "elasticflow.logger": "elasticflow.deploy.logger",
    "elasticflow.loop_demo": "elasticflow.deploy.loop_demo",
    "elasticflow.demos": "elasticflow.benchmark.demos",
    "elasticflow.evaluate": "elasticflow.benchmark.evaluate",
    "elasticflow.envs.metaworld": "elasticflow.benchmark.metaworld",
    "elasticflow.envs.instructions": "elasticflow.benchmark.instructions",
    "elasticflow.runner": "elasticflow.deploy.runner",
}


def alias(old: str, new: str) -> None:
    """Makes the module name ``old`` refer to the module ``new`` (imported now)."""
    sys.modules[old] = importlib.import_module(new)
