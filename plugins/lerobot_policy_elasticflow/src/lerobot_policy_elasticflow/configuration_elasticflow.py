"""``ElasticFlowConfig``: the LeRobot policy config (``--policy.type=elasticflow``).

The network, objective and horizon recipe are ElasticFlow's own config system: ``recipe``
names a shipped config (``metaworld``, the MT50 state policy of ``elasticflow train --config
metaworld``) or a YAML file, and ``overrides`` changes fields of it (``["train.steps=6000",
"model.hidden=128"]``), exactly as ``elasticflow train --config RECIPE --set ...`` would. The
learning-rate schedule (``train.lr``, ``train.warmup_steps``, cosine to 10 % over
``train.steps``), AdamW (``train.weight_decay``, betas 0.9 / 0.99) and the gradient clip
(``train.grad_clip``) are the recipe's, so a run of ``lerobot-train --steps=N`` with
``train.steps=N`` trains with ``elasticflow train``'s schedule. The EMA is LeRobot's
(``--ema.type=constant --ema.decay=0.999``, the recipe's ``train.ema_decay``).

LeRobot's normaliser is the identity for every feature: the policy normalises inside, with the
statistics ElasticFlow's checkpoints and exports carry (actions to ``[-1, 1]`` by min/max,
states z-scored), taken from the dataset's ``meta/stats.json``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import LRSchedulerConfig

from elasticflow.config import Config, load_config
from elasticflow.training.chunks import window_steps

__all__ = ["ElasticFlowConfig", "ElasticFlowSchedulerConfig"]


@LRSchedulerConfig.register_subclass("elasticflow")
@dataclass
class ElasticFlowSchedulerConfig(LRSchedulerConfig):
    """``elasticflow train``'s schedule: linear warm-up over ``num_warmup_steps``, then cosine
    decay to 10 % of the peak over the rest of ``total_steps``."""

    num_warmup_steps: int = 200
    total_steps: int = 24000

    def build(self, optimizer: Any, num_training_steps: int) -> Any:
        from torch.optim.lr_scheduler import LambdaLR

        warm, total = self.num_warmup_steps, self.total_steps

        def factor(step: int) -> float:
            if step < warm:
                return (step + 1) / warm
            frac = (step - warm) / max(1, total - warm)
            return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))

        del num_training_steps  # the recipe's train.steps sets the cosine, as in elasticflow
        return LambdaLR(optimizer, factor, -1)


@PreTrainedConfig.register_subclass("elasticflow")
@dataclass
class ElasticFlowConfig(PreTrainedConfig):
    """ElasticFlow's one-step MeanFlow policy with an elastic control horizon, in LeRobot.

    Args:
        recipe: a shipped ElasticFlow config name (``metaworld``, ``tiny``, ...) or a YAML path.
        overrides: ``section.key=value`` changes to the recipe (``train.steps=6000``).
        control_hz: the robot's control rate (Hz); must equal the dataset's ``fps`` (checked
            when the policy is built). The action window LeRobot loads covers the recipe's
            longest horizon ``model.t_max`` at this rate.
        state_features: the input features concatenated into the state, in this order
            (``None``: ``observation.environment_state`` when the dataset has it, else
            ``observation.state``).
        n_action_steps: actions ``select_action`` plays from each chunk before the next call.
        horizon_s: a fixed control horizon (s) at inference; ``None``: the horizon head's.
        guidance_scale: classifier-free guidance scale at inference (1: none; ``None``: the
            recipe's ``objective.guidance_scale``).
        checkpoint_meta: filled in by the policy (JSON of ElasticFlow's checkpoint record:
            config, statistics, instructions); what ``elasticflow export`` reads.
    """

    recipe: str = "metaworld"
    overrides: list[str] = field(default_factory=list)
    control_hz: float = 80.0
    state_features: list[str] | None = None
    n_action_steps: int = 1
    horizon_s: float | None = None
    guidance_scale: float | None = None
    checkpoint_meta: str = ""
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (math.isfinite(self.control_hz) and 0 < self.control_hz <= 10_000):
            raise ValueError(f"policy.control_hz: must be in (0, 10000] Hz, got {self.control_hz}")
        if self.n_action_steps < 1:
            raise ValueError(f"policy.n_action_steps: must be >= 1, got {self.n_action_steps}")
        w = self.guidance_scale
        if w is not None and not (math.isfinite(w) and w >= 0):
            raise ValueError(f"policy.guidance_scale: must be >= 0, got {self.guidance_scale}")
        cfg = self.recipe_config()  # a bad recipe or override fails here, before any data
        m = cfg.model
        if self.horizon_s is not None and not m.t_min <= self.horizon_s <= m.t_max:
            raise ValueError(
                f"policy.horizon_s: {self.horizon_s} s is outside the recipe's horizon range "
                f"[{m.t_min}, {m.t_max}] s"
            )
        if cfg.objective.kind == "imf" or cfg.objective.guidance == "folded":
            raise ValueError(
                "policy.recipe: folded guidance (objective.guidance=folded, kind=imf) is not "
                "available through LeRobot's loop; train it with `elasticflow train`"
            )
        if cfg.model.vision_encoder is not None:
            raise ValueError(
                "policy.recipe: the plugin trains state policies; a recipe with a vision "
                "encoder trains with `elasticflow train` on the same LeRobot dataset folder"
            )

    def recipe_config(self) -> Config:
        """The ElasticFlow config of ``recipe`` with ``overrides`` applied (validated); for a
        trained policy, the one its ``checkpoint_meta`` recorded (so a checkpoint loads where
        the recipe's YAML file does not exist)."""
        from elasticflow.config import config_from_dict, resolve_config_path

        if self.checkpoint_meta:
            import json

            try:
                return config_from_dict(json.loads(self.checkpoint_meta)["config"])
            except (ValueError, KeyError, TypeError) as e:
                raise ValueError(f"policy.checkpoint_meta: not a checkpoint record: {e}") from e
        return load_config(resolve_config_path(self.recipe), list(self.overrides))

    # -- what LeRobot asks of a policy config ---------------------------------------------------

    @property
    def window(self) -> int:
        """Actions LeRobot loads per sample: the longest chunk's window plus one."""
        return window_steps(self.recipe_config().model.t_max, self.control_hz) + 1

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.window))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        t = self.recipe_config().train
        return AdamWConfig(
            lr=t.lr, betas=(0.9, 0.99), weight_decay=t.weight_decay, grad_clip_norm=t.grad_clip
        )

    def get_scheduler_preset(self) -> ElasticFlowSchedulerConfig:
        t = self.recipe_config().train
        return ElasticFlowSchedulerConfig(num_warmup_steps=t.warmup_steps, total_steps=t.steps)

    def validate_features(self) -> None:
        if self.image_features:
            raise ValueError(
                "policy.type=elasticflow: the dataset's camera features "
                f"{list(self.image_features)} are not used by the plugin (state policies); "
                "train a pixel policy with `elasticflow train` on the dataset folder, or drop "
                "the cameras"
            )
        names = list(self.input_features or {})
        for key in self.chosen_state_features():
            if key not in names:
                raise ValueError(
                    f"policy.state_features: {key!r} is not an input feature; the dataset's: "
                    f"{names}"
                )
        if self.action_feature is None:
            raise ValueError("policy.type=elasticflow: the dataset has no 'action' feature")

    def chosen_state_features(self) -> list[str]:
        """The state features, in order (see ``state_features``)."""
        if self.state_features is not None:
            return list(self.state_features)
        names = list(self.input_features or {})
        if "observation.environment_state" in names:
            return ["observation.environment_state"]
        return ["observation.state"]
