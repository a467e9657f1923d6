"""Eager inference: a trained policy as "observation + instruction in, action chunk out".

:class:`ChunkPolicy` loads a training checkpoint (or the policy shipped in ``models/``), keeps the
normalisation statistics, the language encoder (instruction embeddings are computed once per
instruction and cached) and the sampler of the objective it was trained with, and returns chunks
in robot units:

- ``knots`` ``[B, K, D]``: the chunk's K knots at ``s_k = k T / (K - 1)``, denormalised;
- ``horizon_s`` ``[B]``: the control horizon ``T`` in seconds they span (the caller's, or the
  model's own choice from its horizon head when the model was trained on elastic labels).

The Rust :func:`elasticflow._core.resample_chunk` turns them into ``round(T * control_hz)``
control steps (docs/design.md section 4).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from elasticflow.checks import (
    MAX_LATENCY_CALLS,
    MAX_NFE,
    check_count,
    check_float,
    check_guidance_scale,
    check_instruction,
)
from elasticflow.config import Config, OperatingPoint
from elasticflow.modeling.base import Context, PolicyBase
from elasticflow.modeling.language import LanguageEncoder
from elasticflow.modeling.loading import load_policy
from elasticflow.modeling.normalization import NormStats
from elasticflow.modeling.objectives import Objective
from elasticflow.modeling.states import check_images, check_noise, check_states

__all__ = ["ChunkPolicy", "Chunks"]


@dataclass
class Chunks:
    """A batch of chunks in robot units: ``knots`` [B, K, D] float32, ``horizon_s`` [B]."""

    knots: npt.NDArray[np.float32]
    horizon_s: npt.NDArray[np.float64]


class ChunkPolicy:
    """A trained policy for inference on the CPU (or ``device``), batch of any size.

    Args:
        path: a checkpoint folder or ``.safetensors`` file (``elasticflow train`` writes
            ``runs/NAME/last``), ``"default"`` (the shipped policy) or another shipped model's
            name.
        nfe: network evaluations per chunk (default: the objective's; MeanFlow: 1).
        guidance_scale: guidance scale ``w`` (1 = no guidance; default: the checkpoint's
            operating point).
        horizon_s: fixed control horizon ``T`` in seconds; ``None``: the model's own (its
            horizon head when trained on elastic labels, else the middle of its range).
        weights: ``"ema"`` (default) or ``"raw"`` parameters of a training checkpoint.
        null_language: condition on the learned null instruction (the guidance's unconditioned
            branch) instead of the given one: what the policy does without language.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        nfe: int | None = None,
        guidance_scale: float | None = None,
        horizon_s: float | None = None,
        weights: str = "ema",
        device: str = "cpu",
        seed: int = 0,
        null_language: bool = False,
    ) -> None:
        loaded = load_policy(path, weights)
        self.null_language = bool(null_language)
        self.path = loaded.path
        self.config: Config = loaded.config
        self.meta: dict[str, Any] = loaded.info
        #: How the policy is deployed (replanning interval, blend steps, guidance scale).
        self.operating_point: OperatingPoint = loaded.operating_point
        m = self.config.model
        self.language: LanguageEncoder = loaded.language
        self.stats = NormStats.from_dict(self.meta["norm_stats"])
        self.control_hz = float(self.meta["control_hz"])
        self.device = torch.device(device)
        self.model: PolicyBase = loaded.network
        self.model.to(self.device).eval()
        self.objective = Objective(self.config.objective)
        self.nfe = check_count("nfe", nfe if nfe is not None else self.config.objective.nfe,
                               high=MAX_NFE)  # fmt: skip
        w = self.operating_point.guidance_scale if guidance_scale is None else guidance_scale
        self.guidance_scale = check_guidance_scale("guidance_scale", w)
        if horizon_s is not None:
            horizon_s = check_float("horizon", horizon_s, low=0.0, low_open=True)
        self.elastic = self.config.train.elastic_horizon
        if horizon_s is not None and not m.t_min <= horizon_s <= m.t_max:
            raise ValueError(
                f"horizon: {horizon_s} s is outside the model's range [{m.t_min}, {m.t_max}] s"
            )
        self.horizon_s = horizon_s
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        #: The camera views a pixel policy takes (``obs/<key>`` of its training files; empty
        #: for a state policy) and the render settings of its training frames (or ``None``).
        self.image_keys: tuple[str, ...] = tuple(self.config.train.image_keys)
        self.camera: dict[str, Any] | None = self.meta.get("camera")

    # ---------------------------------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        return self.config.model.action_dim

    @property
    def state_dim(self) -> int:
        return self.config.model.state_dim

    @property
    def num_knots(self) -> int:
        return self.config.model.num_knots

    @property
    def num_parameters(self) -> int:
        return self.model.num_parameters()

    def describe(self) -> dict[str, Any]:
        """Size, objective and sampling settings (for reports)."""
        return {
            "model": str(self.path),
            "objective": self.config.objective.kind,
            "nfe": self.nfe,
            "guidance_scale": self.guidance_scale,
            # the fixed T (s); "auto": the horizon head's choice per call; a model without a
            # trained head runs at its range's middle (what the sampler below uses)
            "horizon_s": self.horizon_s
            if self.horizon_s is not None
            else (
                "auto"
                if self.elastic
                else 0.5 * (self.config.model.t_min + self.config.model.t_max)
            ),
            "parameters": self.num_parameters,
            "num_knots": self.num_knots,
            "train_steps": self.meta.get("step"),
            "train_seconds": self.meta.get("train_seconds"),
            "language_encoder": self.meta.get("language_encoder"),
            **({"null_language": True} if self.null_language else {}),
            **(
                {"image_keys": list(self.image_keys), "camera": self.camera}
                if self.image_keys
                else {}
            ),
        }

    def _context(
        self, state: torch.Tensor, instructions: Sequence[str], images: torch.Tensor | None
    ) -> tuple[Context, Context | None]:
        tokens, mask = self.language.encode(list(instructions))
        tokens, mask = tokens.to(self.device), mask.to(self.device)
        drop = torch.ones(state.shape[0], dtype=torch.bool, device=self.device)
        ctx = self.model.encode_context(
            state, tokens, mask, images, drop_language=drop if self.null_language else None
        )
        null = None
        if self.guidance_scale != 1.0 and not self.config.model.guidance_input:
            null = self.model.encode_context(state, tokens, mask, images, drop_language=drop)
        return ctx, null

    def check_images(self, images: Any, batch: int) -> torch.Tensor | None:
        """Camera frames ``[B, V, H, W, C]`` uint8 (as cameras give them; views in
        :attr:`image_keys` order) -> the network's ``[B, V, C, H, W]``; ``None`` for a state
        policy. Raises ValueError naming what is wrong (missing, extra, dtype, shape, size)."""
        size = self.camera.get("size") if self.camera else None
        a = check_images(images, self.image_keys, size, batch)
        if a is None:
            return None
        return torch.from_numpy(a).permute(0, 1, 4, 2, 3).to(self.device)

    @torch.no_grad()
    def __call__(
        self,
        states: npt.ArrayLike,
        instructions: Sequence[str],
        noise: torch.Tensor | None = None,
        images: npt.ArrayLike | None = None,
    ) -> Chunks:
        """``states`` [B, S] (or one state [S]) in robot units, one instruction per row,
        optionally the sampler's ``noise`` ``z_1`` [B, K, D], and, for a pixel policy, the
        camera frames ``images`` [B, V, H, W, 3] uint8 -> :class:`Chunks`.

        Raises:
            ValueError: before the network call, states that are not finite real numbers of
                the model's size within :data:`~elasticflow.modeling.states.MAX_STATE_ABS`
                (the message names the entry and its value), noise of another shape or with
                NaN/inf, instructions that are empty or not one per state, or images missing
                or of another dtype, count or size than the policy's
                (:meth:`check_images`).
        """
        s = check_states(states, self.state_dim, batch=True, name="states")
        if isinstance(instructions, str):
            raise ValueError("instructions: a list of one instruction per state, not a str")
        if len(instructions) != s.shape[0]:
            raise ValueError(
                f"instructions: {len(instructions)} given for a batch of {s.shape[0]} states"
            )
        for text in instructions:
            check_instruction("instruction", text)
        b = s.shape[0]
        if noise is not None:
            noise = check_noise(noise, (b, self.num_knots, self.action_dim)).to(self.device)
        pixels = self.check_images(images, b)
        state = self.stats.normalize_state(torch.from_numpy(s).to(self.device))
        ctx, null = self._context(state, instructions, pixels)
        if self.horizon_s is not None:
            horizon = torch.full((b,), float(self.horizon_s), device=self.device)
        elif self.elastic:
            horizon = self.model.predict_horizon(ctx)
        else:
            m = self.config.model
            horizon = torch.full((b,), 0.5 * (m.t_min + m.t_max), device=self.device)
        shape = (b, self.num_knots, self.action_dim)
        x = self.objective.sample(
            self.model,
            horizon,
            ctx,
            null,
            nfe=self.nfe,
            guidance_scale=self.guidance_scale,
            noise=noise,
            shape=shape,
            generator=self.generator,
        )
        knots = self.stats.denormalize_actions(x.clamp(-1.0, 1.0)).cpu().numpy()
        return Chunks(knots.astype(np.float32), horizon.double().cpu().numpy())

    def measure_latency(
        self,
        state: npt.ArrayLike,
        instruction: str,
        calls: int = 200,
        warmup: int = 20,
        images: npt.ArrayLike | None = None,
    ) -> npt.NDArray[np.float64]:
        """Wall time (ms) of ``calls`` batch-1 policy calls after ``warmup``, each one
        observation in, chunk resampled to control steps out (docs/design.md section 7).
        ``1 <= calls <= 100,000``, ``0 <= warmup <= 100,000``. A pixel policy takes
        ``images`` ``[1, V, H, W, 3]`` uint8 (default: mid-grey frames of its trained size)."""
        from elasticflow._core import resample_chunk

        calls = check_count("latency_calls", calls, low=1, high=MAX_LATENCY_CALLS)
        warmup = check_count("warmup", warmup, low=0, high=MAX_LATENCY_CALLS)

        s = np.asarray(state, dtype=np.float32).reshape(1, -1)
        if images is None and self.image_keys:
            size = int(self.camera["size"]) if self.camera else 64
            images = np.full((1, len(self.image_keys), size, size, 3), 128, dtype=np.uint8)
        out = []
        for i in range(warmup + calls):
            t0 = time.perf_counter()
            c = self(s, [instruction], images=images)
            resample_chunk(c.knots[0], float(c.horizon_s[0]), self.control_hz)
            if i >= warmup:
                out.append((time.perf_counter() - t0) * 1e3)
        return np.asarray(out)
