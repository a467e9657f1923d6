"""What every policy network shares: the encoded conditioning and the common base class.

- :class:`Context` -- the encoded conditioning of a batch (state, image and language tokens, their
  mask, and the pooled context vector), shaped ``[B, L, H]`` / ``[B, L]`` / ``[B, H]``.
- :class:`PolicyBase` -- the base of both backbones
  (:class:`~elasticflow.modeling.dit.ElasticFlowPolicy`,
  :class:`~elasticflow.modeling.mlp.MLPPolicy`): the config, the elastic-horizon head,
  ``from_pretrained`` / ``save_pretrained`` (safetensors + JSON).
- :func:`zero_init_output` -- the zero-initialised AdaLN output layer (a fresh network outputs 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from elasticflow.config import ModelConfig

__all__ = ["Context", "PolicyBase", "zero_init_output"]


@dataclass
class Context:
    """Encoded conditioning of a batch.

    ``tokens`` ``[B, L, H]`` (state, image, language tokens projected to the model width),
    ``mask`` ``[B, L]`` bool (True = real token), ``pooled`` ``[B, H]`` (the DiT: the masked mean
    of the tokens, plus ``MLP(state)`` with ``model.state_to_cond``; the MLP backbone: its
    context vector).
    """

    tokens: torch.Tensor
    mask: torch.Tensor
    pooled: torch.Tensor

    def repeat(self, n: int) -> Context:
        """The context of each row repeated ``n`` times (``[n * B, ...]``, row-major blocks)."""
        return Context(
            self.tokens.repeat(n, 1, 1), self.mask.repeat(n, 1), self.pooled.repeat(n, 1)
        )

    @staticmethod
    def cat(a: Context, b: Context) -> Context:
        """Rows of ``a`` then rows of ``b`` (token lengths must match)."""
        return Context(
            torch.cat([a.tokens, b.tokens]),
            torch.cat([a.mask, b.mask]),
            torch.cat([a.pooled, b.pooled]),
        )


def zero_init_output(dim: int, out_features: int) -> tuple[nn.Sequential, nn.Linear]:
    """The final AdaLN ``SiLU -> Linear(dim, 2 dim)`` (shift, scale) and the output layer,
    both zero-initialised, so a fresh network outputs zeros (AdaLN-Zero)."""
    final_ada = nn.Linear(dim, 2 * dim)
    out = nn.Linear(dim, out_features)
    for m in (final_ada, out):
        nn.init.zeros_(m.weight)
        nn.init.zeros_(m.bias)
    return nn.Sequential(nn.SiLU(), final_ada), out


class PolicyBase(nn.Module):
    """What both backbones share: the config, the parameter count and the horizon head that
    reads the context vector ``Context.pooled``."""

    cfg: ModelConfig
    horizon_head: nn.Module
    #: The checkpoint record of a loaded or trained network: ``config.json``'s fields
    #: (:mod:`elasticflow.modeling.checkpoint`: config, normalisation statistics, control rate,
    #: language encoder, ...), which :meth:`save_pretrained` writes next to the weights;
    #: ``None`` for a network built from a bare :class:`ModelConfig`.
    checkpoint_info: dict[str, Any] | None = None

    @classmethod
    def from_pretrained(cls, path: str | Path, weights: str = "ema") -> PolicyBase:
        """The network of a checkpoint folder (or ``.safetensors`` file, or ``"default"``: the
        shipped policy), in eval mode.

        It is the backbone the checkpoint's config names (``model.backbone``: the DiT
        :class:`ElasticFlowPolicy` or :class:`elasticflow.modeling.mlp.MLPPolicy`), whichever class
        this is called on. ``weights``: ``"ema"`` (default) or ``"raw"`` (training checkpoints).
        Reads safetensors and JSON only; nothing is fetched or unpickled. For observation-in,
        actions-out inference use :class:`elasticflow.modeling.inference.ChunkPolicy` on the same
        path.
        """
        from elasticflow.config import config_from_dict
        from elasticflow.modeling.checkpoint import load_checkpoint, load_weights, select_weights
        from elasticflow.modeling.encoders import make_language_encoder
        from elasticflow.modeling.factory import build_policy
        from elasticflow.modeling.inference import resolve_model_path

        path = resolve_model_path(path)
        ck = load_checkpoint(path)
        cfg = config_from_dict(ck["config"])
        net = build_policy(cfg, make_language_encoder(ck["language_encoder"]))
        load_weights(net, select_weights(ck, weights), str(path))
        info = {k: v for k, v in ck.items() if k not in ("model", "ema", "optimizer", "rng")}
        info["weights"] = weights
        net.checkpoint_info = info
        return net.eval()

    def save_pretrained(self, path: str | Path) -> Path:
        """Writes this network's weights and :attr:`checkpoint_info` as a checkpoint folder
        (``model.safetensors`` + ``config.json``), or one file when ``path`` ends in
        ``.safetensors``; returns the path. A folder that holds anything but a checkpoint is not
        replaced."""
        from elasticflow.modeling.checkpoint import CheckpointError, save_checkpoint

        if self.checkpoint_info is None:
            raise CheckpointError(
                "save_pretrained: this network has no checkpoint record (normalisation "
                "statistics, control rate, ...); use the network that train() returns or that "
                "from_pretrained() loaded"
            )
        state = dict(self.state_dict())
        ck = dict(self.checkpoint_info, model=state, ema=state)
        ck["parameters"] = self.num_parameters()
        ck.pop("format", None)
        return save_checkpoint(path, ck)

    def num_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def predict_horizon(self, ctx: Context) -> torch.Tensor:
        """Elastic horizon ``T*`` ``[B]`` in seconds, within ``[t_min, t_max]``."""
        cfg = self.cfg
        frac = torch.sigmoid(self.horizon_head(ctx.pooled).squeeze(-1))  # [B]
        return cfg.t_min + (cfg.t_max - cfg.t_min) * frac
