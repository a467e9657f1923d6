"""What every policy network shares: the encoded conditioning and the common base class.

- :class:`Context` -- the encoded conditioning of a batch (state, image and language tokens, their
  mask, and the pooled context vector), shaped ``[B, L, H]`` / ``[B, L]`` / ``[B, H]``.
- :class:`PolicyBase` -- the base of both backbones
  (:class:`~elasticflow.modeling.mlp.MLPPolicy`, :class:`~elasticflow.modeling.dit.DiTPolicy`):
  the config, the elastic-horizon head, the call every backbone answers (``encode_context``,
  ``forward``), ``from_pretrained`` / ``save_pretrained`` (safetensors + JSON).
- :func:`zero_init_output` -- the zero-initialised AdaLN output layer (a fresh network outputs 0).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from elasticflow.config import ModelConfig
from elasticflow.modeling import loading
from elasticflow.modeling.checkpoint import CheckpointError, save_checkpoint
from elasticflow.modeling.vision import VisionEncoder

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


class PolicyBase(nn.Module, abc.ABC):
    """What both backbones share: the config, the parameter count and the horizon head that
    reads the context vector ``Context.pooled``."""

    cfg: ModelConfig
    horizon_head: nn.Module
    #: The image encoder, owned and trained with the policy (``None``: no images).
    vision: VisionEncoder | None
    #: The checkpoint record of a loaded or trained network: ``config.json``'s fields
    #: (:mod:`elasticflow.modeling.checkpoint`: config, normalisation statistics, control rate,
    #: language encoder, ...), which :meth:`save_pretrained` writes next to the weights;
    #: ``None`` for a network built from a bare :class:`ModelConfig`.
    checkpoint_info: dict[str, Any] | None = None

    def __init_subclass__(cls, backbone: str | None = None, **kwargs: Any) -> None:
        """``class MLPPolicy(PolicyBase, backbone="mlp")`` makes the class the network of
        ``model.backbone: mlp`` (:func:`elasticflow.modeling.loading.build_policy`)."""
        super().__init_subclass__(**kwargs)
        if backbone is not None:
            cls.backbone = backbone
            loading.register_backbone(backbone, cls)

    #: The ``model.backbone`` name of this network class.
    backbone: str = ""

    @classmethod
    def from_pretrained(cls, path: str | Path, weights: str = "ema") -> PolicyBase:
        """The network of a checkpoint folder (or ``.safetensors`` file, or ``"default"``: the
        shipped policy), in eval mode.

        Called on :class:`PolicyBase` it returns whichever backbone the checkpoint's config
        names; called on a backbone class (:class:`~elasticflow.modeling.mlp.MLPPolicy`,
        :class:`~elasticflow.modeling.dit.DiTPolicy`) it refuses a checkpoint of another one.
        ``weights``: ``"ema"`` (default) or ``"raw"`` (training checkpoints). Reads safetensors
        and JSON only; nothing is fetched or unpickled
        (:func:`elasticflow.modeling.loading.load_policy`, which also returns the language
        encoder and the operating point). For observation-in, actions-out inference use
        :class:`elasticflow.modeling.inference.ChunkPolicy` on the same path.
        """
        net = loading.load_policy(path, weights).network
        if cls is not PolicyBase and not isinstance(net, cls):
            raise TypeError(
                f"{cls.__name__}.from_pretrained: {path} is a {type(net).__name__} "
                f"(model.backbone: {net.backbone}); use {type(net).__name__}.from_pretrained "
                "or PolicyBase.from_pretrained"
            )
        return net

    @abc.abstractmethod
    def encode_context(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_mask: torch.Tensor,
        images: torch.Tensor | None = None,
        drop_language: torch.Tensor | None = None,
    ) -> Context:
        """The conditioning of a batch as a :class:`Context`: ``state`` ``[B, S]``
        (normalised), ``lang_tokens`` ``[B, L, lang_dim]`` with ``lang_mask`` ``[B, L]``,
        ``images`` ``[B, V, C, H, W]`` for a policy with a vision encoder, ``drop_language``
        ``[B]`` bool: rows whose instruction is replaced by the learned null token."""

    @abc.abstractmethod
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

    def save_pretrained(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Writes this network's weights and :attr:`checkpoint_info` as a checkpoint folder
        (``model.safetensors`` + ``config.json`` + the marker file), or one file when ``path``
        ends in ``.safetensors``; returns the path. An existing checkpoint at ``path`` is
        replaced only with ``overwrite=True``; anything else there (a Hugging Face model
        folder, a file of the user's) never is
        (:func:`~elasticflow.modeling.checkpoint.save_checkpoint`)."""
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
        return save_checkpoint(path, ck, overwrite=overwrite)

    def num_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def predict_horizon(self, ctx: Context) -> torch.Tensor:
        """Elastic horizon ``T*`` ``[B]`` in seconds, within ``[t_min, t_max]``."""
        cfg = self.cfg
        frac = torch.sigmoid(self.horizon_head(ctx.pooled).squeeze(-1))  # [B]
        return cfg.t_min + (cfg.t_max - cfg.t_min) * frac
