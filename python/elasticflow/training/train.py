"""Training: ``elasticflow train --config FILE.yaml [section.key=value ...] [--resume [PATH]]``.

One process trains on the CPU or one GPU with no flags; ``torchrun --nproc_per_node N -m
elasticflow.cli train ...`` (or ``torchrun ... $(which elasticflow) train ...``) trains on N
processes / GPUs, over several nodes with torchrun's usual rendezvous flags. Gradients are
averaged with an explicit all-reduce after every backward pass: ``torch.func.jvp`` cannot see
through a ``DistributedDataParallel`` wrapper, so the inner module is called and synchronised
by hand (gloo on the CPU, NCCL on GPUs).

A run directory holds ``config.yaml``, ``log.csv`` (step, loss, mse, lr, steps/s, ...), and
checkpoint folders ``ckpt_<step>/`` and ``last/`` (:mod:`elasticflow.modeling.checkpoint`:
safetensors weights, the EMA set as the policy, ``config.json`` with the config, the normalisation
statistics and the control rate, and the raw weights, optimiser and RNG state for resuming).
``--resume`` continues from the saved step with the saved weights, EMA and optimiser state (the
data order after resuming is a new draw).
"""

from __future__ import annotations

import copy
import csv
import math
import os
import random
import subprocess
import sys
import time
import typing
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from elasticflow.config import Config
from elasticflow.modeling.base import Context, PolicyBase
from elasticflow.modeling.checkpoint import load_checkpoint, save_checkpoint
from elasticflow.modeling.language import LanguageEncoder, make_language_encoder
from elasticflow.modeling.loading import build_policy
from elasticflow.modeling.normalization import NormStats
from elasticflow.modeling.objectives import GuidanceContext, Objective
from elasticflow.training.chunks import ChunkSampler, collate
from elasticflow.training.demo_file import DemoDataset


class EMA:
    """Exponential moving average of a module's parameters (buffers are copied)."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"train.ema_decay: must be in [0, 1), got {decay}")
        self.decay = decay
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """``ema = decay * ema + (1 - decay) * model``."""
        for e, p in zip(self.model.parameters(), model.parameters(), strict=True):
            e.lerp_(p.detach(), 1.0 - self.decay)
        for eb, b in zip(self.model.buffers(), model.buffers(), strict=True):
            eb.copy_(b)


@dataclass
class DistEnv:
    """This process's place in a (possibly single-process) run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Whether this process logs and writes checkpoints."""
        return self.rank == 0


def init_distributed(device_kind: str) -> DistEnv:
    """Joins the torchrun process group when ``WORLD_SIZE > 1`` (gloo on CPU, NCCL on GPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistEnv()
    env = DistEnv(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        backend = "nccl" if device_kind == "cuda" else "gloo"
        dist.init_process_group(backend=backend)
    return env


def sync_gradients(model: nn.Module, env: DistEnv) -> None:
    """Averages every parameter gradient across processes (one flat all-reduce)."""
    if env.world <= 1:
        return
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= env.world
    offset = 0
    for g in grads:
        n = g.numel()
        g.copy_(flat[offset : offset + n].view_as(g))
        offset += n


def broadcast_parameters(model: nn.Module, env: DistEnv) -> None:
    """Every process starts from rank 0's weights."""
    if env.world <= 1:
        return
    for t in list(model.parameters()) + list(model.buffers()):
        dist.broadcast(t.data, src=0)


def pick_device(name: str, env: DistEnv) -> torch.device:
    """``auto``: the local GPU when CUDA is available, else the CPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("train.device: 'cuda' requested but CUDA is not available")
        return torch.device("cuda", env.local_rank)
    if name != "cpu":
        raise ValueError(f"train.device: expected 'auto', 'cpu' or 'cuda', got {name!r}")
    return torch.device("cpu")


def git_commit() -> str | None:
    """The commit of the source tree, when it is a git checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def lr_at(step: int, cfg: Config) -> float:
    """Linear warm-up then cosine decay to 10 % of ``train.lr``."""
    t = cfg.train
    if step < t.warmup_steps:
        return t.lr * (step + 1) / t.warmup_steps
    frac = (step - t.warmup_steps) / max(1, t.steps - t.warmup_steps)
    return t.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, frac))))


def _horizon_arg(cfg: Config) -> float | tuple[float, float] | str:
    """The sampler's horizon argument of ``train.horizon`` (checked by ``Config.validate``)."""
    h = cfg.train.horizon
    if h == "label":
        return "label"
    if h == "uniform":
        return (cfg.model.t_min, cfg.model.t_max)
    return float(h)


def make_dataset(cfg: Config) -> tuple[DemoDataset, NormStats, ChunkSampler]:
    """The demonstrations, their statistics and the chunk sampler of a config."""
    if not cfg.train.data:
        raise ValueError("train.data: no demonstration files given (a list of HDF5 paths)")
    ds = DemoDataset(
        cfg.train.data,
        state_keys=cfg.train.state_keys,
        image_keys=cfg.train.image_keys,
        filter_key=cfg.train.filter_key,
    )
    if ds.action_dim != cfg.model.action_dim:
        raise ValueError(
            f"model.action_dim={cfg.model.action_dim} but the data has {ds.action_dim}-D actions"
        )
    if ds.state_dim != cfg.model.state_dim:
        raise ValueError(
            f"model.state_dim={cfg.model.state_dim} but the data has a {ds.state_dim}-D state"
        )
    stats = NormStats.from_dataset(ds)
    sampler = ChunkSampler(
        ds,
        stats,
        num_knots=cfg.model.num_knots,
        horizon=_horizon_arg(cfg),  # type: ignore[arg-type]
        t_min=cfg.model.t_min,
        t_max=cfg.model.t_max,
        label_tol=cfg.train.label_tol,
        seed=cfg.train.seed,
    )
    return ds, stats, sampler


class PrecomputedBatches:
    """Training batches drawn from tensors built once: every sample of a deterministic
    :class:`ChunkSampler` (fixed horizon or elastic labels, no images) is resampled to its
    knots up front, and every instruction embedded once, so a training step indexes tensors
    instead of running the per-sample spline, the collate and the language encoder.

    Each epoch is a fresh permutation of all samples (seeded with ``seed + epoch``); the last
    partial batch is dropped when there is at least one full batch. Yields the dict of
    :func:`elasticflow.training.chunks.collate` plus ``"tokens"`` ``[B, L, dim]`` and ``"mask"``
    ``[B, L]``.
    """

    def __init__(
        self,
        sampler: ChunkSampler,
        language: LanguageEncoder,
        batch_size: int,
        seed: int,
        start_epoch: int = 0,
    ) -> None:
        n = len(sampler)
        samples = [sampler[i] for i in range(n)]
        batch = collate(samples)
        self.state: torch.Tensor = batch["state"]
        self.actions: torch.Tensor = batch["actions"]
        self.horizon: torch.Tensor = batch["horizon"]
        texts = sorted(set(batch["instruction"]))
        index = {text: i for i, text in enumerate(texts)}
        self.instructions: list[str] = list(batch["instruction"])
        self.instruction_id = torch.tensor([index[s] for s in self.instructions])
        self.tokens, self.mask = language.encode(texts)
        self.batch_size = batch_size
        self.seed = seed
        self.epoch = start_epoch

    def __len__(self) -> int:
        return int(self.state.shape[0])

    def __iter__(self) -> Iterator[dict[str, Any]]:
        n = len(self)
        bs = min(self.batch_size, n)
        while True:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            perm = torch.randperm(n, generator=g)
            for lo in range(0, n - bs + 1, bs):
                idx = perm[lo : lo + bs]
                ids = self.instruction_id[idx]
                yield {
                    "state": self.state[idx],
                    "actions": self.actions[idx],
                    "horizon": self.horizon[idx],
                    "instruction": [self.instructions[int(i)] for i in idx],
                    "tokens": self.tokens[ids],
                    "mask": self.mask[ids],
                }
            self.epoch += 1


def _batches(
    sampler: ChunkSampler,
    cfg: Config,
    env: DistEnv,
    start_epoch: int,
    language: LanguageEncoder | None = None,
) -> Iterator[dict[str, Any]]:
    precomputable = sampler.mode in ("label", "fixed") and not cfg.train.image_keys
    if language is not None and env.world == 1 and cfg.train.num_workers == 0 and precomputable:
        yield from PrecomputedBatches(
            sampler, language, cfg.train.batch_size, cfg.train.seed, start_epoch
        )
        return
    dsampler: torch.utils.data.Sampler[int]
    if env.world > 1:
        dsampler = torch.utils.data.distributed.DistributedSampler(
            sampler, num_replicas=env.world, rank=env.rank, shuffle=True, seed=cfg.train.seed
        )
    else:
        g = torch.Generator().manual_seed(cfg.train.seed + start_epoch)
        dsampler = torch.utils.data.RandomSampler(sampler, generator=g)
    loader = torch.utils.data.DataLoader(
        sampler,
        batch_size=cfg.train.batch_size,
        sampler=dsampler,
        drop_last=len(sampler) >= cfg.train.batch_size * env.world,
        collate_fn=collate,
        num_workers=cfg.train.num_workers,
    )
    epoch = start_epoch
    while True:
        if isinstance(dsampler, torch.utils.data.distributed.DistributedSampler):
            dsampler.set_epoch(epoch)
        yield from loader
        epoch += 1


@dataclass
class TrainResult:
    """What :func:`train` returns: the trained module, its EMA, and where things were written."""

    model: PolicyBase
    ema: PolicyBase
    checkpoint: Path | None
    steps: int
    final_loss: float
    seconds: float


def _auto_resume_path(out: Path) -> Path:
    """``out/last``, or the newest ``out/ckpt_<step>`` when ``last`` is missing (a run killed
    while it replaced ``last``)."""
    last = out / "last"
    if last.exists():
        return last
    steps = sorted(out.glob("ckpt_*/config.json"))
    if steps:
        return steps[-1].parent
    raise FileNotFoundError(f"resume: no checkpoint in {out} (neither last/ nor ckpt_*/)")


#: What a training run writes in ``train.out_dir`` (and ``overwrite`` removes).
RUN_FILES = ("config.yaml", "log.csv")


def _run_contents(out: Path) -> list[Path]:
    """The files and checkpoint folders of an earlier run in ``out``."""
    if not out.is_dir():
        return []
    found = [out / n for n in RUN_FILES if (out / n).exists()]
    found += sorted(p for p in out.iterdir() if p.is_dir() and
                    (p.name == "last" or p.name.startswith("ckpt_")))  # fmt: skip
    return found


def check_out_dir(out: Path, resume: str | Path | None, overwrite: bool) -> None:
    """Before any work: ``out`` must be a folder we can write, and must not hold an earlier run
    unless it is resumed (``resume``) or replaced (``overwrite``)."""
    from elasticflow.outputs import check_output

    if resume is not None and overwrite:
        raise ValueError("--overwrite: cannot be combined with --resume")
    if out.exists() and not out.is_dir():
        raise ValueError(f"train.out_dir: {out} exists and is not a folder")
    check_output("train.out_dir", out, folder=True)
    earlier = _run_contents(out)
    if earlier and resume is None and not overwrite:
        names = ", ".join(p.name + ("/" if p.is_dir() else "") for p in earlier[:4])
        raise FileExistsError(
            f"train.out_dir: {out} already holds a run ({names}); pass --resume to continue it,"
            " --overwrite to replace it, or choose another train.out_dir"
        )


@dataclass
class _Run:
    """What the steps of one training run share: the process, the data, the networks, the
    optimiser, and the counters (``step``; seconds trained before a resume and the loop's start
    ``t0``, both from ``time.monotonic``)."""

    cfg: Config
    env: DistEnv
    device: torch.device
    ds: DemoDataset
    stats: NormStats
    sampler: ChunkSampler
    language: LanguageEncoder
    model: PolicyBase
    net: nn.Module  # the (optionally compiled) network the loss calls
    objective: Objective
    params: list[nn.Parameter]
    opt: torch.optim.AdamW
    ema: EMA
    out: Path
    fold: bool  # folded guidance: the loss also needs the conditioned and null contexts
    step: int = 0
    trained_before: float = 0.0
    t0: float = 0.0
    gen: torch.Generator = field(init=False)  # the per-step draws, seeded after a resume


@dataclass
class _RunLog:
    """The open ``log.csv`` of the main process and its CSV writer."""

    file: typing.TextIO
    writer: Any


def _prepare_out_dir(out: Path, resume: str | Path | None, overwrite: bool) -> None:
    """Checks ``out`` (:func:`check_out_dir`) and, with ``overwrite``, removes the earlier run."""
    check_out_dir(out, resume, overwrite)
    if overwrite:
        import shutil

        for old in _run_contents(out):
            shutil.rmtree(old) if old.is_dir() else old.unlink()


def _seed_process(cfg: Config, env: DistEnv) -> None:
    """Sets the thread count and seeds Python, NumPy (per rank) and torch (the same on every
    rank, so every rank initialises the same weights)."""
    t = cfg.train
    torch.set_num_threads(t.threads if t.threads > 0 else max(1, os.cpu_count() or 1))
    random.seed(t.seed + env.rank)
    np.random.seed(t.seed + env.rank)
    torch.manual_seed(t.seed)  # identical init on every rank


def _build_run(cfg: Config, env: DistEnv, device: torch.device) -> _Run:
    """The dataset, language encoder, network (on ``device``), objective, AdamW and EMA."""
    t = cfg.train
    ds, stats, sampler = make_dataset(cfg)
    language = make_language_encoder(cfg.model.language_encoder)
    model = build_policy(cfg, language).to(device)
    objective = Objective(cfg.objective)
    # The loss calls the (optionally compiled) network; checkpoints and the EMA use the module.
    net: nn.Module = torch.compile(model) if t.compile else model  # type: ignore[assignment]
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=t.lr, weight_decay=t.weight_decay, betas=(0.9, 0.99))
    ema = EMA(model, t.ema_decay)
    fold = cfg.objective.kind == "imf" or (
        cfg.objective.guidance == "folded" and cfg.objective.kind == "meanflow"
    )
    return _Run(cfg, env, device, ds, stats, sampler, language, model, net, objective, params,
                opt, ema, Path(t.out_dir), fold)  # fmt: skip


def _resume_from(run: _Run, resume: str | Path) -> None:
    """Loads the weights, EMA, optimiser, step and training time of a training checkpoint
    (``"auto"``: the run directory's newest), and its torch RNG state in one process."""
    ck_path = _auto_resume_path(run.out) if str(resume) == "auto" else Path(resume)
    ck = load_checkpoint(ck_path)
    if "optimizer" not in ck:
        raise ValueError(
            f"resume: {ck_path} holds a policy but no training state "
            "(training_state.safetensors); resume from a training checkpoint"
        )
    run.model.load_state_dict(ck["model"])
    run.ema.model.load_state_dict(ck["ema"])
    run.opt.load_state_dict(ck["optimizer"])
    run.step = int(ck["step"])
    run.trained_before = float(ck.get("train_seconds", 0.0))
    if run.env.world == 1 and "torch" in ck.get("rng", {}):
        torch.set_rng_state(ck["rng"]["torch"])


def _open_log(run: _Run, resume: str | Path | None) -> _RunLog:
    """Writes ``config.yaml`` and opens ``log.csv`` (appended to on a resume that has one; a new
    file starts with the header row)."""
    out = run.out
    out.mkdir(parents=True, exist_ok=True)
    import yaml

    (out / "config.yaml").write_text(yaml.safe_dump(run.cfg.to_dict(), sort_keys=False))
    new = not (out / "log.csv").exists() or resume is None
    log_file = open(out / "log.csv", "w" if new else "a", newline="")
    writer = csv.writer(log_file)
    if new:
        writer.writerow(["step", "loss", "mse", "horizon_loss", "lr", "steps_per_s", "time_s"])
    return _RunLog(log_file, writer)


def _checkpoint_info(run: _Run, at: int) -> dict[str, Any]:
    """The checkpoint record at step ``at`` (config.json's fields)."""
    return {
        "config": run.cfg.to_dict(),
        "step": at,
        "norm_stats": run.stats.to_dict(),
        "control_hz": float(run.ds.control_hz),
        "instructions": list(run.ds.instructions),
        "language_encoder": run.language.name,
        "weights": "ema",
        "parameters": run.model.num_parameters(),
        "train_seconds": run.trained_before + time.monotonic() - run.t0,
        "commit": git_commit(),
    }


def _save_training_checkpoint(run: _Run, at: int) -> Path:
    """Writes ``ckpt_<at>/`` and ``last/`` (record, weights, EMA, optimiser, RNG); returns the
    former."""
    state = dict(
        _checkpoint_info(run, at),
        model=run.model.state_dict(),
        ema=run.ema.model.state_dict(),
        optimizer=run.opt.state_dict(),
        rng={"torch": torch.get_rng_state()},
    )
    path = run.out / f"ckpt_{at:07d}"
    save_checkpoint(path, state)
    save_checkpoint(run.out / "last", state)
    return path


def _step_inputs(
    run: _Run, batch: dict[str, Any]
) -> tuple[torch.Tensor, torch.Tensor, Context, GuidanceContext | None]:
    """A batch on the device as the loss takes it: target knots ``x`` ``[B, K, D]``, horizons
    ``[B]`` (s), the training context (language dropped with ``objective.p_drop``), and the
    folded-guidance contexts when the objective needs them."""
    device, model = run.device, run.model
    state = batch["state"].to(device)
    x = batch["actions"].to(device)
    horizon = batch["horizon"].to(device)
    images = batch.get("images")
    images = images.to(device) if images is not None else None
    if "tokens" in batch:
        tokens, mask = batch["tokens"].to(device), batch["mask"].to(device)
    else:
        tokens, mask = run.language.encode(batch["instruction"])
        tokens, mask = tokens.to(device), mask.to(device)
    b = x.shape[0]
    drop = torch.rand(b, generator=run.gen, device=device) < run.cfg.objective.p_drop
    ctx = model.encode_context(state, tokens, mask, images, drop_language=drop)
    guidance = None
    if run.fold:
        guidance = GuidanceContext(
            cond=model.encode_context(state, tokens, mask, images),
            null=model.encode_context(
                state, tokens, mask, images, drop_language=torch.ones_like(drop)
            ),
            dropped=drop,
        )
    return x, horizon, ctx, guidance


def _train_step(
    run: _Run, batch: dict[str, Any], sync: bool
) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
    """One optimisation step at ``run.step`` (learning rate, loss, backward, gradient
    all-reduce, clipping, AdamW, EMA); returns the loss, the horizon loss and the metrics."""
    cfg, t = run.cfg, run.cfg.train
    x, horizon, ctx, guidance = _step_inputs(run, batch)
    for g in run.opt.param_groups:
        g["lr"] = lr_at(run.step, cfg)
    loss, metrics = run.objective.loss(run.net, x, horizon, ctx, guidance, generator=run.gen)
    h_loss = torch.zeros((), device=run.device)
    if t.horizon == "label" and t.horizon_loss_weight > 0:
        pred = run.model.predict_horizon(ctx)
        h_loss = (((pred - horizon) / cfg.model.t_max) ** 2).mean()
    total = loss + t.horizon_loss_weight * h_loss
    if not torch.isfinite(total):
        raise FloatingPointError(
            f"loss became {float(total)} at step {run.step}; lower train.lr or raise "
            "train.grad_clip (the last checkpoint is intact)"
        )
    run.opt.zero_grad(set_to_none=True)
    total.backward()  # type: ignore[no-untyped-call]
    if sync:
        sync_gradients(run.model, run.env)
    if t.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(run.params, t.grad_clip)
    run.opt.step()
    run.ema.update(run.model)
    return loss, h_loss, metrics


def _log_row(
    run: _Run,
    log: _RunLog,
    loss_value: float,
    metrics: dict[str, float],
    h_loss: torch.Tensor,
    rate: float,
    now: float,
) -> None:
    """Appends ``log.csv``'s row for the step just taken (``rate`` in steps/s, ``now`` from
    ``time.monotonic``) and flushes it."""
    step = run.step
    h_value = float(h_loss.detach())
    log.writer.writerow(
        [step, f"{loss_value:.6g}", f"{metrics['mse']:.6g}", f"{h_value:.6g}",
         f"{lr_at(step - 1, run.cfg):.3g}", f"{rate:.3f}", f"{now - run.t0:.1f}"]
    )  # fmt: skip
    log.file.flush()


def _progress_bar(run: _Run) -> Any:
    """A tqdm bar over ``train.steps`` starting at ``run.step``."""
    from tqdm import tqdm

    t = run.cfg.train
    return tqdm(total=t.steps, initial=run.step, desc="train", unit="step", dynamic_ncols=True)


def _train_loop(
    run: _Run, batches: Iterator[dict[str, Any]], log: _RunLog | None, bar: Any, sync: bool
) -> tuple[Path | None, float]:
    """Steps from ``run.step`` to ``train.steps``, logging every ``log_every`` and writing a
    checkpoint every ``ckpt_every`` steps (and at the end); returns the last checkpoint written
    and the last loss."""
    t = run.cfg.train
    window_t, window_steps = run.t0, 0
    last_ckpt: Path | None = None
    loss_value = float("nan")
    run.model.train()
    while run.step < t.steps:
        loss, h_loss, metrics = _train_step(run, next(batches), sync)
        run.step += 1
        step = run.step
        window_steps += 1
        loss_value = float(loss.detach())
        if bar is not None:
            bar.update(1)
        if run.env.main and (step % t.log_every == 0 or step == t.steps):
            now = time.monotonic()
            rate = window_steps / max(now - window_t, 1e-9)
            window_t, window_steps = now, 0
            assert log is not None
            _log_row(run, log, loss_value, metrics, h_loss, rate, now)
            if bar is not None:
                bar.set_postfix(loss=f"{loss_value:.4g}", steps_s=f"{rate:.2f}")
        if run.env.main and (step % t.ckpt_every == 0 or step == t.steps):
            last_ckpt = _save_training_checkpoint(run, step)
    return last_ckpt, loss_value


def _result(run: _Run, last_ckpt: Path | None, loss_value: float) -> TrainResult:
    """The :class:`TrainResult`, the networks carrying the final checkpoint record."""
    ema_model = typing.cast(PolicyBase, run.ema.model)
    record = _checkpoint_info(run, run.step)
    run.model.checkpoint_info = dict(record, weights="raw")
    ema_model.checkpoint_info = record
    seconds = time.monotonic() - run.t0
    return TrainResult(run.model, ema_model, last_ckpt, run.step, loss_value, seconds)


def train(
    cfg: Config,
    resume: str | Path | None = None,
    progress: bool = True,
    sync: bool = True,
    overwrite: bool = False,
) -> TrainResult:
    """Trains the policy of ``cfg``; returns the model and the last checkpoint written.

    ``resume``: a checkpoint folder (or the run directory's ``last`` when ``"auto"``).
    ``overwrite``: replace an earlier run in ``train.out_dir`` (its ``config.yaml``,
    ``log.csv``, ``last/`` and ``ckpt_*/``; nothing else there is touched). Without either, a
    folder that holds a run is an error (``FileExistsError``) before any work.
    ``sync=False`` skips the gradient all-reduce (only for testing that it matters).
    """
    cfg.validate()
    t = cfg.train
    env = init_distributed("cuda" if pick_device(t.device, DistEnv()).type == "cuda" else "cpu")
    if env.main:
        _prepare_out_dir(Path(t.out_dir), resume, overwrite)
    device = pick_device(t.device, env)
    _seed_process(cfg, env)
    run = _build_run(cfg, env, device)
    if resume is not None:
        _resume_from(run, resume)
    broadcast_parameters(run.model, env)
    run.gen = torch.Generator(device=device).manual_seed(t.seed * 1000 + env.rank + run.step)
    log = _open_log(run, resume) if env.main else None
    batches = _batches(run.sampler, cfg, env, start_epoch=run.step, language=run.language)
    bar = _progress_bar(run) if progress and env.main else None
    run.t0 = time.monotonic()
    last_ckpt, loss_value = _train_loop(run, batches, log, bar, sync)
    if bar is not None:
        bar.close()
    if log is not None:
        log.file.close()
    if env.world > 1:
        dist.barrier()
    return _result(run, last_ckpt, loss_value)


def main(argv: list[str] | None = None) -> int:
    """``elasticflow train`` entry point."""
    import argparse

    from elasticflow.config import load_config

    p = argparse.ArgumentParser(
        prog="elasticflow train",
        description="Train an ElasticFlow policy (or a baseline) on HDF5 demonstrations.",
    )
    p.add_argument("--config", required=True, help="YAML file or built-in config name")
    p.add_argument(
        "--resume",
        nargs="?",
        const="auto",
        default=None,
        help="continue from a checkpoint folder (default: <train.out_dir>/last)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an earlier run in train.out_dir (its checkpoints, log.csv, config.yaml)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("overrides", nargs="*", help="section.key=value, e.g. train.steps=100")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
        result = train(
            cfg, resume=args.resume, progress=not args.no_progress, overwrite=args.overwrite
        )
    except (ValueError, OSError, FloatingPointError) as e:
        print(f"elasticflow train: error: {e}", file=sys.stderr)
        return 2
    if result.checkpoint is not None:
        print(
            f"trained {result.steps} steps in {result.seconds:.1f} s, final loss "
            f"{result.final_loss:.4g}; checkpoint {result.checkpoint}"
        )
    return 0
