"""Moved: the runner to :mod:`elasticflow.deploy.runner`, ``elasticflow run`` to
:mod:`elasticflow.benchmark.run`; this old name stays an alias of both.

Every name of :mod:`elasticflow.deploy.runner` is available here (the same objects), and
``main`` (the ``elasticflow run`` command) resolves to :func:`elasticflow.benchmark.run.main` on
first use, so importing this module alone still loads no benchmark code.
"""

from __future__ import annotations

import importlib
from typing import Any

from elasticflow.deploy.runner import *  # noqa: F403
from elasticflow.deploy.runner import __all__ as __all__

_RUN_NAMES = ("main", "EXIT_BAD_INPUT", "EXIT_FAULT")


def __getattr__(name: str) -> Any:
    """The rest of the old module: ``elasticflow run``'s names, and the runner's private ones."""
    module = "elasticflow.benchmark.run" if name in _RUN_NAMES else "elasticflow.deploy.runner"
    return getattr(importlib.import_module(module), name)
