"""``ElasticFlowPolicy``: ElasticFlow's network and MeanFlow objective inside LeRobot's loop.

Training (:meth:`ElasticFlowPolicy.forward`): LeRobot hands a batch of states, the next
``W = window_steps(t_max) + 1`` actions of each sample (the episode's last action repeated past
its end, ``action_is_pad`` marking them, exactly what ElasticFlow's sampler holds there) and the
task strings. The policy normalises them with its statistics, takes each sample's elastic
horizon label from its window (``horizon_labels``, the label ``elasticflow train`` computes for
that demo step), resamples the window to ``K`` knots over that horizon (the Rust spline), and
returns the MeanFlow loss (forward-mode JVP) plus the horizon head's loss: the same loss, on
the same chunks, as ``elasticflow train``.

Inference (:meth:`predict_action_chunk`): one network call (1-NFE) per chunk, over the horizon
the head picks, resampled to control steps ``[B, n, D]`` in robot units.

The network is ``self.model`` (ElasticFlow's ``MLPPolicy``/``DiTPolicy``); its weights are
``model.*`` in the ``model.safetensors`` LeRobot saves, and the config's ``checkpoint_meta``
holds ElasticFlow's checkpoint record, so ``elasticflow export`` reads the folder without lerobot.
"""

from __future__ import annotations

import json
import math
from collections import deque
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from elasticflow import _core
from elasticflow.config import Config, config_from_dict, replace
from elasticflow.modeling.checkpoint import CHECKPOINT_FORMAT, parse_config_json
from elasticflow.modeling.language import make_language_encoder
from elasticflow.modeling.loading import build_policy
from elasticflow.modeling.normalization import NormStats
from elasticflow.modeling.objectives import Objective
from elasticflow.training.chunks import label_grid, window_knots, window_labels

from .configuration_elasticflow import ElasticFlowConfig

__all__ = ["ElasticFlowPolicy"]

#: ``source`` of the checkpoint record (config.json's field).
SOURCE = "lerobot_policy_elasticflow"


def _stat(stats: dict[str, Any], key: str, name: str) -> list[float]:
    """``stats[key][name]`` as a flat list of floats, or a ValueError naming both."""
    try:
        v = np.asarray(stats[key][name], dtype=np.float64).reshape(-1)
    except (KeyError, TypeError, ValueError):
        raise ValueError(
            f"dataset stats: no {name!r} for {key!r} (meta/stats.json); ElasticFlow normalises "
            "actions by min/max and states by mean/std"
        ) from None
    if not np.all(np.isfinite(v)):
        raise ValueError(f"dataset stats: {key}.{name} holds NaN/inf")
    return [float(x) for x in v]


def new_checkpoint_meta(
    config: ElasticFlowConfig, dataset_stats: dict[str, Any] | None, dataset_meta: Any
) -> dict[str, Any]:
    """ElasticFlow's checkpoint record for a policy about to be trained on a dataset: the
    recipe with the dataset's sizes, the statistics, the control rate and the task strings."""
    if dataset_stats is None or dataset_meta is None:
        raise ValueError(
            "ElasticFlowPolicy: a new policy needs the dataset's stats and metadata "
            "(lerobot-train passes them); load a trained one with from_pretrained"
        )
    fps = float(dataset_meta.fps)
    if not math.isclose(fps, config.control_hz, rel_tol=1e-9):
        raise ValueError(
            f"policy.control_hz={config.control_hz} but the dataset records at {fps} fps; "
            f"pass --policy.control_hz={fps:g}"
        )
    keys = config.chosen_state_features()
    feats = config.input_features or {}
    state_dim = sum(int(np.prod(feats[k].shape)) for k in keys)
    action_dim = int(np.prod(config.action_feature.shape))  # type: ignore[union-attr]
    base = config.recipe_config()
    cfg = replace(
        base,
        model={"state_dim": state_dim, "action_dim": action_dim},
        train={"data": [str(dataset_meta.root)], "state_keys": keys, "image_keys": []},
    )
    norm = {
        "action_min": _stat(dataset_stats, "action", "min"),
        "action_max": _stat(dataset_stats, "action", "max"),
        "state_mean": [x for k in keys for x in _stat(dataset_stats, k, "mean")],
        "state_std": [x for k in keys for x in _stat(dataset_stats, k, "std")],
    }
    tasks = sorted(str(t) for t in dataset_meta.tasks.index)
    language = make_language_encoder(cfg.model.language_encoder)
    return {
        "format": CHECKPOINT_FORMAT,
        "config": cfg.to_dict(),
        "norm_stats": norm,
        "control_hz": fps,
        "language_encoder": language.name,
        "instructions": tasks,
        "weights": "raw",
        "step": 0,
        "train_seconds": 0.0,
        "commit": None,
        "parameters": build_policy(cfg, language).num_parameters(),
        "source": SOURCE,
    }


class ElasticFlowPolicy(PreTrainedPolicy):
    """ElasticFlow's one-step MeanFlow policy as a LeRobot policy (``--policy.type=elasticflow``).

    Batches (after LeRobot's pre-processor, identity normalisation): the state features
    ``[B, S_k]`` (:meth:`ElasticFlowConfig.chosen_state_features`), ``action`` ``[B, W, D]`` in
    robot units (training), ``task`` a list of ``B`` instruction strings.
    """

    config_class = ElasticFlowConfig
    name = "elasticflow"

    def __init__(
        self,
        config: ElasticFlowConfig,
        dataset_stats: dict[str, Any] | None = None,
        dataset_meta: Any = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(config)
        config.validate_features()
        if not config.checkpoint_meta:  # a new policy: its record from the dataset
            meta = new_checkpoint_meta(config, dataset_stats, dataset_meta)
            config.checkpoint_meta = json.dumps(meta)
        self.meta: dict[str, Any] = parse_config_json(config.checkpoint_meta, "checkpoint_meta")
        self.ef_config: Config = config_from_dict(self.meta["config"])
        self.state_keys: list[str] = list(self.ef_config.train.state_keys or [])
        self.stats = NormStats.from_dict(self.meta["norm_stats"])
        self.control_hz = float(self.meta["control_hz"])
        # not a submodule: the frozen encoder's weights stay out of model.safetensors
        self.__dict__["language"] = make_language_encoder(self.meta["language_encoder"])
        self.model = build_policy(self.ef_config, self.language)
        self.objective = Objective(self.ef_config.objective)
        m, t = self.ef_config.model, self.ef_config.train
        self.elastic = t.elastic_horizon
        self.grid = label_grid(m.t_min, m.t_max, self.control_hz)
        self._gen: torch.Generator | None = None
        self._rng = np.random.default_rng(t.seed)
        self._queue: deque[Tensor] = deque()

    # -- LeRobot's policy API -------------------------------------------------------------------

    def get_optim_params(self) -> Any:
        return [p for p in self.model.parameters() if p.requires_grad]

    def reset(self) -> None:
        self._queue.clear()

    def _generator(self, device: torch.device) -> torch.Generator:
        if self._gen is None or self._gen.device != device:
            self._gen = torch.Generator(device=device).manual_seed(self.ef_config.train.seed)
        return self._gen

    def _state(self, batch: dict[str, Any]) -> Tensor:
        """The normalised state ``[B, S]`` from the batch's state features."""
        missing = [k for k in self.state_keys if k not in batch]
        if missing:
            raise ValueError(f"ElasticFlowPolicy: the batch lacks {missing} (has {sorted(batch)})")
        parts = [batch[k].reshape(batch[k].shape[0], -1).float() for k in self.state_keys]
        return self.stats.normalize_state(torch.cat(parts, dim=-1))

    def _tasks(self, batch: dict[str, Any], b: int) -> list[str]:
        task = batch.get("task")
        if isinstance(task, str):
            task = [task] * b
        if not isinstance(task, (list, tuple)) or len(task) != b:
            raise ValueError(f"ElasticFlowPolicy: 'task' must hold {b} instruction strings")
        return [str(x) for x in task]

    def _horizons(self, windows: np.ndarray) -> np.ndarray:
        """Each sample's horizon ``T`` (s): its elastic label, a uniform draw or the fixed one."""
        m, t = self.ef_config.model, self.ef_config.train
        if t.horizon == "label":
            return window_labels(windows, self.control_hz, m.num_knots, self.grid, t.label_tol)
        if t.horizon == "uniform":
            return self._rng.uniform(m.t_min, m.t_max, len(windows)).astype(np.float32)
        return np.full(len(windows), float(t.horizon), dtype=np.float32)

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[Tensor, dict]:
        """The MeanFlow loss of the batch (plus the horizon head's) and its metrics."""
        if reduction != "mean":
            raise ValueError("ElasticFlowPolicy.forward: only reduction='mean' is supported")
        state = self._state(batch)
        device = state.device
        actions = self.stats.normalize_actions(batch["action"].float())  # [B, W, D]
        windows = actions.detach().cpu().numpy()
        horizons = self._horizons(windows)
        m, t = self.ef_config.model, self.ef_config.train
        x = torch.from_numpy(window_knots(windows, horizons, self.control_hz, m.num_knots))
        x, horizon = x.to(device), torch.from_numpy(horizons).to(device)
        tokens, mask = self.language.encode(self._tasks(batch, state.shape[0]))
        gen = self._generator(device)
        drop = (
            torch.rand(x.shape[0], generator=gen, device=device) < self.ef_config.objective.p_drop
        )
        ctx = self.model.encode_context(state, tokens.to(device), mask.to(device), None,
                                        drop_language=drop)  # fmt: skip
        loss, metrics = self.objective.loss(self.model, x, horizon, ctx, None, generator=gen)
        h_loss = torch.zeros((), device=device)
        if self.elastic and t.horizon_loss_weight > 0:
            target = horizon
            if t.head_labels:  # uniform chunks, the head learns the labels
                lab = window_labels(windows, self.control_hz, m.num_knots, self.grid, t.label_tol)
                target = torch.from_numpy(lab).to(device)
            h_loss = (((self.model.predict_horizon(ctx) - target) / m.t_max) ** 2).mean()
        total = loss + t.horizon_loss_weight * h_loss
        info = {"meanflow_loss": float(loss.detach()), "horizon_loss": float(h_loss.detach())}
        return total, {**info, **metrics}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        """One 1-NFE chunk per row, resampled to control steps: ``[B, n, D]`` in robot units
        (``n = round(T * control_hz)`` of the longest row; shorter rows hold their last
        action). ``kwargs``: ``noise`` ``[B, K, D]``, the sampler's ``z_1``."""
        self.eval()
        state = self._state(batch)
        b, device = state.shape[0], state.device
        tokens, mask = self.language.encode(self._tasks(batch, b))
        tokens, mask = tokens.to(device), mask.to(device)
        ctx = self.model.encode_context(state, tokens, mask, None)
        w = self.config.guidance_scale
        w = self.ef_config.objective.guidance_scale if w is None else w
        null = None
        if w != 1.0:
            drop = torch.ones(b, dtype=torch.bool, device=device)
            null = self.model.encode_context(state, tokens, mask, None, drop_language=drop)
        m = self.ef_config.model
        if self.config.horizon_s is not None:
            horizon = torch.full((b,), float(self.config.horizon_s), device=device)
        elif self.elastic:
            horizon = self.model.predict_horizon(ctx)
        else:
            horizon = torch.full((b,), 0.5 * (m.t_min + m.t_max), device=device)
        x = self.objective.sample(
            self.model, horizon, ctx, null, nfe=self.ef_config.objective.nfe,
            guidance_scale=w, noise=kwargs.get("noise"),
            shape=(b, m.num_knots, m.action_dim), generator=self._generator(device),
        )  # fmt: skip
        knots = self.stats.denormalize_actions(x.clamp(-1.0, 1.0)).cpu().numpy()
        rows = [_core.resample_chunk(k, float(h), self.control_hz)
                for k, h in zip(knots, horizon.double().cpu().numpy(), strict=True)]  # fmt: skip
        n = max(r.shape[0] for r in rows)
        out = np.stack([np.concatenate([r, np.repeat(r[-1:], n - len(r), 0)]) for r in rows])
        return torch.from_numpy(out.astype(np.float32)).to(device)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        """The next action ``[B, D]``: a new chunk every ``n_action_steps`` calls."""
        if not self._queue:
            chunk = self.predict_action_chunk(batch, **kwargs)
            steps = min(self.config.n_action_steps, chunk.shape[1])
            self._queue.extend(chunk[:, :steps].transpose(0, 1))
        return self._queue.popleft()
