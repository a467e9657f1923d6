"""Image (vision) encoders: camera images to conditioning tokens.

Vision encoders are ``nn.Module`` s mapping images ``[B, C, H, W]`` (uint8 in ``[0, 255]`` or
float in ``[0, 1]``) to tokens ``[B, N, dim]``:

- :class:`SmallCNN` (``"cnn"``, the default): a small trainable GroupNorm CNN (no BatchNorm, so
  ``torch.func.jvp`` goes through it).
- :class:`SigLIPEncoder` (``"siglip:/local/dir"``): a SigLIP vision tower through ``transformers``
  from a local checkpoint directory, frozen by default.

Instruction encoders are in :mod:`elasticflow.modeling.language`.
"""

import abc
import json
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from elasticflow.modeling.local_weights import checkpoint_dir, load_hf_config

__all__ = [
    "VISION_SPECS",
    "SigLIPEncoder",
    "SmallCNN",
    "VisionEncoder",
    "make_vision_encoder",
]

VISION_SPECS = ("none", "cnn", "siglip:/local/dir")


def _images_to_unit_float(images: Tensor) -> Tensor:
    """``[B, C, H, W]`` uint8 in ``[0, 255]`` or float in ``[0, 1]`` -> float32 in ``[0, 1]``."""
    if images.dim() != 4:
        raise ValueError("images must be [B, C, H, W], got " + str(list(images.shape)))
    if images.dtype == torch.uint8:
        return images.to(torch.float32) / 255.0
    return images.to(torch.float32)


class VisionEncoder(nn.Module, abc.ABC):
    """Image encoder: ``forward(images [B, C, H, W]) -> tokens float32 [B, N, dim]``.

    Images are uint8 in ``[0, 255]`` or floating point in ``[0, 1]``, channels first.

    Attributes:
        name: spec that rebuilds an equivalent encoder through :func:`make_vision_encoder`.
        dim: token feature size.
        num_tokens: ``N``, the number of tokens per image.
    """

    name: str
    dim: int
    num_tokens: int

    @abc.abstractmethod
    def forward(self, images: Tensor) -> Tensor:
        """``[B, C, H, W]`` images -> ``[B, N, dim]`` float32 tokens."""


def _groups(channels: int, most: int = 8) -> int:
    """Largest group count ``<= most`` dividing ``channels``."""
    return max(g for g in range(1, most + 1) if channels % g == 0)


class SmallCNN(VisionEncoder):
    """Small trainable CNN: ``[B, C, H, W]`` images -> ``[B, grid * grid, dim]`` tokens.

    Four 3x3/5x5 convolutions (three with stride 2, i.e. ``/8`` resolution) with GroupNorm and SiLU,
    adaptive average pooling to a ``grid x grid`` map, a linear projection to ``dim`` and a learned
    positional embedding per grid cell. Tokens run row-major over the grid. No BatchNorm, so
    ``torch.func.jvp`` / ``vmap`` go through it. Any image size works (the pooling is adaptive);
    inputs are mapped from ``[0, 1]`` to ``[-1, 1]`` first.
    """

    def __init__(
        self, in_channels: int = 3, dim: int = 128, *, grid: int = 4, width: int = 32
    ) -> None:
        """Build the network.

        Args:
            in_channels: ``C`` of the input images.
            dim: token feature size.
            grid: side of the output grid (``grid * grid`` tokens).
            width: channels of the first convolution (then ``2 * width``, ``4 * width``).
        """
        super().__init__()
        if min(in_channels, dim, grid, width) < 1:
            raise ValueError("in_channels, dim, grid and width must be >= 1")
        w1, w2, w3 = width, 2 * width, 4 * width
        self.in_channels = in_channels
        self.dim = dim
        self.grid = grid
        self.num_tokens = grid * grid
        self.name = "cnn"
        self.backbone = nn.Sequential(
            nn.Conv2d(in_channels, w1, 5, stride=2, padding=2),
            nn.GroupNorm(_groups(w1), w1),
            nn.SiLU(),
            nn.Conv2d(w1, w2, 3, stride=2, padding=1),
            nn.GroupNorm(_groups(w2), w2),
            nn.SiLU(),
            nn.Conv2d(w2, w3, 3, stride=2, padding=1),
            nn.GroupNorm(_groups(w3), w3),
            nn.SiLU(),
            nn.Conv2d(w3, w3, 3, stride=1, padding=1),
            nn.GroupNorm(_groups(w3), w3),
            nn.SiLU(),
            nn.AdaptiveAvgPool2d(grid),
        )
        self.proj = nn.Linear(w3, dim)
        self.pos = nn.Parameter(torch.randn(1, self.num_tokens, dim) * 0.02)

    def forward(self, images: Tensor) -> Tensor:
        """``[B, C, H, W]`` uint8 or ``[0, 1]`` float images -> float32 ``[B, grid**2, dim]``."""
        x = _images_to_unit_float(images) * 2.0 - 1.0
        feat = self.backbone(x)  # [B, 4 * width, grid, grid]
        tokens = feat.flatten(2).transpose(1, 2)  # [B, grid * grid, 4 * width]
        out: Tensor = self.proj(tokens) + self.pos
        return out


def _processor_mean_std(p: Path, channels: int) -> tuple[list[float], list[float]]:
    """Per-channel mean / std from ``preprocessor_config.json`` if present, else SigLIP's 0.5."""
    mean, std = [0.5] * channels, [0.5] * channels
    cfg_file = p / "preprocessor_config.json"
    if cfg_file.is_file():
        cfg = json.loads(cfg_file.read_text())
        m, s = cfg.get("image_mean", mean), cfg.get("image_std", std)
        mean = [float(m)] * channels if isinstance(m, (int, float)) else [float(v) for v in m]
        std = [float(s)] * channels if isinstance(s, (int, float)) else [float(v) for v in s]
        if len(mean) != channels or len(std) != channels:
            raise ValueError(f"{cfg_file}: image_mean / image_std do not have {channels} entries")
    return mean, std


def _square(value: object, what: str, p: Path) -> int:
    """An int config entry, or a square ``[n, n]`` one, as ``n``."""
    if isinstance(value, int):
        return value
    if isinstance(value, (list, tuple)) and len(value) == 2 and value[0] == value[1]:
        return int(value[0])
    raise ValueError(f"{str(p)!r}: unsupported non-square {what} {value!r}")


class SigLIPEncoder(VisionEncoder):
    """SigLIP vision tower (``transformers.SiglipVisionModel``) from a local directory.

    Returns the last hidden states (post-layernorm patch tokens): ``N = (image_size // patch)**2``
    tokens of ``dim = hidden_size``. Images are resized to the model's ``image_size`` (bicubic,
    antialiased, clamped to ``[0, 1]``) and normalised with the ``image_mean`` / ``image_std`` of
    ``preprocessor_config.json`` when the directory has one, else SigLIP's 0.5 / 0.5, i.e. to
    ``[-1, 1]``. Accepts a vision-only checkpoint (``siglip_vision_model``) or a full SigLIP one
    (``siglip``, whose vision tower is taken). Runs in float32.

    With ``trainable=False`` (default) the tower is frozen: no parameter requires grad, it stays in
    eval mode whatever ``train()`` is called with, and its forward runs under ``torch.no_grad``.
    """

    mean: Tensor
    std: Tensor

    def __init__(self, path: str | Path, trainable: bool = False) -> None:
        """Load the tower (``local_files_only=True``).

        Raises:
            FileNotFoundError: ``path`` is not a directory.
            ValueError: ``path`` holds no SigLIP checkpoint.
            ImportError: ``transformers`` is not installed.
        """
        super().__init__()
        p = checkpoint_dir(path, "SigLIP")
        config = load_hf_config(p, "SigLIP")
        model_type = getattr(config, "model_type", None)
        if model_type not in ("siglip", "siglip_vision_model"):
            raise ValueError(
                f"{str(p)!r} is not a SigLIP checkpoint: its config has model_type "
                f"{model_type!r}, expected 'siglip' or 'siglip_vision_model'"
            )
        from transformers import SiglipVisionModel

        try:
            model = SiglipVisionModel.from_pretrained(str(p), local_files_only=True)
        except (OSError, ValueError) as exc:
            raise ValueError(f"could not load SigLIP weights from {str(p)!r}: {exc}") from exc
        vc = model.config
        module: nn.Module = model  # PreTrainedModel.to is typed oddly; nn.Module.to is not
        self.model = module.to(torch.float32)
        self.trainable = trainable
        self.image_size = _square(vc.image_size, "image_size", p)
        self.patch_size = _square(vc.patch_size, "patch_size", p)
        self.in_channels = int(vc.num_channels)
        self.dim = int(vc.hidden_size)
        self.num_tokens = (self.image_size // self.patch_size) ** 2
        self.name = f"siglip:{p}"
        mean, std = _processor_mean_std(p, self.in_channels)
        self.register_buffer("mean", torch.tensor(mean).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, -1, 1, 1), persistent=False)
        if not trainable:
            self.model.requires_grad_(False)
            self.model.eval()

    def train(self, mode: bool = True) -> "SigLIPEncoder":
        """Set training mode; a frozen tower stays in eval mode."""
        super().train(mode)
        if not self.trainable:
            self.model.eval()
        return self

    def preprocess(self, images: Tensor) -> Tensor:
        """Resize and normalise: ``[B, C, H, W]`` images -> float32 ``[B, C, S, S]``.

        ``S`` is the model's ``image_size``; the result is what the tower takes as pixel values.
        """
        x = _images_to_unit_float(images)
        if x.shape[1] != self.in_channels:
            raise ValueError(f"SigLIP expects {self.in_channels} channels, got {x.shape[1]}")
        size = (self.image_size, self.image_size)
        if tuple(x.shape[-2:]) != size:
            x = F.interpolate(x, size=size, mode="bicubic", align_corners=False, antialias=True)
            x = x.clamp(0.0, 1.0)
        return (x - self.mean) / self.std

    def forward(self, images: Tensor) -> Tensor:
        """``[B, C, H, W]`` images -> float32 ``[B, (image_size // patch)**2, hidden_size]``."""
        x = self.preprocess(images)
        with torch.set_grad_enabled(self.trainable and torch.is_grad_enabled()):
            out = self.model(pixel_values=x)
        tokens: Tensor = out.last_hidden_state
        return tokens.float()


def make_vision_encoder(spec: str | None, dim: int = 128) -> VisionEncoder | None:
    """Build a vision encoder from a spec string.

    Forms: ``None`` / ``"none"`` / ``""`` (no images), ``"cnn"`` (:class:`SmallCNN` with
    ``dim``-sized tokens), ``"siglip:/local/dir"`` (frozen :class:`SigLIPEncoder`; its token size is
    the model's ``hidden_size`` and ``dim`` is ignored).

    Raises:
        ValueError: unknown or malformed spec (the message lists the valid forms).
    """
    if spec is None:
        return None
    valid = ", ".join(["None", *(repr(s) for s in VISION_SPECS)])
    kind, sep, arg = spec.strip().partition(":")
    kind = kind.lower()
    if kind in ("none", "") and not sep:
        return None
    if kind == "cnn" and not sep:
        return SmallCNN(dim=dim)
    if kind == "siglip":
        if not arg.strip():
            raise ValueError(f"bad vision encoder spec {spec!r}: 'siglip:' needs a local directory")
        return SigLIPEncoder(arg.strip())
    raise ValueError(f"unknown vision encoder spec {spec!r}; valid forms: {valid}")
