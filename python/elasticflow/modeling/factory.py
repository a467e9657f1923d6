"""Building a policy network from its configuration.

:func:`build_policy` turns a :class:`~elasticflow.config.Config` (its ``model`` section) and a
language encoder into the network it names: the DiT (``model.backbone: dit``) or the FiLM-MLP
(``mlp``). Training, checkpoint loading and export all build their networks here.
"""

from __future__ import annotations

from elasticflow.config import Config
from elasticflow.modeling.dit import ElasticFlowPolicy
from elasticflow.modeling.encoders import LanguageEncoder, make_vision_encoder
from elasticflow.modeling.mlp import MLPPolicy, PolicyNetwork

__all__ = ["PolicyNetwork", "build_policy"]


def build_policy(cfg: Config, language: LanguageEncoder) -> PolicyNetwork:
    """The policy network of ``cfg`` (its ``model.backbone``) for a language encoder (and the
    configured vision one)."""
    vision = make_vision_encoder(cfg.model.vision_encoder, cfg.model.image_dim)
    if cfg.model.backbone == "mlp":
        return MLPPolicy(cfg.model, language.dim, vision)
    return ElasticFlowPolicy(cfg.model, language.dim, vision)
