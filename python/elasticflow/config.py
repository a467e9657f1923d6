"""Typed configuration: model, objective and training settings, loaded from YAML.

Every field has a default; a YAML file sets any subset (``model:``, ``objective:``, ``train:``
sections), and ``key=value`` overrides (``model.hidden=256``, ``train.steps=1000``) are applied
on top, with values parsed as YAML scalars and checked against the field's type.
Built-in configs live in ``elasticflow/configs/*.yaml`` and can be named without a path.
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, NamedTuple

from elasticflow.checks import (
    MAX_CONTROL_HZ,
    MAX_DIFFUSION_STEPS,
    MAX_GUIDANCE_SCALE,
    MAX_HORIZON_S,
    MAX_NFE,
    MAX_PARAMETERS,
    check_guidance_scale,
    check_language_encoder,
)

CONFIG_DIR = Path(__file__).parent / "configs"

ObjectiveKind = Literal["meanflow", "imf", "cfm", "diffusion", "regression"]
Backbone = Literal["dit", "mlp"]
Prediction = Literal["u", "x"]


@dataclass
class ModelConfig:
    """The policy network. Sizes from tiny (< 1M parameters, CPU) to the paper's ~150M.

    The defaults are the shipped policy's recipe (``configs/metaworld.yaml``: the FiLM-MLP,
    2M parameters); the DiT configs (``metaworld-dit``, ``paper``, ``tiny``) name every field
    they change, ``backbone: dit`` included.

    ``backbone``: ``"dit"`` (a transformer over the K knot tokens with cross-attention to the
    context tokens; for images and large models) or ``"mlp"`` (a residual FiLM-MLP over the
    flattened chunk, :mod:`elasticflow.modeling.mlp`; the best-measured state policy). Both use
    ``hidden`` (width), ``depth`` (blocks), ``mlp_ratio`` and ``dropout``; ``heads`` and
    ``qk_norm`` are the DiT's only.
    """

    backbone: Backbone = "mlp"
    action_dim: int = 4
    state_dim: int = 39
    num_knots: int = 16  # K knots per chunk
    hidden: int = 256
    depth: int = 3
    heads: int = 4
    mlp_ratio: float = 2.0
    dropout: float = 0.0
    qk_norm: bool = True
    fourier_freqs: int = 32  # M frequencies per Fourier table (features 2M)
    fourier_sigma: float = 1.0  # B ~ N(0, sigma^2)
    t_min: float = 0.2  # control horizon range, seconds
    t_max: float = 1.0
    horizon_input: bool = True  # ablation: False drops the FF(T / T_max) input
    # DiT only: the state also enters the AdaLN conditioning vector directly (c += MLP(state)),
    # besides being one context token (False: only the token, the design before issue 10).
    state_to_cond: bool = False
    # The guidance scale w as a network input (MLP(FF(w)) added to c): set for objective
    # kind "imf", whose one unguided call gives guided actions at any w chosen at inference.
    guidance_input: bool = False
    language_encoder: str = "minilm"  # "minilm" | "hash[:DIM]" | "t5:/local/dir"
    # None | "cnn" | "keypoints" | "siglip:/local/dir" | "mobilenet:/file.safetensors"
    vision_encoder: str | None = None
    image_dim: int = 128  # token size of the small CNNs
    seed: int = 0  # Fourier frequencies

    def validate(self) -> None:
        """Raises ValueError naming the first invalid field."""
        for name in ("action_dim", "state_dim", "hidden", "depth", "heads", "fourier_freqs"):
            if getattr(self, name) < 1:
                raise ValueError(f"model.{name}: must be >= 1, got {getattr(self, name)}")
        if self.num_knots < 2:
            raise ValueError(f"model.num_knots: must be >= 2, got {self.num_knots}")
        if self.hidden % self.heads:
            raise ValueError(
                f"model.hidden: {self.hidden} must be divisible by model.heads={self.heads}"
            )
        for name in ("t_min", "t_max"):
            check_range(f"model.{name}", getattr(self, name), RANGES["model"][name])
        if not 0 < self.t_min <= self.t_max:
            raise ValueError(
                f"model.t_min/t_max: need 0 < t_min <= t_max, got {self.t_min}, {self.t_max}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"model.dropout: must be in [0, 1), got {self.dropout}")
        if not self.mlp_ratio > 0:
            raise ValueError(f"model.mlp_ratio: must be > 0, got {self.mlp_ratio}")
        # Sizes far above any model of this library (the paper's is hidden 1024, depth 24):
        # a typo such as hidden=100000 is an error, not an attempt to allocate 100 GB.
        limits = {
            "action_dim": 4096, "state_dim": 1 << 20, "num_knots": 4096, "hidden": 16384,
            "depth": 512, "heads": 512, "fourier_freqs": 4096, "image_dim": 16384,
        }  # fmt: skip
        for name, high in limits.items():
            if getattr(self, name) > high:
                raise ValueError(f"model.{name}: must be <= {high}, got {getattr(self, name)}")
        if self.mlp_ratio > 64:
            raise ValueError(f"model.mlp_ratio: must be <= 64, got {self.mlp_ratio}")
        if self.vision_encoder is not None:
            kind, sep, arg = self.vision_encoder.strip().partition(":")
            kind = kind.lower()
            if not (
                (kind in ("", "none", "cnn", "keypoints") and not sep)
                or (kind in ("siglip", "mobilenet") and arg.strip())
            ):
                raise ValueError(
                    f"model.vision_encoder: unknown encoder {self.vision_encoder!r}; valid forms: "
                    "null, 'none', 'cnn', 'keypoints', 'siglip:/local/dir', "
                    "'mobilenet:/file.safetensors'"
                )
        check_ranges("model", self)
        check_language_encoder("model.language_encoder", self.language_encoder)
        n = self.parameter_estimate()
        if n > MAX_PARAMETERS:
            raise ValueError(
                f"model.hidden/depth/mlp_ratio: hidden={self.hidden}, depth={self.depth}, "
                f"mlp_ratio={self.mlp_ratio} build at least {n:,} parameters; the limit is "
                f"{MAX_PARAMETERS:,}"
            )

    def parameter_estimate(self, lang_dim: int | None = None) -> int:
        """A lower bound of the network's parameter count, from the sizes alone (nothing is
        built): every block's MLP and AdaLN weights, and the input projections of the state,
        the language tokens (``lang_dim``; None: the size the encoder spec implies, 0 for T5)
        and the chunk. The exact count is the built network's
        (:func:`elasticflow.modeling.loading.expected_weights`)."""
        h = self.hidden
        if lang_dim is None:
            lang_dim = language_spec_dim(self.language_encoder) or 0
        ada = 3 if self.backbone == "mlp" else 9
        per_block = 2 * h * int(h * self.mlp_ratio) + ada * h * h
        chunk = self.num_knots * self.action_dim if self.backbone == "mlp" else self.action_dim
        return self.depth * per_block + (lang_dim + self.state_dim + chunk) * h


@dataclass
class ObjectiveConfig:
    """Training objective and sampler (the same network serves every kind)."""

    kind: ObjectiveKind = "meanflow"
    # Output parameterisation (meanflow, imf, cfm; docs/design.md section 2): "u" the network is the
    # (average) velocity; "x" it is a clean-chunk estimate x_hat and u = (z - x_hat) / t, with t
    # clamped to >= x_t_floor, and the loss is measured in data units (the u-error times t^2).
    # "auto" (the default) is the kind's own: "x" for meanflow, imf and cfm, "u" for regression
    # and diffusion (which predicts epsilon and ignores it); resolved on construction, so a
    # config, checkpoint or export always holds "u" or "x".
    prediction: Prediction | Literal["auto"] = "auto"
    x_t_floor: float = 0.05
    # Flow times (docs/design.md section 2): t from time_dist ("logit_normal" with the mean / std
    # below, or "uniform" on [0, 1]); r from gap_dist ("pair": the smaller of two draws of
    # time_dist; "uniform": t - r uniform on [0, t]); a fraction r_neq_t_fraction keeps r != t,
    # the rest r = t; endpoint_fraction of the rows are then set to the one-step endpoint
    # (r, t) = (0, 1).
    time_dist: Literal["logit_normal", "uniform"] = "logit_normal"
    gap_dist: Literal["pair", "uniform"] = "pair"
    r_neq_t_fraction: float = 0.25  # fraction of samples with r != t
    endpoint_fraction: float = 0.0
    logit_normal_mean: float = -0.4
    logit_normal_std: float = 1.0
    adaptive_p: float = 0.0  # loss weight 1 / (err + eps)^p; 0 = plain MSE
    adaptive_eps: float = 1e-3
    # Classifier-free guidance (docs/design.md section 3)
    p_drop: float = 0.1  # instruction dropout in training
    guidance_scale: float = 1.0  # inference guidance w (1 = no guidance)
    guidance: Literal["inference", "folded"] = "inference"
    folded_w: float = 2.0  # training-time guidance omega (MeanFlow paper)
    folded_kappa: float = 0.0  # and kappa
    # Improved MeanFlow (kind "imf"): the guidance scale w of each training row is drawn
    # uniformly from [1, imf_w_max] (null-instruction rows: w = 1) and fed to the network.
    imf_w_max: float = 4.0
    # Diffusion baseline (epsilon prediction)
    diffusion_steps: int = 100  # training timesteps of the discrete schedule
    # Sampling
    nfe: int = 1  # network evaluations per chunk (1 for MeanFlow; k for the baselines)

    def __post_init__(self) -> None:
        if self.prediction == "auto":
            self.prediction = "u" if self.kind in ("regression", "diffusion") else "x"

    def validate(self) -> None:
        """Raises ValueError naming the first invalid field."""
        if not 0.0 <= self.r_neq_t_fraction <= 1.0:
            raise ValueError(
                f"objective.r_neq_t_fraction: must be in [0, 1], got {self.r_neq_t_fraction}"
            )
        if not 0.0 <= self.p_drop < 1.0:
            raise ValueError(f"objective.p_drop: must be in [0, 1), got {self.p_drop}")
        if self.nfe < 1:
            raise ValueError(f"objective.nfe: must be >= 1, got {self.nfe}")
        check_guidance_scale("objective.guidance_scale", self.guidance_scale)
        if self.diffusion_steps < 2:
            raise ValueError(f"objective.diffusion_steps: must be >= 2, got {self.diffusion_steps}")
        if self.logit_normal_std <= 0:
            raise ValueError(
                f"objective.logit_normal_std: must be > 0, got {self.logit_normal_std}"
            )
        if not 0.0 <= self.endpoint_fraction <= 1.0:
            raise ValueError(
                f"objective.endpoint_fraction: must be in [0, 1], got {self.endpoint_fraction}"
            )
        if not 0.0 < self.x_t_floor < 1.0:
            raise ValueError(f"objective.x_t_floor: must be in (0, 1), got {self.x_t_floor}")
        if not self.imf_w_max >= 1.0:
            raise ValueError(f"objective.imf_w_max: must be >= 1, got {self.imf_w_max}")
        if self.prediction == "x" and self.kind in ("diffusion", "regression"):
            raise ValueError(
                f"objective.prediction: 'x' applies to meanflow, imf and cfm, not {self.kind!r}"
            )
        check_ranges("objective", self)


@dataclass(frozen=True)
class Camera:
    """How a simulated camera renders a pixel policy's frames (docs/design.md section 8: the
    fast settings by default); recorded in demonstration files, checkpoints and exports, so
    evaluation and the runtime render what the policy saw
    (:class:`elasticflow.benchmark.metaworld.MetaWorldTask` applies them).

    Attributes:
        name: a camera of the Meta-World scene (``corner3`` looks down the table at the arm).
        size: image side (pixels, square).
        fovy_deg: vertical field of view (degrees); 35 (the scene's own is 45) fills the frame
            with the table, so the objects cover more pixels. ``None``: the scene's own.
        goal_marker_m: radius (m) at which the task's goal site is drawn. Meta-World draws it
            as a 5-20 mm dot, one pixel or none at 64 px; a goal a camera cannot see is one a
            pixel policy cannot reach. 0: the scene's own size.
        scene_effects: keep the scene's shadows, reflections and skybox (about 10x slower
            under Mesa's software EGL: 130-240 ms a frame instead of 12-30 ms).
        more_views: further cameras of the same scene rendered with the same settings, after
            ``name`` (a LIBERO policy sees ``agentview`` and the wrist's
            ``robot0_eye_in_hand``); the policy's views are :attr:`views`, in this order.
    """

    name: str = "corner3"
    size: int = 64
    fovy_deg: float | None = 35.0
    goal_marker_m: float = 0.025
    scene_effects: bool = False
    more_views: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not 8 <= self.size <= 1024:
            raise ValueError(f"camera size: must be in [8, 1024] pixels, got {self.size}")
        if self.fovy_deg is not None and not 1.0 <= self.fovy_deg <= 170.0:
            raise ValueError(f"camera fovy_deg: must be in [1, 170], got {self.fovy_deg}")
        if not 0.0 <= self.goal_marker_m <= 0.2:
            raise ValueError(f"camera goal_marker_m: must be in [0, 0.2], got {self.goal_marker_m}")
        views = self.views
        if not all(isinstance(v, str) and v.strip() for v in views) or len(set(views)) != len(
            views
        ):
            raise ValueError(f"camera views: must be distinct non-empty names, got {list(views)}")

    @property
    def views(self) -> tuple[str, ...]:
        """Every camera the policy sees, in order (``name`` first)."""
        return (self.name, *self.more_views)

    @property
    def image_key(self) -> str:
        """The observation key its frames are stored under (robomimic's ``<camera>_image``)."""
        return f"{self.name}_image"

    def describe(self) -> dict[str, Any]:
        """The settings as JSON (recorded in demonstration files and model cards;
        ``more_views`` only when there are some, so a one-camera record reads as before)."""
        d: dict[str, Any] = {
            "name": self.name,
            "size": self.size,
            "fovy_deg": self.fovy_deg,
            "goal_marker_m": self.goal_marker_m,
            "scene_effects": self.scene_effects,
        }
        if self.more_views:
            d["more_views"] = list(self.more_views)
        return d

    @classmethod
    def from_dict(cls, d: Any, what: str) -> Camera:
        """The settings :meth:`describe` wrote, every field checked (``what`` names the file)."""
        keys = set(cls().describe())
        if not isinstance(d, dict) or set(d) - {"more_views"} != keys:
            raise ValueError(
                f"{what}: camera settings must have the keys {sorted(keys)} (and optionally "
                "more_views)"
            )
        more = d.get("more_views", [])
        if not isinstance(more, list) or not all(isinstance(v, str) for v in more):
            raise ValueError(f"{what}: camera more_views must be a list of names, got {more!r}")
        if not isinstance(d["name"], str) or not isinstance(d["scene_effects"], bool):
            raise ValueError(f"{what}: camera name must be a string and scene_effects a bool")
        num = (int, float)
        if isinstance(d["size"], bool) or not isinstance(d["size"], int):
            raise ValueError(f"{what}: camera size must be an integer, got {d['size']!r}")
        fovy = d["fovy_deg"]
        if (fovy is not None and not isinstance(fovy, num)) or not isinstance(
            d["goal_marker_m"], num
        ):
            raise ValueError(f"{what}: camera fovy_deg / goal_marker_m must be numbers")
        try:
            return cls(
                d["name"],
                d["size"],
                None if fovy is None else float(fovy),
                float(d["goal_marker_m"]),
                d["scene_effects"],
                tuple(more),
            )
        except ValueError as e:
            raise ValueError(f"{what}: {e}") from e


@dataclass
class TrainConfig:
    """Data, optimisation, checkpoints and logs."""

    data: list[str] = field(default_factory=list)  # HDF5 files (robomimic / LIBERO layout)
    state_keys: list[str] | None = None  # None: every low-dim obs key
    image_keys: list[str] = field(default_factory=list)
    filter_key: str | None = None
    horizon: str = "label"  # "label" (elastic labels) | "uniform" | a number of seconds
    # with horizon "uniform": also train the horizon head on each step's elastic label, so the
    # chunks are learnt at every T of the range and the policy still chooses its own T
    head_labels: bool = False
    label_tol: float = 0.02
    out_dir: str = "runs/default"
    steps: int = 24000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    horizon_loss_weight: float = 0.1
    seed: int = 0
    log_every: int = 100
    ckpt_every: int = 2000
    num_workers: int = 0
    device: str = "auto"  # "auto" | "cpu" | "cuda"
    threads: int = 0  # torch CPU threads (0: every core, os.cpu_count())
    # torch.compile the network for the loss (JVP included); 1.2-1.5x more steps/s for the MLP
    # on 2 CPU cores (benches/bench_train_step.py), after about a minute of compiling
    compile: bool = False

    def validate(self) -> None:
        """Raises ValueError naming the first invalid field (every count, rate and interval)."""
        for name in ("steps", "batch_size", "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("warmup_steps", "num_workers", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name}: must be >= 0, got {getattr(self, name)}")
        if self.steps > 100_000_000:
            raise ValueError(f"train.steps: must be <= 100,000,000, got {self.steps}")
        if self.batch_size > 1 << 20:
            raise ValueError(f"train.batch_size: must be <= {1 << 20}, got {self.batch_size}")
        if self.horizon not in ("label", "uniform"):
            try:
                h = float(self.horizon)
            except ValueError:
                raise ValueError(
                    f"train.horizon: expected 'label', 'uniform' or seconds, got {self.horizon!r}"
                ) from None
            if not (math.isfinite(h) and h > 0):
                raise ValueError(f"train.horizon: must be > 0 seconds, got {self.horizon!r}")
        if self.head_labels and self.horizon != "uniform":
            raise ValueError(
                "train.head_labels: applies to train.horizon 'uniform' (label mode trains the "
                f"head already; a fixed T gives it nothing to choose), got {self.horizon!r}"
            )
        if not 0 < self.lr <= 10:
            raise ValueError(f"train.lr: must be in (0, 10], got {self.lr}")
        for name in ("weight_decay", "grad_clip", "horizon_loss_weight", "label_tol"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name}: must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"train.ema_decay: must be in [0, 1), got {self.ema_decay}")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(f"train.device: must be auto, cpu or cuda[:N], got {self.device!r}")
        if not self.out_dir.strip():
            raise ValueError("train.out_dir: empty path")
        check_ranges("train", self)

    @property
    def elastic_horizon(self) -> bool:
        """Whether the policy chooses its horizon ``T`` with its head at run time: trained on the
        elastic labels (``horizon: label``, or ``uniform`` with ``head_labels``)."""
        return self.horizon == "label" or self.head_labels


@dataclass
class Config:
    """A whole run: ``model``, ``objective``, ``train``."""

    model: ModelConfig = field(default_factory=ModelConfig)
    objective: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> None:
        """Validates every section and how they fit together."""
        self.model.validate()
        self.objective.validate()
        self.train.validate()
        if self.train.horizon not in ("label", "uniform"):
            h = float(self.train.horizon)
            if not self.model.t_min <= h <= self.model.t_max:
                raise ValueError(
                    f"train.horizon: {h} s is outside [model.t_min, model.t_max] = "
                    f"[{self.model.t_min}, {self.model.t_max}]"
                )
        imf = self.objective.kind == "imf"
        if imf != self.model.guidance_input:
            raise ValueError(
                "model.guidance_input: must be true exactly when objective.kind is 'imf' (the "
                f"guidance scale is a network input there); got {self.model.guidance_input} "
                f"with kind {self.objective.kind!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (YAML / JSON-able)."""
        return asdict(self)


@dataclass
class OperatingPoint:
    """How a trained policy is deployed, and was measured: what ``elasticflow eval``,
    ``elasticflow run`` and :class:`elasticflow.RealtimeRunner` use unless a flag overrides it.

    Stored in the checkpoint's ``config.json`` (``operating_point``) and in an export's
    metadata. ``replan_every``: control steps between policy calls (1: a new plan at every
    step); ``blend_steps``: control steps over which a new chunk cross-fades into the current
    one; ``guidance_scale``: the guidance scale ``w`` (1 = no guidance).
    """

    replan_every: int = 1
    blend_steps: int = 4
    guidance_scale: float = 1.0

    def validate(self) -> None:
        """Raises ValueError naming the first invalid field."""
        if not 1 <= self.replan_every <= 10_000:
            raise ValueError(
                f"operating_point.replan_every: must be in [1, 10000], got {self.replan_every}"
            )
        if not 0 <= self.blend_steps <= 10_000:
            raise ValueError(
                f"operating_point.blend_steps: must be in [0, 10000], got {self.blend_steps}"
            )
        check_guidance_scale("operating_point.guidance_scale", self.guidance_scale)

    @staticmethod
    def from_dict(d: Any) -> OperatingPoint:
        """Builds and validates one from a JSON object (every key required, none unknown)."""
        if not isinstance(d, dict):
            raise ValueError(f"operating_point: must be an object, got {type(d).__name__}")
        missing = sorted({f.name for f in fields(OperatingPoint)} - set(d))
        if missing:
            raise ValueError(f"operating_point: lacks {missing}")
        op: OperatingPoint = _section(OperatingPoint, d, "operating_point")
        op.validate()
        return op

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-able)."""
        return asdict(self)


class Range(NamedTuple):
    """The allowed values of a number: ``[low, high]``, an end excluded when ``*_open``."""

    low: float
    high: float
    low_open: bool = False
    high_open: bool = False

    def contains(self, x: float) -> bool:
        """Whether ``x`` (finite) lies in the range."""
        above = x > self.low if self.low_open else x >= self.low
        below = x < self.high if self.high_open else x <= self.high
        return above and below

    def __str__(self) -> str:
        lo, hi = ("(" if self.low_open else "["), (")" if self.high_open else "]")
        return f"{lo}{self.low:g}, {self.high:g}{hi}"


_SEED = Range(0, 2**63 - 1)
_STEPS = Range(0, 100_000_000)
#: The allowed range of every number of the config, ``RANGES[section][field]``: written once,
#: and used by ``train`` (:meth:`Config.validate`), by every checkpoint load (``config.json``,
#: :mod:`elasticflow.modeling.checkpoint`) and by the exported metadata's check
#: (:mod:`elasticflow.deploy.exported`), so the three accept the same values. The validate
#: methods add the rules between fields (``t_min <= t_max``, ``hidden % heads``, ...).
RANGES: dict[str, dict[str, Range]] = {
    "model": {
        "action_dim": Range(1, 4096), "state_dim": Range(1, 1 << 20),
        "num_knots": Range(2, 4096), "hidden": Range(1, 16384), "depth": Range(1, 512),
        "heads": Range(1, 512), "mlp_ratio": Range(0, 64, low_open=True),
        "dropout": Range(0, 1, high_open=True), "fourier_freqs": Range(1, 4096),
        "fourier_sigma": Range(0, 1000, low_open=True),
        "t_min": Range(0, MAX_HORIZON_S, low_open=True),
        "t_max": Range(0, MAX_HORIZON_S, low_open=True), "image_dim": Range(1, 16384),
        "seed": _SEED,
    },
    "objective": {
        "x_t_floor": Range(0, 1, True, True), "r_neq_t_fraction": Range(0, 1),
        "endpoint_fraction": Range(0, 1), "logit_normal_mean": Range(-10, 10),
        "logit_normal_std": Range(0, 10, low_open=True), "adaptive_p": Range(0, 10),
        "adaptive_eps": Range(0, 1, low_open=True), "p_drop": Range(0, 1, high_open=True),
        "guidance_scale": Range(0, MAX_GUIDANCE_SCALE, low_open=True),
        "folded_w": Range(0, MAX_GUIDANCE_SCALE), "folded_kappa": Range(0, 1),
        "imf_w_max": Range(1, MAX_GUIDANCE_SCALE),
        "diffusion_steps": Range(2, MAX_DIFFUSION_STEPS), "nfe": Range(1, MAX_NFE),
    },
    "train": {
        "label_tol": Range(0, 10), "steps": Range(1, 100_000_000),
        "batch_size": Range(1, 1 << 20), "lr": Range(0, 10, low_open=True),
        "weight_decay": Range(0, 100), "warmup_steps": _STEPS, "grad_clip": Range(0, 1e6),
        "ema_decay": Range(0, 1, high_open=True), "horizon_loss_weight": Range(0, 1e6),
        "seed": _SEED, "log_every": Range(1, 100_000_000),
        "ckpt_every": Range(1, 100_000_000), "num_workers": Range(0, 1024),
        "threads": Range(0, 1024),
    },
    # the top-level numbers of a checkpoint's config.json
    "checkpoint": {
        "control_hz": Range(0, MAX_CONTROL_HZ, low_open=True), "step": _STEPS,
        "train_seconds": Range(0, 1e9), "parameters": Range(0, MAX_PARAMETERS),
    },
}  # fmt: skip


def check_range(where: str, value: Any, rng: Range) -> None:
    """Raises ValueError ``WHERE: must be in RANGE, got VALUE`` for a value outside ``rng``
    (or not a finite number)."""
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or not rng.contains(value):
        raise ValueError(f"{where}: must be in {rng}, got {value!r}")


def check_ranges(section: str, obj: Any) -> None:
    """:func:`check_range` of every field of ``obj`` that :data:`RANGES` bounds."""
    for name, rng in RANGES[section].items():
        check_range(f"{section}.{name}", getattr(obj, name), rng)


def language_spec_dim(spec: str) -> int | None:
    """The token size a language encoder spec implies without loading anything: ``hash:DIM``
    -> DIM, ``hash`` -> 64, ``minilm`` -> 384; None for T5 (its folder's config says)."""
    kind, sep, arg = spec.strip().partition(":")
    kind = kind.lower()
    if kind == "hash":
        return int(arg) if sep and arg.strip().isdigit() else 64
    if kind == "minilm":
        return 384
    return None


#: Fields added to the config after checkpoints of this format were first written, with the
#: value an older ``config.json`` that lacks them means: ``(section, field) -> value``. Every
#: other field must be in the file (:func:`complete_config`); none of these changes the network,
#: and each value is what an older training did (it had no such option).
ADDED_FIELDS: dict[tuple[str, str], Any] = {
    ("train", "compile"): False,
    ("train", "head_labels"): False,
}

_SECTIONS = {"model": ModelConfig, "objective": ObjectiveConfig, "train": TrainConfig}


def complete_config(d: Any) -> dict[str, Any]:
    """The ``config`` object of a checkpoint, with every section and every field present:
    a missing one is a ValueError naming it (a default of this version never stands in for a
    value the model was trained with), except the :data:`ADDED_FIELDS`, which are filled in.
    Returns a copy; :func:`config_from_dict` then checks the types and ranges."""
    if not isinstance(d, dict):
        raise ValueError(f"config: must be an object, got {type(d).__name__}")
    out: dict[str, Any] = {}
    for name, cls in _SECTIONS.items():
        section = d.get(name)
        if name not in d:
            raise ValueError(f"config.{name}: the section is missing")
        if not isinstance(section, dict):
            raise ValueError(f"config.{name}: must be an object, got {type(section).__name__}")
        section = dict(section)
        renamed = {new: old for (sec, old), new in RENAMED_KEYS.items() if sec == name}
        for (sec, key), value in ADDED_FIELDS.items():
            if sec == name:
                section.setdefault(key, value)
        missing = sorted(
            f.name for f in fields(cls)
            if f.name not in section and renamed.get(f.name) not in section
        )  # fmt: skip
        if missing:
            raise ValueError(f"config.{name} lacks {missing}")
        out[name] = section
    unknown = sorted(set(d) - set(_SECTIONS))
    if unknown:
        raise ValueError(f"config: unknown section(s) {unknown}; valid: {sorted(_SECTIONS)}")
    return out


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Checks (and lightly converts) ``value`` against the annotation ``tp``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ValueError(f"{where}: must be one of {list(args)}, got {value!r}")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        return [_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML reads 1e30 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise ValueError(f"{where}: expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ValueError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return str(value)
    return value


#: Keys renamed since the first checkpoints were written: (section, old name) -> new name. A
#: file with the old name still loads; one with both names is an error.
RENAMED_KEYS: dict[tuple[str, str], str] = {("objective", "cfg_scale"): "guidance_scale"}


def _section(cls: type, values: dict[str, Any], where: str) -> Any:
    values = dict(values)
    for (section, old), new in RENAMED_KEYS.items():
        if section == where and old in values:
            if new in values:
                raise ValueError(f"{where}: {old!r} is the old name of {new!r}; give only one")
            values[new] = values.pop(old)
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; valid keys: {sorted(known)}")
    return cls(**{k: _coerce(v, hints[k], f"{where}.{k}") for k, v in values.items()})


def config_from_dict(d: dict[str, Any]) -> Config:
    """Builds and validates a :class:`Config` from nested dicts (unknown keys are errors)."""
    sections = {"model": ModelConfig, "objective": ObjectiveConfig, "train": TrainConfig}
    unknown = sorted(set(d) - set(sections))
    if unknown:
        raise ValueError(f"config: unknown section(s) {unknown}; valid: {sorted(sections)}")
    cfg = Config(**{name: _section(cls, d.get(name) or {}, name) for name, cls in sections.items()})
    cfg.validate()
    return cfg


def resolve_config_path(name: str | Path) -> Path:
    """A path as given, or the name of a built-in config (``tiny``, ``metaworld``, ...).

    A path that exists must be a regular file (or a link to one): a FIFO would block the read
    forever and a device such as ``/dev/zero`` never ends, so both are refused unopened."""
    import os
    import stat

    p = Path(name)
    if os.path.lexists(p):
        try:
            mode = os.stat(p).st_mode
        except OSError as e:
            raise ValueError(f"config: cannot read {p}: {(e.strerror or str(e)).lower()}") from None
        if not stat.S_ISREG(mode):
            what = "a directory" if stat.S_ISDIR(mode) else "a FIFO, device or socket"
            raise ValueError(f"config: {p} is {what}, not a regular YAML file")
        return p
    builtin = CONFIG_DIR / f"{name}.yaml"
    if "/" not in str(name) and builtin.is_file():
        return builtin
    names = sorted(f.stem for f in CONFIG_DIR.glob("*.yaml"))
    raise FileNotFoundError(
        f"config: no file {str(name)!r} and no built-in config of that name ({names})"
    )


def _unique_key_loader() -> Any:
    """A ``yaml.SafeLoader`` that refuses a key given twice in one mapping (a second
    ``model:`` section would otherwise silently replace the first), and a document nested
    deeper than ``MAX_DEPTH`` (32) levels: the composer recurses once per level, so a file
    nested 50,000 deep would otherwise exhaust the stack (a config nests three levels)."""
    import yaml

    class UniqueKeyLoader(yaml.SafeLoader):
        MAX_DEPTH = 32
        #: nodes of the document with every alias expanded: anchors and aliases share nodes,
        #: so a "billion laughs" file of a few hundred bytes expands to 10^9 values, and
        #: building, checking or printing them would exhaust memory (a config has ~100)
        MAX_EXPANDED = 100_000
        depth = 0

        def compose_document(self) -> Any:
            root = super().compose_document()
            sizes: dict[int, int] = {}

            def expanded(node: Any) -> int:  # children before parents: no deep recursion here
                if id(node) in sizes:
                    return sizes[id(node)]
                value = node.value
                if isinstance(value, list):
                    kids = [n for item in value
                            for n in (item if isinstance(item, tuple) else (item,))]  # fmt: skip
                    total = 1 + sum(expanded(k) for k in kids)
                else:
                    total = 1
                sizes[id(node)] = min(total, self.MAX_EXPANDED + 1)
                return sizes[id(node)]

            if root is not None and expanded(root) > self.MAX_EXPANDED:
                raise yaml.composer.ComposerError(
                    problem=f"expands to more than {self.MAX_EXPANDED} values through its "
                    "aliases (*name); not a config"
                )
            return root

        def compose_node(self, parent: Any, index: Any) -> Any:
            self.depth += 1
            try:
                if self.depth > self.MAX_DEPTH:
                    line = self.peek_event().start_mark.line + 1  # type: ignore[no-untyped-call]
                    problem = f"nested deeper than {self.MAX_DEPTH} levels (line {line})"
                    raise yaml.composer.ComposerError(problem=problem)
                return super().compose_node(parent, index)
            finally:
                self.depth -= 1

    def mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False) -> Any:
        seen: dict[Any, Any] = {}
        for key_node, _ in node.value:
            key = loader.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    problem=f"duplicate key {key!r} on line {key_node.start_mark.line + 1}"
                    f" (first on line {seen[key]})"
                )
            seen[key] = key_node.start_mark.line + 1
        return loader.construct_mapping(node, deep=deep)

    UniqueKeyLoader.add_constructor(
        yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
        mapping,
    )
    return UniqueKeyLoader


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Reads a YAML config (or the defaults) and applies ``section.key=value`` overrides.

    Bounded: the file must be a regular file (opened without blocking, so a FIFO swapped in
    cannot hang it) of at most 1 MB of UTF-8, nested at most 32 levels; every section must be
    a mapping of string keys (an empty ``model:`` is an empty section). Any fault is one
    ``ValueError`` naming the file (or the override) and the section or key."""
    import os
    import stat

    import yaml

    max_bytes = 1 << 20

    def parse(text: str, where: str) -> Any:
        try:
            return yaml.load(text, Loader=_unique_key_loader())  # a SafeLoader
        except yaml.YAMLError as e:
            raise ValueError(f"{where} is not valid YAML: {' '.join(str(e).split())}") from None
        except RecursionError:  # the loader's depth limit comes first; a last guard
            raise ValueError(f"{where}: nested too deeply") from None

    d: dict[str, Any] = {}
    if path is not None:
        p = resolve_config_path(path)
        try:
            fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)
        except OSError as e:
            raise ValueError(f"config: cannot read {p}: {(e.strerror or str(e)).lower()}") from None
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise ValueError(f"config: {p} is not a regular file (a FIFO, device or socket?)")
            raw_bytes = f.read(max_bytes + 1)
        if len(raw_bytes) > max_bytes:
            raise ValueError(f"config: {p} is larger than {max_bytes} bytes; not a config")
        try:
            text = raw_bytes.decode("utf-8")
        except UnicodeDecodeError as e:
            raise ValueError(f"config: {p} is not UTF-8 text (byte {e.start})") from None
        loaded = parse(text, f"config: {p}")
        if loaded is not None and not isinstance(loaded, dict):
            raise ValueError(
                f"config: {p} must hold a mapping of sections, got {type(loaded).__name__}"
            )
        for name, section in (loaded or {}).items():
            if not isinstance(name, str):
                raise ValueError(f"config: {p}: section name {name!r} is not a string")
            if section is not None and not isinstance(section, dict):
                raise ValueError(
                    f"config: {p}: section {name!r} must be a mapping of keys, got "
                    f"{type(section).__name__} {str(section)[:40]!r}"
                )
            bad = [k for k in section or {} if not isinstance(k, str)]
            if bad:
                raise ValueError(f"config: {p}: key {bad[0]!r} of section {name!r} is not a string")
            _check_keys(name, list(section or {}), f"config: {p}: ")
            d[name] = dict(section or {})
    for item in overrides or []:
        key, sep, raw = item.partition("=")
        if not sep or "." not in key:
            raise ValueError(f"override {item!r}: expected section.key=value, e.g. train.steps=100")
        section_name, _, name = key.partition(".")
        _check_keys(section_name, [name], f"override {key}: ")
        d.setdefault(section_name, {})[name] = parse(raw, f"override {key}")
    return config_from_dict(d)


def _check_keys(section: str, keys: list[str], where: str) -> None:
    """A ValueError, prefixed with ``where`` (the file or the override), for a section or key
    the config does not have: the message names where the bad key was written."""
    cls = _SECTIONS.get(section)
    if cls is None:
        raise ValueError(f"{where}unknown section {section!r}; valid: {sorted(_SECTIONS)}")
    known = {f.name for f in fields(cls)} | {old for (sec, old) in RENAMED_KEYS if sec == section}
    unknown = sorted(set(keys) - known)
    if unknown:
        valid = sorted(f.name for f in fields(cls))
        raise ValueError(f"{where}{section}: unknown key(s) {unknown}; valid keys: {valid}")


def replace(cfg: Config, **sections: dict[str, Any]) -> Config:
    """A copy of ``cfg`` with some fields of some sections replaced (validated)."""
    d = cfg.to_dict()
    for name, values in sections.items():
        d[name].update(values)
    return config_from_dict(d)


__all__ = [
    "ADDED_FIELDS",
    "RANGES",
    "Camera",
    "Config",
    "ModelConfig",
    "ObjectiveConfig",
    "OperatingPoint",
    "Range",
    "TrainConfig",
    "check_range",
    "check_ranges",
    "complete_config",
    "config_from_dict",
    "load_config",
    "replace",
]
