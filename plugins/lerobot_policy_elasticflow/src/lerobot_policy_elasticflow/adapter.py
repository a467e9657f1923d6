"""Any LeRobot policy as an ElasticFlow chunk model: for the closed-loop evaluation and the runtime.

:class:`LeRobotChunkModel` loads a checkpoint LeRobot saved (``.../pretrained_model``: ACT,
Diffusion Policy, ElasticFlow, any type ``lerobot`` can build) with its pre- and
post-processors, and answers a robot state and an instruction with the policy's action chunk
in robot units:

- :meth:`LeRobotChunkModel.chunks` (a batch, for ``elasticflow eval --model lerobot:PATH``):
  ``[B, n, D]``, one row per control step;
- :meth:`LeRobotChunkModel.plan` (one state, for ``RealtimeRunner``): the chunk as an
  ElasticFlow :class:`~elasticflow.deploy.exported.Plan`, ``n + 1`` knots over ``n`` control
  steps (the last action repeated), which the runtime's spline passes through exactly, so the
  scheduler plays the policy's own actions.

The robot state becomes the policy's input features through ``features``: ``"metaworld"``
maps Meta-World's 39-D observation to ``observation.environment_state`` and its
proprioception to ``observation.state`` (what ``elasticflow data lerobot`` writes). A policy
with an observation history (Diffusion Policy's ``n_obs_steps``) gets the current observation
repeated, as LeRobot's own ``select_action`` fills it at an episode's start.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from elasticflow.deploy.exported import Plan

__all__ = ["FEATURE_MAPS", "LeRobotChunkModel", "metaworld_features"]

#: A robot's states ``[B, S]`` -> the policy's observation features (``[B, ...]`` each).
FeatureMap = Callable[[npt.NDArray[np.float32]], dict[str, npt.NDArray[np.float32]]]


def metaworld_features(states: npt.NDArray[np.float32]) -> dict[str, npt.NDArray[np.float32]]:
    """Meta-World's 39-D observations ``[B, 39]`` as ``elasticflow data lerobot`` writes them."""
    from elasticflow.benchmark.metaworld import proprio

    s = np.asarray(states, dtype=np.float32)
    return {"observation.state": proprio(s), "observation.environment_state": s}


#: ``features`` names -> (map, the robot state size it takes).
FEATURE_MAPS: dict[str, tuple[FeatureMap, int]] = {"metaworld": (metaworld_features, 39)}


class LeRobotChunkModel:
    """A LeRobot policy checkpoint as a chunk model (see the module docstring).

    Args:
        path: a folder LeRobot saved (``config.json``, ``model.safetensors``, the processors).
        features: a name of :data:`FEATURE_MAPS` (``"metaworld"``) or ``(map, state_dim)``.
        device: torch device of the policy.
        control_hz: the robot's control rate (Hz), the rate of the policy's actions.
        seed: torch seed of the policy's sampler (Diffusion Policy's noise).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        features: str | tuple[FeatureMap, int] = "metaworld",
        device: str = "cpu",
        control_hz: float = 80.0,
        seed: int = 0,
    ) -> None:
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        self.path = Path(path)
        if not (self.path / "config.json").is_file():
            raise FileNotFoundError(f"model: {self.path} holds no LeRobot config.json")
        if isinstance(features, str):
            if features not in FEATURE_MAPS:
                raise ValueError(f"features: {features!r}; known: {sorted(FEATURE_MAPS)}")
            features = FEATURE_MAPS[features]
        self.features, self.state_dim = features
        torch.manual_seed(seed)
        cfg = PreTrainedConfig.from_pretrained(self.path)
        cfg.device = device
        self.config = cfg
        self.policy = get_policy_class(cfg.type).from_pretrained(self.path, config=cfg)
        self.policy.eval()
        self.pre, self.post = make_pre_post_processors(cfg, pretrained_path=str(self.path))
        self.control_hz = float(control_hz)
        act = cfg.action_feature
        if act is None:
            raise ValueError(f"model: {self.path} has no 'action' output feature")
        self.action_dim = int(np.prod(act.shape))
        self.inputs = [
            k for k in (cfg.input_features or {}) if not k.startswith("observation.images")
        ]
        self.n_obs = int(getattr(cfg, "n_obs_steps", 1) or 1)
        self.history = cfg.observation_delta_indices is not None
        self.action_min, self.action_max = self._action_range()
        self.num_knots = self.chunk_steps() + 1
        self.t_min_s = self.t_max_s = self.chunk_steps() / self.control_hz
        if cfg.type == "elasticflow":  # an elastic horizon: the chunk's length varies
            m = self.policy.ef_config.model
            self.t_min_s, self.t_max_s = float(m.t_min), float(m.t_max)

    # -- the chunk ------------------------------------------------------------------------------

    def _action_range(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """The action bounds the policy was trained on (its unnormaliser's min/max), else
        unbounded."""
        for step in getattr(self.post, "steps", []):
            stats = getattr(step, "stats", None) or {}
            a = stats.get("action") if isinstance(stats, dict) else None
            if isinstance(a, dict) and "min" in a and "max" in a:
                lo = np.asarray(torch.as_tensor(a["min"]).cpu(), dtype=np.float32).reshape(-1)
                hi = np.asarray(torch.as_tensor(a["max"]).cpu(), dtype=np.float32).reshape(-1)
                return lo, hi
        inf = np.full(self.action_dim, np.inf, dtype=np.float32)
        return -inf, inf

    def chunk_steps(self) -> int:
        """Control steps in one chunk (measured once on a zero state)."""
        if not hasattr(self, "_steps"):
            zero = np.zeros((1, self.state_dim), dtype=np.float32)
            self._steps = int(self.chunks(zero, ["warm up"]).shape[1])
        return self._steps

    def _batch(
        self, states: npt.NDArray[np.float32], instructions: Sequence[str]
    ) -> dict[str, Any]:
        feats = self.features(states)
        missing = [k for k in self.inputs if k not in feats]
        if missing:
            raise ValueError(f"model: {self.path} takes {missing}, which the feature map lacks")
        batch: dict[str, Any] = {
            k: torch.from_numpy(np.ascontiguousarray(feats[k])) for k in self.inputs
        }
        batch["task"] = list(instructions)
        return batch

    @torch.no_grad()
    def chunks(self, states: npt.ArrayLike, instructions: Sequence[str]) -> npt.NDArray[np.float32]:
        """Robot states ``[B, S]`` and ``B`` instructions -> actions ``[B, n, D]`` (robot units)."""
        s = np.asarray(states, dtype=np.float32)
        if s.ndim != 2 or s.shape[1] != self.state_dim or not np.all(np.isfinite(s)):
            raise ValueError(f"states: expected finite [B, {self.state_dim}], got {s.shape}")
        if isinstance(instructions, str) or len(instructions) != s.shape[0]:
            raise ValueError(f"instructions: one per state ({s.shape[0]}), as a list")
        batch = self.pre(self._batch(s, instructions))
        if self.history:  # [B, n_obs, ...]: the current observation repeated
            for k in self.inputs:
                x = batch[k]
                batch[k] = x.unsqueeze(1).expand(x.shape[0], self.n_obs, *x.shape[1:])
        self.policy.reset()
        out = self.policy.predict_action_chunk(batch)
        actions = self.post(out)
        a = np.asarray(actions.detach().cpu(), dtype=np.float32)
        if a.ndim == 2:
            a = a[:, None, :]
        return a

    # -- ElasticFlow's ChunkModel (RealtimeRunner) -----------------------------------------------

    def plan(self, state: npt.ArrayLike, instruction: str) -> Plan:
        """One chunk from one state: ``n + 1`` knots over ``n / control_hz`` seconds."""
        a = self.chunks(np.asarray(state, dtype=np.float32)[None, :], [instruction])[0]
        knots = np.concatenate([a, a[-1:]], axis=0)
        return Plan(knots=knots.astype(np.float32), horizon_s=a.shape[0] / self.control_hz)

    def embed(self, instruction: str) -> str:
        return instruction

    def describe(self) -> dict[str, Any]:
        n = sum(p.numel() for p in self.policy.parameters())
        return {
            "model": str(self.path),
            "format": f"lerobot {self.config.type}",
            "objective": f"lerobot:{self.config.type}",
            "guidance_scale": getattr(self.config, "guidance_scale", None),
            "horizon_s": self.t_max_s if self.t_min_s == self.t_max_s else "auto",
            "parameters": int(n),
            "chunk_steps": self.chunk_steps(),
            "control_hz": self.control_hz,
        }

    def latency_ms(
        self, state: npt.ArrayLike, instruction: str, calls: int = 200, warmup: int = 20
    ) -> npt.NDArray[np.float64]:
        """Wall time of each of ``calls`` :meth:`plan` calls (ms), after ``warmup`` calls."""
        s = np.asarray(state, dtype=np.float32)
        for _ in range(warmup):
            self.plan(s, instruction)
        times = []
        for _ in range(calls):
            t0 = time.perf_counter()
            self.plan(s, instruction)
            times.append((time.perf_counter() - t0) * 1e3)
        return np.asarray(times)
