"""ElasticFlow's one-step MeanFlow policy as a LeRobot plugin (``--policy.type=elasticflow``).

LeRobot imports this package (its distribution name starts with ``lerobot_policy_``), which
registers :class:`ElasticFlowConfig`; LeRobot finds :class:`ElasticFlowPolicy` in
:mod:`.modeling_elasticflow` and :func:`make_elasticflow_pre_post_processors` in
:mod:`.processor_elasticflow` by its naming convention. :mod:`.adapter` makes any LeRobot policy
a chunk model for ElasticFlow's evaluation and ``RealtimeRunner``.
"""

from __future__ import annotations

from typing import Any

from .configuration_elasticflow import ElasticFlowConfig, ElasticFlowSchedulerConfig

__all__ = [
    "ElasticFlowConfig",
    "ElasticFlowPolicy",
    "ElasticFlowSchedulerConfig",
    "make_elasticflow_pre_post_processors",
]


def __getattr__(name: str) -> Any:
    # the policy and the processors import torch-heavy modules: on first use only
    if name == "ElasticFlowPolicy":
        from .modeling_elasticflow import ElasticFlowPolicy

        return ElasticFlowPolicy
    if name == "make_elasticflow_pre_post_processors":
        from .processor_elasticflow import make_elasticflow_pre_post_processors

        return make_elasticflow_pre_post_processors
    raise AttributeError(name)
