"""``make_elasticflow_pre_post_processors``: LeRobot's pipelines around the policy.

LeRobot's default steps (rename, batch dimension, device, normaliser; unnormaliser, to CPU)
with the config's identity normalisation: the policy normalises inside with its own statistics
(:mod:`.modeling_elasticflow`), so a deployed export and the LeRobot pipeline see the same
robot-unit states and actions.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    PolicyAction,
    PolicyProcessorPipeline,
    make_default_pre_post_processors,
)

from .configuration_elasticflow import ElasticFlowConfig

__all__ = ["make_elasticflow_pre_post_processors"]


def make_elasticflow_pre_post_processors(
    config: ElasticFlowConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The pre-processor (batch in) and post-processor (action out) of an ElasticFlow policy."""
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
