"""Flow-time and horizon embeddings (docs/design.md sections 2 and 4).

``FF(s) = [sin(2 pi s B), cos(2 pi s B)]`` with a fixed Gaussian frequency vector ``B ~ N(0,
sigma^2)`` drawn at init and saved with the model (a buffer), the same formula and layout as the
Rust :func:`elasticflow.fourier_features` used on the control path.

``Emb(r, t) = MLP([FF(t), FF(t - r)])`` (paper eq. 3): the network sees the flow time ``t`` and
the flow-time gap ``h = t - r``. The control horizon ``T`` gets its own ``MLP(FF(T / T_max))``.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class GaussianFourierFeatures(nn.Module):
    """``[sin(2 pi s B), cos(2 pi s B)]`` of scalar inputs ``s`` ``[B]`` -> ``[B, 2M]``.

    ``B`` (``[M]``, buffer ``freqs``) is drawn once from ``N(0, sigma^2)`` with ``seed`` and saved
    in the state dict, so exported models and the Rust path use the same frequencies.
    """

    def __init__(self, num_freqs: int = 64, sigma: float = 4.0, seed: int = 0) -> None:
        super().__init__()
        if num_freqs < 1:
            raise ValueError(f"num_freqs: must be >= 1, got {num_freqs}")
        if not (sigma > 0 and math.isfinite(sigma)):
            raise ValueError(f"sigma: must be finite and > 0, got {sigma}")
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("freqs", torch.randn(num_freqs, generator=g) * sigma)
        self.freqs: torch.Tensor

    @property
    def out_dim(self) -> int:
        """Feature size ``2M``."""
        return 2 * self.freqs.numel()

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """``s`` ``[B]`` (any float dtype) -> ``[B, 2M]`` in ``s``'s dtype, sin block first.

        The phase is formed in float64 (as the Rust kernel does), so both agree to float32
        rounding; the cost is negligible at these sizes.
        """
        phase = (2 * math.pi) * s.reshape(-1, 1).double() * self.freqs.reshape(1, -1).double()
        return torch.cat([torch.sin(phase), torch.cos(phase)], dim=-1).to(s.dtype)


class FlowTimeEmbedding(nn.Module):
    """``Emb(r, t) = MLP([FF(t), FF(t - r)])`` -> ``[B, dim]`` (two separate FF tables)."""

    def __init__(self, dim: int, num_freqs: int = 64, sigma: float = 4.0, seed: int = 0) -> None:
        super().__init__()
        self.ff_t = GaussianFourierFeatures(num_freqs, sigma, seed)
        self.ff_h = GaussianFourierFeatures(num_freqs, sigma, seed + 1)
        self.mlp = nn.Sequential(
            nn.Linear(self.ff_t.out_dim + self.ff_h.out_dim, dim), nn.SiLU(), nn.Linear(dim, dim)
        )

    def forward(self, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``r``, ``t`` ``[B]`` flow times with ``0 <= r <= t <= 1`` -> ``[B, dim]``."""
        out: torch.Tensor = self.mlp(torch.cat([self.ff_t(t), self.ff_h(t - r)], dim=-1))
        return out


class HorizonEmbedding(nn.Module):
    """``MLP(FF(T / T_max))`` of the control horizon ``T`` (seconds) -> ``[B, dim]``."""

    def __init__(
        self, dim: int, t_max: float, num_freqs: int = 32, sigma: float = 1.0, seed: int = 2
    ) -> None:
        super().__init__()
        if not t_max > 0:
            raise ValueError(f"t_max: must be > 0, got {t_max}")
        self.t_max = float(t_max)
        self.ff = GaussianFourierFeatures(num_freqs, sigma, seed)
        self.mlp = nn.Sequential(nn.Linear(self.ff.out_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, horizon_s: torch.Tensor) -> torch.Tensor:
        """``horizon_s`` ``[B]`` seconds -> ``[B, dim]``."""
        out: torch.Tensor = self.mlp(self.ff(horizon_s / self.t_max))
        return out


class GuidanceEmbedding(nn.Module):
    """``MLP(FF((w - 1) / 4))`` of the classifier-free guidance scale ``w`` -> ``[B, dim]``.

    For guidance-conditioned networks (Improved MeanFlow): ``w = 1`` is no guidance; the
    features are smooth in ``w`` over the trained range (``sigma = 1``)."""

    def __init__(self, dim: int, num_freqs: int = 16, sigma: float = 1.0, seed: int = 3) -> None:
        super().__init__()
        self.ff = GaussianFourierFeatures(num_freqs, sigma, seed)
        self.mlp = nn.Sequential(nn.Linear(self.ff.out_dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        """``w`` ``[B]`` guidance scales -> ``[B, dim]``."""
        out: torch.Tensor = self.mlp(self.ff((w - 1.0) / 4.0))
        return out
