"""The ElasticFlow policy network: a DiT over the ``K`` action-knot tokens of a chunk.

``u = DiTPolicy(z, r, t, horizon, context)`` predicts, for a noisy chunk ``z`` ``[B, K, D]``
at flow times ``r <= t``, the MeanFlow average velocity ``u(z, r, t)`` (or, for the baselines, the
instantaneous velocity / the noise, with ``r = t``), shaped like the chunk.

- Knot tokens: ``Linear(D -> H)`` plus a learned position embedding per knot.
- Conditioning vector ``c = Emb(r, t) + MLP(FF(T / T_max)) + MLP(pooled context)`` (+
  ``MLP(state)`` with ``model.state_to_cond``, + ``MLP(FF(w))`` with ``model.guidance_input``)
  drives AdaLN-Zero modulation (shift, scale, gate) of every sub-layer; ``Emb(r, t) =
  MLP([FF(t), FF(t - r)])``.
- Each block: self-attention over knots, cross-attention to the context tokens, MLP.
- Context tokens (:class:`Context`): one state/proprio token, optional image tokens, language
  tokens. Classifier-free guidance swaps the language tokens for a learned null token.
- Attention is plain matmul + softmax with QK-norm (forward-mode AD safe: no fused SDPA
  kernels inside ``torch.func.jvp``); LayerNorm only (no BatchNorm, which breaks functorch).
- A small horizon head predicts the elastic horizon ``T*`` from the context (``horizon="auto"``).
"""

from __future__ import annotations

import math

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


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class Attention(nn.Module):
    """Multi-head attention by explicit matmuls (JVP-safe), with QK LayerNorm."""

    def __init__(self, dim: int, heads: int, kv_dim: int | None = None, qk_norm: bool = True):
        super().__init__()
        if dim % heads:
            raise ValueError(f"hidden size {dim} is not divisible by heads={heads}")
        self.heads, self.head_dim = heads, dim // heads
        kv_dim = dim if kv_dim is None else kv_dim
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(kv_dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.q_norm: nn.Module = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm: nn.Module = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()

    def forward(
        self, x: torch.Tensor, kv: torch.Tensor, kv_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """``x`` ``[B, N, H]`` attends to ``kv`` ``[B, L, Hkv]`` (``kv_mask`` ``[B, L]``)."""
        b, n, _ = x.shape
        length = kv.shape[1]
        q = self.q(x).reshape(b, n, self.heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(kv).reshape(b, length, 2, self.heads, self.head_dim).unbind(2)
        k, v = k.transpose(1, 2), v.transpose(1, 2)
        q, k = self.q_norm(q), self.k_norm(k)
        att = (q @ k.transpose(-2, -1)) / math.sqrt(self.head_dim)
        if kv_mask is not None:
            att = att.masked_fill(~kv_mask[:, None, None, :], torch.finfo(att.dtype).min)
        out = att.softmax(dim=-1) @ v
        proj: torch.Tensor = self.proj(out.transpose(1, 2).reshape(b, n, -1))
        return proj


class DiTBlock(nn.Module):
    """Self-attention, cross-attention and MLP, each with AdaLN-Zero modulation from ``c``."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, qk_norm: bool, dropout: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.self_attn = Attention(dim, heads, qk_norm=qk_norm)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.cross_attn = Attention(dim, heads, qk_norm=qk_norm)
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Dropout(dropout),
            nn.Linear(hidden, dim),
        )  # fmt: skip
        ada = nn.Linear(dim, 9 * dim)
        nn.init.zeros_(ada.weight)  # AdaLN-Zero: every block starts as the identity
        nn.init.zeros_(ada.bias)
        self.ada = nn.Sequential(nn.SiLU(), ada)

    def forward(self, x: torch.Tensor, c: torch.Tensor, ctx: Context) -> torch.Tensor:
        """``x`` ``[B, K, H]``, ``c`` ``[B, H]`` -> ``[B, K, H]``."""
        mods: torch.Tensor = self.ada(c)
        s1, sc1, g1, s2, sc2, g2, s3, sc3, g3 = mods.chunk(9, dim=-1)
        h = _modulate(self.norm1(x), s1, sc1)
        sa: torch.Tensor = self.self_attn(h, h)
        x = x + g1.unsqueeze(1) * sa
        h = _modulate(self.norm2(x), s2, sc2)
        ca: torch.Tensor = self.cross_attn(h, ctx.tokens, ctx.mask)
        x = x + g2.unsqueeze(1) * ca
        h = _modulate(self.norm3(x), s3, sc3)
        mlp: torch.Tensor = self.mlp(h)
        return x + g3.unsqueeze(1) * mlp


class DiTPolicy(PolicyBase, backbone="dit"):
    """DiT predicting the (average) velocity of an action chunk; see the module docstring.

    ``lang_dim``: feature size of the language encoder's tokens. ``vision``: the image encoder
    (a module mapping images ``[N, C, H, W]`` to tokens ``[N, T, vision.dim]``), owned and
    trained with the policy; ``None``: no images.
    """

    def __init__(
        self, cfg: ModelConfig, lang_dim: int, vision: VisionEncoder | None = None
    ) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        h = cfg.hidden
        self.knot_in = nn.Linear(cfg.action_dim, h)
        self.knot_pos = nn.Parameter(torch.randn(1, cfg.num_knots, h) * 0.02)
        self.time_emb = FlowTimeEmbedding(h, cfg.fourier_freqs, cfg.fourier_sigma, cfg.seed)
        self.horizon_emb = HorizonEmbedding(h, cfg.t_max, seed=cfg.seed + 2)
        self.guidance_emb = GuidanceEmbedding(h, seed=cfg.seed + 3) if cfg.guidance_input else None
        self.ctx_emb = nn.Sequential(nn.Linear(h, h), nn.SiLU(), nn.Linear(h, h))
        self.state_in = nn.Sequential(nn.Linear(cfg.state_dim, h), nn.SiLU(), nn.Linear(h, h))
        self.state_cond = (
            nn.Sequential(nn.Linear(cfg.state_dim, h), nn.SiLU(), nn.Linear(h, h))
            if cfg.state_to_cond
            else None
        )
        self.lang_in = nn.Linear(lang_dim, h)
        self.vision = vision
        self.image_in = nn.Linear(vision.dim, h) if vision is not None else None
        self.null_lang = nn.Parameter(torch.randn(1, 1, h) * 0.02)
        self.type_emb = nn.Parameter(torch.randn(3, h) * 0.02)  # state / image / language
        self.blocks = nn.ModuleList(
            DiTBlock(h, cfg.heads, cfg.mlp_ratio, cfg.qk_norm, cfg.dropout)
            for _ in range(cfg.depth)
        )
        self.final_norm = nn.LayerNorm(h, elementwise_affine=False, eps=1e-6)
        self.final_ada, self.out = zero_init_output(h, cfg.action_dim)
        self.horizon_head = nn.Sequential(nn.Linear(h, h), nn.SiLU(), nn.Linear(h, 1))

    def encode_context(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_mask: torch.Tensor,
        images: torch.Tensor | None = None,
        drop_language: torch.Tensor | None = None,
    ) -> Context:
        """Encodes the conditioning into context tokens.

        ``state`` ``[B, S]`` (normalised), ``lang_tokens`` ``[B, L, lang_dim]`` with ``lang_mask``
        ``[B, L]``, ``images`` ``[B, V, C, H, W]`` (V camera views, uint8 or float) when the
        policy has a vision encoder. ``drop_language`` ``[B]`` bool: rows whose instruction is
        replaced by the learned null token (classifier-free guidance).
        """
        b = state.shape[0]
        parts = [self.state_in(state).unsqueeze(1) + self.type_emb[0]]
        masks = [torch.ones(b, 1, dtype=torch.bool, device=state.device)]
        if self.vision is not None and self.image_in is not None:
            if images is None:
                raise ValueError("images: this policy was built with a vision encoder")
            if images.dim() != 5:
                raise ValueError(f"images: expected [B, V, C, H, W], got {tuple(images.shape)}")
            views = images.shape[1]
            tokens = self.vision(images.flatten(0, 1))  # [B * V, T, dim]
            image_tokens = tokens.reshape(b, views * tokens.shape[1], tokens.shape[2])
            parts.append(self.image_in(image_tokens) + self.type_emb[1])
            masks.append(torch.ones(image_tokens.shape[:2], dtype=torch.bool, device=state.device))
        lang = self.lang_in(lang_tokens) + self.type_emb[2]
        mask = lang_mask.bool()
        if drop_language is not None:
            null = torch.zeros_like(lang) + self.null_lang
            first = torch.zeros_like(mask)
            first[:, 0] = True
            drop = drop_language.bool()
            lang = torch.where(drop[:, None, None], null, lang)
            mask = torch.where(drop[:, None], first, mask)
        parts.append(lang)
        masks.append(mask)
        tokens = torch.cat(parts, dim=1)
        full_mask = torch.cat(masks, dim=1)
        weights = full_mask.to(tokens.dtype).unsqueeze(-1)
        pooled = (tokens * weights).sum(1) / weights.sum(1).clamp(min=1.0)
        if self.state_cond is not None:  # the state straight into c (and the horizon head)
            pooled = pooled + self.state_cond(state)
        return Context(tokens, full_mask, pooled)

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
        ``guidance_scale`` ``[B]`` (guidance-conditioned models only; default 1) -> ``[B, K, D]``
        (average velocity or clean-chunk estimate for MeanFlow; velocity / noise for the
        baselines)."""
        x = self.knot_in(z) + self.knot_pos
        c = self.time_emb(r, t) + self.ctx_emb(ctx.pooled)
        if self.cfg.horizon_input:
            c = c + self.horizon_emb(horizon_s)
        if self.guidance_emb is not None:
            if guidance_scale is None:
                guidance_scale = torch.ones_like(t)
            c = c + self.guidance_emb(guidance_scale)
        for block in self.blocks:
            x = block(x, c, ctx)
        shift, scale = self.final_ada(c).chunk(2, dim=-1)
        u: torch.Tensor = self.out(_modulate(self.final_norm(x), shift, scale))
        return u
