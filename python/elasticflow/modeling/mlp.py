"""The MLP backbone: a residual MLP over the flattened action chunk, FiLM-modulated.

``out = MLPPolicy(z, r, t, horizon_s, ctx)`` is called exactly like the DiT
(:class:`elasticflow.modeling.dit.DiTPolicy`) and returns the same ``[B, K, D]`` (the
average velocity ``u``, or the clean-chunk estimate ``x_hat`` when the objective's ``prediction`` is
``"x"``). It is the backbone that measures best on state-based policies (docs/results.md); the
DiT stays for images and large models.

- The chunk ``z`` ``[B, K, D]`` is flattened to ``[B, K * D]`` and projected to the width ``H``
  (``model.hidden``).
- Conditioning vector ``c`` ``[B, H]`` = ``Emb(r, t) + MLP(FF(T / T_max)) + MLP([state,
  language])`` (+ ``MLP(FF(w))`` for guidance-conditioned models), the same time and horizon
  embeddings as the DiT. The language is the instruction's pooled sentence embedding (token 0
  of every language encoder), replaced by a learned null vector for classifier-free guidance.
- ``c`` is added to the input projection, and every residual block ``x + g * MLP(LN(x) * (1 +
  s) + b)`` takes its shift ``b``, scale ``s`` and gate ``g`` from ``c`` (AdaLN-Zero / FiLM:
  each block starts as the identity).
- The horizon head (``horizon="auto"``) reads the context vector, as in the DiT.

Everything is plain ``Linear`` / ``LayerNorm`` / ``SiLU``: forward-mode AD (``torch.func.jvp``),
TorchScript tracing, ``torch.export`` and AOTInductor all go through it unchanged.
"""

from __future__ import annotations

import torch
from torch import nn

from elasticflow.config import ModelConfig
from elasticflow.modeling.base import Context, PolicyBase, zero_init_output
from elasticflow.modeling.time_embedding import (
    FlowTimeEmbedding,
    GuidanceEmbedding,
    HorizonEmbedding,
)
from elasticflow.modeling.vision import VisionEncoder


class FiLMBlock(nn.Module):
    """``x + gate * MLP(LN(x) * (1 + scale) + shift)`` with ``(shift, scale, gate)`` from ``c``."""

    def __init__(self, dim: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        hidden = max(1, int(dim * mlp_ratio))
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.SiLU(), nn.Dropout(dropout), nn.Linear(hidden, dim)
        )
        ada = nn.Linear(dim, 3 * dim)
        nn.init.zeros_(ada.weight)
        nn.init.zeros_(ada.bias)
        self.ada = nn.Sequential(nn.SiLU(), ada)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """``x``, ``c`` ``[B, H]`` -> ``[B, H]``."""
        mods: torch.Tensor = self.ada(c)
        shift, scale, gate = mods.chunk(3, dim=-1)
        h: torch.Tensor = self.mlp(self.norm(x) * (1 + scale) + shift)
        return x + gate * h


#: Image tokens per view up to which the MLP flattens them (else it averages them).
FLAT_IMAGE_TOKENS = 16


class MLPPolicy(PolicyBase, backbone="mlp"):
    """Residual FiLM-MLP over the flattened chunk; the interface of the DiT (module docstring).

    ``lang_dim``: feature size of the language encoder's tokens. ``vision``: an image encoder
    whose tokens enter the context vector through one linear layer: flattened when there are at
    most :data:`FLAT_IMAGE_TOKENS` of them (the CNNs' grids and keypoints, MobileNet's map: a
    token's place is information), mean-pooled otherwise (SigLIP's hundreds of patch tokens);
    the views' projections are averaged. ``None``: no images.
    """

    def __init__(
        self, cfg: ModelConfig, lang_dim: int, vision: VisionEncoder | None = None
    ) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        h = cfg.hidden
        flat = cfg.num_knots * cfg.action_dim
        self.time_emb = FlowTimeEmbedding(h, cfg.fourier_freqs, cfg.fourier_sigma, cfg.seed)
        self.horizon_emb = HorizonEmbedding(h, cfg.t_max, seed=cfg.seed + 2)
        self.guidance_emb = GuidanceEmbedding(h, seed=cfg.seed + 3) if cfg.guidance_input else None
        self.lang_in = nn.Linear(lang_dim, h)
        self.null_lang = nn.Parameter(torch.randn(1, h) * 0.02)
        self.vision = vision
        self.flat_image = vision is not None and vision.num_tokens <= FLAT_IMAGE_TOKENS
        width = 0 if vision is None else vision.dim * (vision.num_tokens if self.flat_image else 1)
        self.image_in = nn.Linear(width, h) if vision is not None else None
        n_parts = 3 if vision is not None else 2
        self.ctx_mlp = nn.Sequential(
            nn.Linear(cfg.state_dim + (n_parts - 1) * h, h), nn.SiLU(), nn.Linear(h, h)
        )
        self.chunk_in = nn.Linear(flat, h)
        self.blocks = nn.ModuleList(
            FiLMBlock(h, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth)
        )
        self.final_norm = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.final_ada, self.out = zero_init_output(h, flat)
        self.horizon_head = nn.Sequential(nn.Linear(h, h), nn.SiLU(), nn.Linear(h, 1))

    def encode_context(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_mask: torch.Tensor,
        images: torch.Tensor | None = None,
        drop_language: torch.Tensor | None = None,
    ) -> Context:
        """The conditioning as one context vector (``Context.pooled`` ``[B, H]``; ``tokens``
        is that vector as a single token, so contexts concatenate like the DiT's).

        ``state`` ``[B, S]`` (normalised), ``lang_tokens`` ``[B, L, lang_dim]`` (token 0 is
        used; ``lang_mask`` ``[B, L]`` is accepted for the common interface), ``images``
        ``[B, V, C, H, W]`` when the policy has a vision encoder. ``drop_language`` ``[B]``
        bool: rows whose instruction is replaced by the learned null vector (classifier-free
        guidance).
        """
        b = state.shape[0]
        lang = self.lang_in(lang_tokens[:, 0])  # token 0: the encoder's pooled sentence embedding
        if drop_language is not None:
            null = torch.zeros_like(lang) + self.null_lang
            lang = torch.where(drop_language.bool()[:, None], null, lang)
        parts = [state, lang]
        if self.vision is not None and self.image_in is not None:
            if images is None:
                raise ValueError("images: this policy was built with a vision encoder")
            if images.dim() != 5:
                raise ValueError(f"images: expected [B, V, C, H, W], got {tuple(images.shape)}")
            tokens = self.vision(images.flatten(0, 1))  # [B * V, T, dim]
            views = images.shape[1]
            if self.flat_image:
                per_view = tokens.reshape(b, views, -1)  # [B, V, T * dim]
            else:
                per_view = tokens.mean(1).reshape(b, views, -1)  # [B, V, dim]
            parts.append(self.image_in(per_view).mean(1))
        vec: torch.Tensor = self.ctx_mlp(torch.cat(parts, dim=-1))
        mask = torch.ones(b, 1, dtype=torch.bool, device=state.device)
        return Context(vec.unsqueeze(1), mask, vec)

    def forward(
        self,
        z: torch.Tensor,
        r: torch.Tensor,
        t: torch.Tensor,
        horizon_s: torch.Tensor,
        ctx: Context,
        guidance_scale: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``z`` ``[B, K, D]``, ``r``/``t`` ``[B]`` flow times, ``horizon_s`` ``[B]`` seconds,
        ``guidance_scale`` ``[B]`` (guidance-conditioned models only) -> ``[B, K, D]``."""
        c = self.time_emb(r, t) + ctx.pooled
        if self.cfg.horizon_input:
            c = c + self.horizon_emb(horizon_s)
        if self.guidance_emb is not None:
            if guidance_scale is None:
                guidance_scale = torch.ones_like(t)
            c = c + self.guidance_emb(guidance_scale)
        x = self.chunk_in(z.flatten(1)) + c
        for block in self.blocks:
            x = block(x, c)
        shift, scale = self.final_ada(c).chunk(2, dim=-1)
        out: torch.Tensor = self.out(self.final_norm(x) * (1 + scale) + shift)
        return out.reshape(z.shape)
