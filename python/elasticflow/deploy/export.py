"""``elasticflow export``: package a trained policy for deployment.

Formats (``--format``):

- ``auto`` (default): ``aoti`` for an MLP policy where a C++ compiler is found (``$CXX``,
  ``g++``, ``c++`` or ``clang++`` on the ``PATH``), ``torchscript`` otherwise (a DiT policy, or
  no compiler). :func:`resolve_format` makes the choice and says why.
- ``torchscript``: a TorchScript module whose ``forward`` is one complete, guided policy
  call (state and instruction embedding in, chunk knots in robot units and the horizon ``T`` out;
  see :class:`DeployPolicy`), with ``forward_unguided`` beside it for ``w = 1``, and the model's
  metadata (:func:`export_metadata`) inside the file as ``elasticflow.json``. It loads with
  ``torch.jit.load`` alone: no training code, no config classes
  (:class:`elasticflow.deploy.exported.ExportedPolicy` adds the checks and the instruction cache).
- ``pt2``: the same call through ``torch.export`` (an ``ExportedProgram`` saved with
  ``torch.export.save``, dynamic batch and instruction length), the format that outlives
  TorchScript; it holds one entry point, guided iff the export's guidance scale is not 1.
- ``aoti``: the ``pt2`` program compiled ahead of time by AOTInductor into a package with a
  native library (C++ compiler needed at export, about a minute on 2 cores; its matrix products
  are Inductor's own C++ kernels, ``max_autotune`` with the ``CPP`` GEMM backend, not MKL's,
  which are twice as slow at batch 1 on AMD CPUs): the fastest format on the CPU (0.2-0.3 ms
  against TorchScript's 0.65-0.8 ms for the shipped policy, ``benches/bench_policy_call.py``),
  but tied to the platform and the torch version it was compiled with. So the package also
  carries the TorchScript export (``elasticflow/torchscript.pt``, both entry points):
  :class:`~elasticflow.deploy.exported.ExportedPolicy` falls back to it where the native
  library does not load (another CPU architecture or torch ABI) and for a guidance scale the
  compiled entry point was not made for. Its actions equal TorchScript's and the eager
  model's within 1e-5 on states near the data (2e-6 at most over 150 states). They are not
  bit-identical: Inductor sums the matrix products in another order. On states hundreds of
  thousands of standard deviations away from the data both formats lose digits to float32
  round-off, and by the same amount: 1.7e-3 (TorchScript) and 3.0e-3 (aoti) against a float64
  evaluation of the same network, on the same 4 of 300 states.
- ``checkpoint``: a policy-only checkpoint folder (or one ``.safetensors`` file when ``--out``
  ends so; :mod:`elasticflow.modeling.checkpoint`): EMA or raw weights, config, statistics, no
  optimiser state, for :class:`elasticflow.modeling.inference.ChunkPolicy` and ``elasticflow eval``.

The exported call (shapes: ``B`` batch, ``S`` state size, ``L`` instruction tokens, ``E`` the
language encoder's width, ``K`` knots, ``D`` action size)::

    knots [B, K, D], horizon_s [B] = model(state [B, S], lang_tokens [B, L, E],
                                          lang_mask [B, L] bool, noise [B, K, D],
                                          horizon_s [B] (<= 0: the model's own choice),
                                          guidance_scale [],
                                          images [B, V, H, W, 3] uint8 (pixel policies only))

A pixel policy's call takes the camera frames last, as cameras give them (uint8, channels
last); the conversion to ``[0, 1]`` floats and the encoder's own normalisation are inside.

``state`` is in robot units (normalised inside), ``knots`` are denormalised and clamped to the
training range, ``noise`` is the sampler's ``z_1`` (standard normal), so the same inputs give the
same actions as the eager :class:`~elasticflow.modeling.inference.ChunkPolicy` (tested).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import os
import platform
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from elasticflow.checks import MAX_NFE, add_option, check_count, check_guidance_scale
from elasticflow.config import Config, OperatingPoint, config_from_dict
from elasticflow.deploy.exported import ModelFileError, _check_metadata
from elasticflow.deploy.native_code import record_trusted
from elasticflow.modeling.base import Context, PolicyBase
from elasticflow.modeling.checkpoint import save_checkpoint, select_weights
from elasticflow.modeling.loading import (
    LoadedPolicy,
    default_operating_point,
    load_policy,
    read_checkpoint,
    resolve_model_path,
)
from elasticflow.modeling.normalization import STD_FLOOR, NormStats
from elasticflow.modeling.objectives import Objective
from elasticflow.outputs import check_free_space, check_output, temp_path, write_output, writing

__all__ = [
    "AOTI_CONFIGS",
    "EXPORT_FORMAT",
    "FORMATS",
    "METADATA_FILE",
    "DeployPolicy",
    "export_metadata",
    "export_model",
    "main",
    "resolve_format",
    "slim_checkpoint",
]

#: ``format`` field of the metadata of every exported model.
EXPORT_FORMAT = "elasticflow-export-v1"
#: Name of the metadata record inside an exported file.
METADATA_FILE = "elasticflow.json"
FORMATS = ("auto", "torchscript", "pt2", "aoti", "checkpoint")
#: The C++ compilers :func:`resolve_format` looks for (besides ``$CXX``).
CXX_COMPILERS = ("g++", "c++", "clang++")
#: Member (under the package's root) of the TorchScript fallback inside an ``aoti`` package
#: (not under ``extra/``: torch reads those as text).
TORCHSCRIPT_FALLBACK = "elasticflow/torchscript.pt"
#: Inductor settings of the ``aoti`` format: its own C++ GEMM kernels for the matrix products.
AOTI_CONFIGS: dict[str, Any] = {"max_autotune": True, "max_autotune_gemm_backends": "CPP"}

_DROP = ("optimizer", "rng")


def slim_checkpoint(
    src: str | Path,
    dst: str | Path,
    weights: str = "ema",
    guidance_scale: float | None = None,
    *,
    overwrite: bool = False,
    replan_every: int | None = None,
    blend_steps: int | None = None,
) -> Path:
    """Writes the policy-only checkpoint of ``src`` to ``dst`` (a folder, or one
    ``.safetensors`` file; :mod:`elasticflow.modeling.checkpoint`): one set of weights, the
    config and statistics, no optimiser state. Returns ``dst``.

    ``guidance_scale``: the guidance scale the exported model uses by default (None: keep the
    training config's ``objective.guidance_scale``); ``replan_every``, ``blend_steps``: its
    operating point (:class:`~elasticflow.config.OperatingPoint`; None: keep the checkpoint's).
    An existing checkpoint at ``dst`` is replaced only with ``overwrite`` (anything else there
    never is).
    """
    ck = read_checkpoint(src)
    chosen = select_weights(ck, weights)
    if guidance_scale is not None:
        guidance_scale = check_guidance_scale("guidance_scale", guidance_scale)
        ck["config"]["objective"]["guidance_scale"] = float(guidance_scale)
    if (guidance_scale, replan_every, blend_steps) != (None, None, None):
        if "operating_point" in ck:
            op = OperatingPoint.from_dict(ck["operating_point"])
        else:
            op = default_operating_point(config_from_dict(ck["config"]))
        ck["operating_point"] = _with_operating_point(
            op, guidance_scale, replan_every, blend_steps
        ).to_dict()
    out: dict[str, Any] = {k: v for k, v in ck.items() if k not in _DROP}
    out["model"] = chosen
    out["ema"] = chosen  # the one set of weights
    out["weights"] = weights
    out["source"] = ck.get("source") or str(src)
    return save_checkpoint(Path(dst), out, overwrite=overwrite)


def _with_operating_point(
    op: OperatingPoint,
    guidance_scale: float | None = None,
    replan_every: int | None = None,
    blend_steps: int | None = None,
) -> OperatingPoint:
    """``op`` with the given fields replaced, checked (:meth:`OperatingPoint.from_dict`)."""
    d = op.to_dict()
    for key, value in (("guidance_scale", guidance_scale), ("replan_every", replan_every),
                       ("blend_steps", blend_steps)):  # fmt: skip
        if value is not None:
            d[key] = value
    return OperatingPoint.from_dict(d)


class DeployPolicy(nn.Module):
    """One complete policy call as a module: normalise, encode, choose ``T``, sample, denormalise.

    ``forward`` is guided (conditional and null-instruction rows in one batched pass, scale
    ``guidance_scale``); ``forward_unguided`` skips the null rows (``w = 1``, half the work).
    Both take and return the shapes of the module docstring. The sampler is the objective's,
    with ``nfe`` network evaluations unrolled (1 for MeanFlow).
    """

    def __init__(
        self,
        policy: PolicyBase,
        objective: Objective,
        stats: NormStats,
        nfe: int,
        elastic: bool,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.objective = objective
        self.nfe = int(nfe)
        self.elastic = bool(elastic)
        cfg = policy.cfg
        self.t_mid = 0.5 * (cfg.t_min + cfg.t_max)
        self.state_mean: torch.Tensor
        self.state_std: torch.Tensor
        self.action_lo: torch.Tensor
        self.action_range: torch.Tensor
        std = torch.from_numpy(stats.state_std).clamp(min=STD_FLOOR)
        self.register_buffer("state_mean", torch.from_numpy(stats.state_mean.copy()))
        self.register_buffer("state_std", std)
        # The same float32 arithmetic as NormStats.denormalize_actions (constant dims -> 0).
        rng = (stats._scale * (~stats._constant)).astype(np.float32)
        self.register_buffer("action_lo", torch.from_numpy(stats.action_min.copy()))
        self.register_buffer("action_range", torch.from_numpy(rng))

    def _plan(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_mask: torch.Tensor,
        noise: torch.Tensor,
        horizon_s: torch.Tensor,
        guidance_scale: torch.Tensor,
        guided: bool,
        images: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        s = (state - self.state_mean) / self.state_std
        pixels: torch.Tensor | None = None
        if images is not None:  # [B, V, H, W, C] uint8 -> [B, V, C, H, W]
            pixels = images.permute(0, 1, 4, 2, 3)
        ctx = self.policy.encode_context(s, lang_tokens, lang_mask, pixels)
        if self.elastic:
            auto = self.policy.predict_horizon(ctx)
        else:
            auto = torch.zeros_like(horizon_s) + self.t_mid
        h = torch.where(horizon_s > 0, horizon_s, auto)
        policy = self.policy
        if policy.cfg.guidance_input:  # the scale is a network input: one unguided pass
            w = torch.zeros_like(h) + (guidance_scale if guided else 1.0)

            def fn(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                out: torch.Tensor = policy(z, r, t, h, ctx, guidance_scale=w)
                return out

        elif guided:
            drop = torch.ones_like(horizon_s, dtype=torch.bool)
            both = Context.cat(ctx, policy.encode_context(s, lang_tokens, lang_mask, pixels, drop))
            h2 = h.repeat(2)

            def fn(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                out: torch.Tensor = policy(z.repeat(2, 1, 1), r.repeat(2), t.repeat(2), h2, both)
                b = z.shape[0]
                cond, null = out[:b], out[b:]
                return null + guidance_scale * (cond - null)

        else:

            def fn(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
                out: torch.Tensor = policy(z, r, t, h, ctx)
                return out

        x = self.objective.integrate(fn, noise, self.nfe).clamp(-1.0, 1.0)
        knots = (x + 1.0) * 0.5 * self.action_range + self.action_lo
        return knots, h

    def forward(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_mask: torch.Tensor,
        noise: torch.Tensor,
        horizon_s: torch.Tensor,
        guidance_scale: torch.Tensor,
        images: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Guided call; shapes in the module docstring."""
        return self._plan(
            state, lang_tokens, lang_mask, noise, horizon_s, guidance_scale, True, images
        )

    def forward_unguided(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_mask: torch.Tensor,
        noise: torch.Tensor,
        horizon_s: torch.Tensor,
        guidance_scale: torch.Tensor,
        images: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Unguided call (``guidance_scale`` is ignored); shapes in the module docstring."""
        return self._plan(
            state, lang_tokens, lang_mask, noise, horizon_s, guidance_scale, False, images
        )


class _Entry(nn.Module):
    """One entry point of a :class:`DeployPolicy` as ``forward`` (for ``torch.export``)."""

    def __init__(self, deploy: DeployPolicy, guided: bool) -> None:
        super().__init__()
        self.deploy = deploy
        self.guided = guided

    def forward(
        self,
        state: torch.Tensor,
        lang_tokens: torch.Tensor,
        lang_mask: torch.Tensor,
        noise: torch.Tensor,
        horizon_s: torch.Tensor,
        guidance_scale: torch.Tensor,
        images: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.deploy._plan(
            state, lang_tokens, lang_mask, noise, horizon_s, guidance_scale, self.guided, images
        )


def export_metadata(
    loaded: LoadedPolicy, fmt: str, guidance_scale: float, nfe: int
) -> dict[str, Any]:
    """Everything a deployment needs to know about the model, as JSON-able values (units in the
    key names): sizes, keys, normalisation statistics, knots, horizon range, control rate,
    Fourier frequencies, guidance, operating point, language encoder, provenance."""
    cfg: Config = loaded.config
    ck = loaded.info
    m, obj = cfg.model, cfg.objective
    sd = loaded.network.state_dict()
    state_keys = cfg.train.state_keys
    op = dataclasses.replace(loaded.operating_point, guidance_scale=float(guidance_scale))
    return {
        "format": EXPORT_FORMAT,
        "export_format": fmt,
        "objective": obj.kind,
        "backbone": m.backbone,
        "prediction": obj.prediction,
        "guidance_input": m.guidance_input,
        "nfe": int(nfe),
        "guidance_scale": float(guidance_scale),
        "operating_point": op.to_dict(),
        "guided_entry": fmt == "torchscript" or guidance_scale != 1.0,
        "action_dim": m.action_dim,
        "state_dim": m.state_dim,
        "action_keys": ["actions"],
        "state_keys": list(state_keys) if state_keys else ["obs/state"],
        "num_knots": m.num_knots,
        "t_min_s": m.t_min,
        "t_max_s": m.t_max,
        "elastic_horizon": cfg.train.elastic_horizon,
        "control_hz": float(ck["control_hz"]),
        "norm_stats": ck["norm_stats"],
        "fourier": {
            "sigma": m.fourier_sigma,
            "num_freqs": m.fourier_freqs,
            "b_t": sd["time_emb.ff_t.freqs"].tolist(),
            "b_t_minus_r": sd["time_emb.ff_h.freqs"].tolist(),
            "b_horizon": sd["horizon_emb.ff.freqs"].tolist(),
        },
        "language_encoder": str(ck["language_encoder"]),
        # a pixel policy's camera views (the call's images, in this order) and their settings
        **(
            {"image_keys": list(cfg.train.image_keys), "camera": ck["camera"]}
            if cfg.train.image_keys and ck.get("camera") is not None
            else {}
        ),
        "instructions": list(ck.get("instructions") or []),
        "parameters": int(ck.get("parameters") or 0),
        "train_steps": ck.get("step"),
        "train_seconds": ck.get("train_seconds"),
        "train_commit": ck.get("commit"),
        "weights": ck.get("weights", "ema"),
        "source": ck.get("source") or str(loaded.path),
        "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "machine": platform.machine(),  # an aoti package's native library runs on this only
        # ... and on CPUs with at least this vector ISA (its kernels use it: AVX2 here)
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }


def _example_inputs(
    policy: PolicyBase, lang_dim: int, batch: int, length: int, meta: dict[str, Any]
) -> tuple[torch.Tensor, ...]:
    m = policy.cfg
    g = torch.Generator().manual_seed(0)
    mask = torch.ones(batch, length, dtype=torch.bool)
    mask[0, length - 1] = False  # a padded row, so masking is part of the traced graph
    inputs = (
        torch.randn(batch, m.state_dim, generator=g),
        torch.randn(batch, length, lang_dim, generator=g),
        mask,
        torch.randn(batch, m.num_knots, m.action_dim, generator=g),
        torch.full((batch,), -1.0),
        torch.tensor(2.0),
    )
    if policy.vision is None:
        return inputs
    if "image_keys" not in meta:
        raise ValueError(
            "export: a pixel policy needs the render settings of its frames (the checkpoint's "
            "'camera', recorded by training on `elasticflow data metaworld --images` files)"
        )
    size = int(meta["camera"]["size"])
    shape = (batch, len(meta["image_keys"]), size, size, 3)
    return (*inputs, torch.randint(0, 256, shape, generator=g, dtype=torch.uint8))


def build_deploy_policy(loaded: LoadedPolicy, nfe: int | None = None) -> DeployPolicy:
    """The :class:`DeployPolicy` of a loaded checkpoint (eval mode, CPU, frozen)."""
    cfg = loaded.config
    k = check_count("nfe", cfg.objective.nfe if nfe is None else nfe, low=1, high=MAX_NFE)
    deploy = DeployPolicy(
        loaded.network, Objective(cfg.objective), NormStats.from_dict(loaded.info["norm_stats"]),
        k, cfg.train.elastic_horizon,
    )  # fmt: skip
    deploy.eval()
    for p in deploy.parameters():
        p.requires_grad_(False)
    return deploy


def resolve_format(fmt: str, backbone: str) -> tuple[str, str]:
    """The format an export of ``fmt`` (:data:`FORMATS`) writes for a policy of ``backbone``,
    and why: ``auto`` is ``aoti`` for an MLP policy where a C++ compiler is found
    (:data:`CXX_COMPILERS`, or ``$CXX``), ``torchscript`` otherwise; any other format is
    itself."""
    import shutil

    if fmt != "auto":
        return fmt, "asked for"
    if backbone != "mlp":
        return "torchscript", f"auto: a {backbone} policy is exported as TorchScript"
    cxx = [c for c in (os.environ.get("CXX"), *CXX_COMPILERS) if c and shutil.which(c)]
    if not cxx:
        return "torchscript", (
            "auto: no C++ compiler found ($CXX, " + ", ".join(CXX_COMPILERS) + "), so"
            " TorchScript; install one for the faster aoti format"
        )
    return "aoti", f"auto: an MLP policy, compiled with {cxx[0]}"


def export_model(
    src: str | Path,
    dst: str | Path,
    fmt: str = "auto",
    weights: str = "ema",
    guidance_scale: float | None = None,
    nfe: int | None = None,
    *,
    overwrite: bool = False,
    replan_every: int | None = None,
    blend_steps: int | None = None,
    out_name: str = "out",
) -> Path:
    """Exports the training (or slim) checkpoint ``src`` to ``dst`` in format ``fmt``
    (:data:`FORMATS`), atomically; returns ``dst``. ``out_name``: how errors name ``dst``
    (``elasticflow export`` passes ``--out``, so they say ``--overwrite``, not
    ``overwrite=True``).

    ``fmt="auto"`` writes ``aoti`` for an MLP policy where a C++ compiler is found and
    ``torchscript`` otherwise (:func:`resolve_format`; the metadata's ``export_format`` says
    which). ``guidance_scale``: the default guidance scale stored in the metadata (None: the
    training config's); ``nfe``: network evaluations unrolled in the exported sampler (None: the
    objective's own, 1 for MeanFlow); ``replan_every``, ``blend_steps``: the operating point
    recorded with it (None: the checkpoint's); ``overwrite``: replace an existing output that this
    project wrote (an exported model, a checkpoint; never anything else). The metadata
    passes the check of :class:`~elasticflow.deploy.exported.ExportedPolicy` before anything
    is written, so no export is written that its own loader refuses. The file is made in
    memory and written with :func:`elasticflow.outputs.write_output` (a full disk is one line
    naming the file, and nothing is left behind).
    """
    if fmt not in FORMATS:
        raise ValueError(f"format: must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if guidance_scale is not None:
        guidance_scale = check_guidance_scale("guidance_scale", guidance_scale)
    if nfe is not None:
        nfe = check_count("nfe", nfe, low=1, high=MAX_NFE)
    src = resolve_model_path(src)  # "default": the shipped checkpoint
    # the output is checked before any work, and is never the checkpoint it is made from
    folder_out = fmt == "checkpoint" and Path(dst).suffix != ".safetensors"
    check_output(out_name, dst, inputs=[src], folder=folder_out, overwrite=overwrite)
    if fmt == "checkpoint":
        if nfe is not None:
            raise ValueError("nfe: a checkpoint keeps the sampler open; --nfe is for exports")
        return slim_checkpoint(src, dst, weights, guidance_scale, overwrite=overwrite,
                               replan_every=replan_every, blend_steps=blend_steps)  # fmt: skip
    loaded = load_policy(src, weights)
    loaded.operating_point = _with_operating_point(
        loaded.operating_point, None, replan_every, blend_steps
    )
    fmt, _ = resolve_format(fmt, loaded.config.model.backbone)
    w = loaded.operating_point.guidance_scale if guidance_scale is None else guidance_scale
    w = check_guidance_scale("guidance_scale", w)
    deploy = build_deploy_policy(loaded, nfe)
    meta = export_metadata(loaded, fmt, w, deploy.nfe)
    meta["lang_dim"] = int(loaded.language.dim)
    try:  # what ExportedPolicy would refuse is never written
        _check_metadata(Path(dst), json.loads(json.dumps(meta)))
    except ModelFileError as e:
        raise ValueError(f"export: not written, ExportedPolicy would refuse it: {e}") from None
    extra = {METADATA_FILE: json.dumps(meta)}
    example = _example_inputs(deploy.policy, int(meta["lang_dim"]), 2, 5, meta)
    with torch.no_grad(), warnings.catch_warnings():
        # torch >= 2.9 marks torch.jit deprecated (FutureWarning); it still works on < 2.15.
        warnings.filterwarnings("ignore", category=FutureWarning, module=r"torch\.jit")
        buf = io.BytesIO()
        if fmt in ("torchscript", "aoti"):
            traced = torch.jit.trace_module(  # type: ignore[no-untyped-call]
                deploy,
                {"forward": example, "forward_unguided": example},
                check_trace=False,
            )
            torch.jit.save(traced, buf, _extra_files=extra)
        if fmt == "aoti":
            ep = _exported_program(deploy, example, w)
            _write_aoti(ep, Path(dst), extra, buf.getvalue(), out_name)
            record_trusted(dst)  # made here: its library may run on this machine
            return Path(dst)
        if fmt == "pt2":
            torch.export.save(_exported_program(deploy, example, w), buf, extra_files=extra)
    data = buf.getvalue()
    check_free_space(out_name, dst, len(data))
    write_output(dst, data, out_name)  # through a link to its target, atomically
    return Path(dst)


def _exported_program(deploy: DeployPolicy, example: tuple[torch.Tensor, ...], w: float) -> Any:
    """``torch.export`` of the entry point of guidance scale ``w`` (dynamic batch and
    instruction length)."""
    entry = _Entry(deploy, guided=w != 1.0)
    batch = torch.export.Dim("batch", min=1, max=4096)
    length = torch.export.Dim("length", min=1, max=4096)
    shapes: tuple[Any, ...] = (
        {0: batch},
        {0: batch, 1: length},
        {0: batch, 1: length},
        {0: batch},
        {0: batch},
        None,
    )
    if len(example) == 7:  # a pixel policy's frames
        shapes = (*shapes, {0: batch})
    return torch.export.export(entry, example, dynamic_shapes=shapes, strict=False)


def _write_aoti(
    ep: Any, dst: Path, extra: dict[str, str], fallback: bytes, name: str = "out"
) -> None:
    """Compiles ``ep`` (with ``extra`` and the TorchScript ``fallback``) into a package in a
    private folder of the system's temporary directory, then copies it next to ``dst``
    (through a link to its target) and renames it into place.

    The compile never writes beside ``dst``: on a full disk there AOTInductor's writer fails
    inside C++ and aborts the process (SIGABRT, no Python exception to catch), so the package
    is built where there is room, and the disk of ``dst`` is asked for the package's size
    before (an estimate: the weights twice) and after the compile, and is written by
    :func:`~elasticflow.outputs.writing`, whose full disk is one ``OutputError`` line. Every
    temporary is removed in any case. AOTInductor names the archive's root after the file, so
    the package's root is ``dst``'s stem."""
    import shutil
    import tempfile

    real = Path(os.path.realpath(dst))
    check_free_space(name, dst, 2 * len(fallback))  # before a compile of tens of seconds
    build = Path(tempfile.mkdtemp(prefix="elasticflow-aoti-"))
    try:
        package = build / (real.stem + ".pt2")  # AOTInductor insists on a .pt2 name
        _compile_aoti(ep, package, extra, fallback)
        check_free_space(name, dst, package.stat().st_size)
        with writing(name, dst):
            real.parent.mkdir(parents=True, exist_ok=True)
            part = temp_path(real)
            try:
                shutil.copyfile(package, part)
                os.replace(part, real)
            finally:
                part.unlink(missing_ok=True)
    finally:
        shutil.rmtree(build, ignore_errors=True)


def _compile_aoti(ep: Any, path: Path, extra: dict[str, str], fallback: bytes) -> None:
    """AOTInductor package of ``ep`` at ``path`` (:data:`AOTI_CONFIGS`) with ``extra`` files
    added under ``extra/`` and the TorchScript export as :data:`TORCHSCRIPT_FALLBACK`."""
    import zipfile

    try:
        from torch._inductor import aoti_compile_and_package
    except ImportError as e:  # pragma: no cover - torch without inductor
        raise ValueError(f"format: aoti needs torch._inductor ({e})") from e
    if path.exists():
        path.unlink()
    try:
        aoti_compile_and_package(ep, package_path=str(path), inductor_configs=AOTI_CONFIGS)
    except Exception as e:  # the C++ toolchain is missing or failed
        raise ValueError(f"format: AOTInductor compilation failed ({type(e).__name__}: {e})") from e
    with zipfile.ZipFile(path, "a") as z:
        root = z.namelist()[0].split("/")[0]
        for name, text in extra.items():
            z.writestr(f"{root}/extra/{name}", text)
        z.writestr(f"{root}/{TORCHSCRIPT_FALLBACK}", fallback)


def _written_format(path: Path, asked: str) -> str:
    """The format ``path`` was written in (its metadata's ``export_format``) and, for
    ``auto``, why."""
    if asked != "auto":
        return asked
    import zipfile

    with zipfile.ZipFile(path) as z:
        name = next(n for n in z.namelist() if n.endswith(f"extra/{METADATA_FILE}"))
        meta = json.loads(z.read(name))
    fmt = str(meta["export_format"])
    return f"{fmt}; {resolve_format('auto', str(meta['backbone']))[1]}"


def main(argv: list[str] | None = None) -> int:
    """``elasticflow export CHECKPOINT --out FILE [--format FORMAT]`` (:data:`FORMATS`)."""
    ap = argparse.ArgumentParser(
        prog="elasticflow export",
        description="Export a trained policy for deployment (see elasticflow.deploy.export).",
    )
    ap.add_argument("checkpoint", help="checkpoint folder (runs/NAME/last)")
    ap.add_argument(
        "--out", required=True,
        help="output file (e.g. models/NAME.pt; a folder or NAME.safetensors for --format "
        "checkpoint)",
    )  # fmt: skip
    ap.add_argument(
        "--format", default="auto", choices=list(FORMATS),
        help="auto (default: aoti for an MLP policy where a C++ compiler is found, else "
        "torchscript), torchscript, pt2, aoti (the fastest call; TorchScript inside as its "
        "fallback) or checkpoint",
    )  # fmt: skip
    ap.add_argument("--weights", default="ema", choices=["ema", "raw"])
    add_option(ap, "--guidance-scale", None, "default guidance scale w")
    add_option(ap, "--nfe", None, "network evaluations per call (default: objective's)")
    add_option(ap, "--replan-every", None, "operating point: control steps between calls"
               " (default: the checkpoint's)", check=check_count, low=1, high=10_000)  # fmt: skip
    add_option(ap, "--blend-steps", None, "operating point: cross-fade steps (default: the"
               " checkpoint's)", check=check_count, low=0, high=10_000)  # fmt: skip
    ap.add_argument(
        "--overwrite", action="store_true",
        help="replace an existing --out that this project wrote (a checkpoint folder with its "
        "marker, or an exported model); never anything else",
    )  # fmt: skip
    args = ap.parse_args(argv)
    try:
        p = export_model(
            args.checkpoint, args.out, args.format, args.weights, args.guidance_scale, args.nfe,
            overwrite=args.overwrite, replan_every=args.replan_every,
            blend_steps=args.blend_steps, out_name="--out",
        )  # fmt: skip
    except (ValueError, OSError) as e:
        print(f"elasticflow export: {e}", file=sys.stderr)
        return 2
    files = [f for f in p.rglob("*") if f.is_file()] if p.is_dir() else [p]
    mb = sum(f.stat().st_size for f in files) / 1e6
    print(f"wrote {p} ({_written_format(p, args.format)}, {mb:.1f} MB, {args.weights} weights)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
