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

import contextlib
import copy
import csv
import dataclasses
import fcntl
import json
import math
import os
import random
import re
import shutil
import signal
import stat
import subprocess
import sys
import threading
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
from elasticflow.modeling.checkpoint import load_weights, save_checkpoint
from elasticflow.modeling.language import LanguageEncoder, make_language_encoder
from elasticflow.modeling.loading import build_policy, read_checkpoint
from elasticflow.modeling.normalization import NormStats
from elasticflow.modeling.objectives import GuidanceContext, Objective
from elasticflow.outputs import (
    MARKER_FILE,
    OutputError,
    check_output,
    owned_kind,
    write_marker,
    write_output,
    writing,
)
from elasticflow.training.cameras import data_camera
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
        raise ValueError(
            "train.data: no demonstrations given (HDF5 files or LeRobot v3.0 dataset folders)"
        )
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
        head_labels=cfg.train.head_labels,
    )
    return ds, stats, sampler


class PrecomputedBatches:
    """Training batches drawn from tensors built once, for a :class:`ChunkSampler`: every
    instruction is embedded once and the states (and camera frames, uint8) are stacked up
    front, so a training step indexes tensors instead of running the per-sample path, the
    collate and the language encoder.

    - Fixed horizon or elastic labels: every sample's knots are computed up front.
    - Uniform horizons: each batch draws its horizons (a generator seeded with ``(seed,
      epoch)``) and resamples its knots in one Rust call (:meth:`ChunkSampler.knots_batch`).

    Each epoch is a fresh permutation of all samples (seeded with ``seed + epoch``); the last
    partial batch is dropped when there is at least one full batch. Yields the dict of
    :func:`elasticflow.training.chunks.collate` plus ``"tokens"`` ``[B, L, dim]`` and ``"mask"``
    ``[B, L]`` (and ``"horizon_label"`` ``[B]`` seconds with ``head_labels``, ``"images"``
    ``[B, V, C, H, W]`` uint8 with image keys).
    """

    def __init__(
        self,
        sampler: ChunkSampler,
        language: LanguageEncoder,
        batch_size: int,
        seed: int,
        start_epoch: int = 0,
    ) -> None:
        self.sampler = sampler
        self.uniform = sampler.mode == "uniform"
        self.actions: torch.Tensor | None = None
        self.horizon: torch.Tensor | None = None
        self.labels: torch.Tensor | None = None  # the head's targets, with head_labels
        self.images: torch.Tensor | None = None  # [N, V, C, H, W] uint8, with image keys
        if sampler.ds.image_keys and sampler.ds.load_images:
            self.images = torch.from_numpy(sampler.images())
        if sampler.head_labels:
            self.labels = torch.from_numpy(sampler.horizon_labels())
        if self.uniform:
            self.state = torch.from_numpy(sampler.states())
            self.instructions: list[str] = sampler.instructions()
        else:
            batch = collate([_without_images(sampler[i]) for i in range(len(sampler))])
            self.state = batch["state"]
            self.actions, self.horizon = batch["actions"], batch["horizon"]
            self.instructions = list(batch["instruction"])
        texts = sorted(set(self.instructions))
        index = {text: i for i, text in enumerate(texts)}
        self.instruction_id = torch.tensor([index[s] for s in self.instructions])
        self.tokens, self.mask = language.encode(texts)
        self.batch_size = batch_size
        self.seed = seed
        self.epoch = start_epoch

    def __len__(self) -> int:
        return int(self.state.shape[0])

    def _chunks(self, idx: torch.Tensor, rng: np.random.Generator) -> tuple[torch.Tensor, ...]:
        """The knots ``[B, K, D]`` and horizons ``[B]`` (s) of samples ``idx``."""
        if self.actions is not None and self.horizon is not None:
            return self.actions[idx], self.horizon[idx]
        horizons = self.sampler.draw_horizons(rng, int(idx.numel()))
        knots = self.sampler.knots_batch(idx.numpy(), horizons)
        return torch.from_numpy(knots), torch.from_numpy(horizons)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        n = len(self)
        bs = min(self.batch_size, n)
        while True:
            g = torch.Generator().manual_seed(self.seed + self.epoch)
            perm = torch.randperm(n, generator=g)
            rng = np.random.default_rng([self.seed, self.epoch])
            for lo in range(0, n - bs + 1, bs):
                idx = perm[lo : lo + bs]
                ids = self.instruction_id[idx]
                actions, horizon = self._chunks(idx, rng)
                batch = {
                    "state": self.state[idx],
                    "actions": actions,
                    "horizon": horizon,
                    "instruction": [self.instructions[int(i)] for i in idx],
                    "tokens": self.tokens[ids],
                    "mask": self.mask[ids],
                }
                if self.labels is not None:
                    batch["horizon_label"] = self.labels[idx]
                if self.images is not None:
                    batch["images"] = self.images[idx]
                yield batch
            self.epoch += 1


def _without_images(sample: dict[str, Any]) -> dict[str, Any]:
    """A sample less its frames (:class:`PrecomputedBatches` stacks them once, separately)."""
    sample.pop("images", None)
    return sample


def _batches(
    sampler: ChunkSampler,
    cfg: Config,
    env: DistEnv,
    start_epoch: int,
    language: LanguageEncoder | None = None,
) -> Iterator[dict[str, Any]]:
    if language is not None and env.world == 1 and cfg.train.num_workers == 0:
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
    complete: bool = False  # resumed at train.steps: nothing was trained or written


def _auto_resume_path(out: Path) -> Path:
    """``out/last``, or the newest ``out/ckpt_<step>`` when ``last`` is missing (a run killed
    while it replaced ``last``)."""
    last = out / "last"
    if last.is_dir() and not last.is_symlink():
        return last
    steps = sorted(
        (int(p.name[5:]), p)
        for p in (out.iterdir() if out.is_dir() else [])
        if _CKPT_NAME.fullmatch(p.name) and (p / "config.json").is_file()
    )
    if steps:
        return steps[-1][1]
    raise FileNotFoundError(f"resume: no checkpoint in {out} (neither last/ nor ckpt_*/)")


#: What a training run writes in ``train.out_dir`` besides its checkpoint folders ``last/`` and
#: ``ckpt_<step>/`` (and what ``--overwrite`` removes, once each is recognised as ours).
RUN_FILES = ("config.yaml", "log.csv")
#: The lock a run holds on its folder (``fcntl.flock``) while it trains.
LOCK_FILE = ".elasticflow.lock"
_CKPT_NAME = re.compile(r"ckpt_\d+")
#: The files a checkpoint folder of this project holds (modeling/checkpoint.py).
_CKPT_FILES = frozenset({"model.safetensors", "config.json", "training_state.safetensors",
                         "training_state.json", MARKER_FILE})  # fmt: skip
#: Temporaries a killed run leaves (checkpoint folders written next to their target, outputs'
#: tempfile names, ``check_output``'s probe): ours by name inside a run folder.
_TEMP_NAME = re.compile(
    r"\.(last|ckpt_\d+|config\.yaml|log\.csv)\..+\.(tmp|old)|\.elasticflow-probe-.+"
)
_LOG_HEADER = ["step", "loss", "mse", "horizon_loss", "lr", "steps_per_s", "time_s"]
_MAX_META_BYTES = 16 << 20


def _is_run_name(name: str) -> bool:
    """Whether ``name`` is one a run writes (or keeps) at the top of its folder."""
    return (name in RUN_FILES or name == "last" or name in (LOCK_FILE, MARKER_FILE)
            or _CKPT_NAME.fullmatch(name) is not None)  # fmt: skip


def _head(p: Path, n: int) -> bytes:
    with open(p, "rb") as f:
        return f.read(n)


def _not_checkpoint(p: Path) -> str | None:
    """Why folder ``p`` is not a checkpoint this project wrote (None when it is one): only
    checkpoint files, no links, a ``config.json`` whose ``format`` is an ElasticFlow one."""
    if not p.is_dir():
        return "is not a folder"
    for e in sorted(p.iterdir()):
        if e.is_symlink() or not e.is_file() or e.name not in _CKPT_FILES:
            return f"holds {e.name!r}, which is not a checkpoint file"
    cfg = p / "config.json"
    if not cfg.is_file() or cfg.stat().st_size > _MAX_META_BYTES:
        return "holds no checkpoint config.json"
    try:
        fmt = json.loads(cfg.read_text(encoding="utf-8")).get("format", "")
    except (ValueError, AttributeError, RecursionError):
        fmt = ""
    if not (isinstance(fmt, str) and fmt.startswith("elasticflow-checkpoint-")):
        return "has a config.json that is not an ElasticFlow checkpoint's"
    return None


def _not_ours(p: Path) -> str | None:
    """Why the entry ``p`` (at a run name) is not what a run wrote there; None when it is."""
    try:
        if p.is_symlink():
            return "is a symbolic link (never followed)"
        if p.name in (LOCK_FILE, MARKER_FILE):
            return None if p.is_file() else "is not a regular file"
        if p.name in RUN_FILES:
            if not p.is_file():
                return "is not a regular file"
            head = _head(p, 64)
            if p.name == "log.csv" and not head.startswith(b"step,loss,"):
                return "is not a training log (its first line is not step,loss,...)"
            if p.name == "config.yaml" and not head.startswith(b"model:\n"):
                return "is not a config this project wrote"
            return None
        return _not_checkpoint(p)
    except OSError as e:
        return f"cannot be read ({(e.strerror or str(e)).lower()})"


@dataclass
class RunFolder:
    """What ``train.out_dir`` holds, sorted before anything is removed: ``runs`` (the run
    files and checkpoint folders of an earlier run, recognised as ours), ``temps`` (stale
    temporaries of a killed run, ours by name), ``foreign`` (entries at a run's names that it
    did not write: a link, a folder named ``log.csv``, a ``ckpt_<n>/`` holding other files;
    with the reason) and ``other`` (the user's files, never touched)."""

    path: Path
    kind: str | None = None  # the folder's marker (``"run"``), None without one
    runs: list[Path] = field(default_factory=list)
    temps: list[Path] = field(default_factory=list)
    foreign: list[tuple[Path, str]] = field(default_factory=list)
    other: list[Path] = field(default_factory=list)

    @classmethod
    def scan(cls, out: Path) -> RunFolder:
        """Sorts every entry of ``out`` (nothing when it does not exist)."""
        rf = cls(out, owned_kind(out))
        for p in sorted(out.iterdir()) if out.is_dir() else []:
            if _TEMP_NAME.fullmatch(p.name) and not p.is_symlink():
                rf.temps.append(p)
            elif not _is_run_name(p.name):
                rf.other.append(p)
            elif (why := _not_ours(p)) is not None:
                rf.foreign.append((p, why))
            elif p.name not in (LOCK_FILE, MARKER_FILE):
                rf.runs.append(p)
        return rf


def check_out_dir(out: Path, resume: str | Path | None, overwrite: bool) -> RunFolder:
    """Before any work, and writing nothing: ``out`` must be a folder we can write, whose
    entries at a run's names are all ours (no links; see :class:`RunFolder`), holding no
    earlier run unless it is resumed (``resume``) or replaced (``overwrite``). ``overwrite``
    of a folder without the run marker needs it to hold only recognisable run files (a run
    from before the marker existed): the user's files there would say it is not a run folder.
    """
    if resume is not None and overwrite:
        raise ValueError("--overwrite: cannot be combined with --resume")
    if out.exists() and not out.is_dir():
        raise ValueError(f"train.out_dir: {out} exists and is not a folder")
    check_output("train.out_dir", out, folder=True)
    rf = RunFolder.scan(out)
    if rf.kind not in (None, "run"):
        raise ValueError(f"train.out_dir: {out} is an ElasticFlow {rf.kind} folder, not a run's")
    if rf.foreign:
        p, why = rf.foreign[0]
        raise ValueError(
            f"train.out_dir: {p} {why}, so it is not a run file of this project; nothing was "
            "changed: move it away or choose another train.out_dir"
        )
    if rf.runs and resume is None and not overwrite:
        names = ", ".join(p.name + ("/" if p.is_dir() else "") for p in rf.runs[:4])
        raise FileExistsError(
            f"train.out_dir: {out} already holds a run ({names}); pass --resume to continue it,"
            " --overwrite to replace it, or choose another train.out_dir"
        )
    if overwrite and rf.kind is None and rf.other:
        raise ValueError(
            f"--overwrite: {out} is not marked as a run folder ({MARKER_FILE}) and holds "
            f"{rf.other[0].name!r}, which no run writes; nothing was removed: choose another "
            "train.out_dir"
        )
    return rf


def _lock_or_refuse(fd: int, out: Path) -> None:
    """Takes the exclusive lock of the open lock file ``fd``, or raises ValueError naming the
    process that holds it (the pid it wrote)."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
        raise ValueError(
            f"train.out_dir: {out} is in use by another training run (pid {holder}); "
            "wait for it to end, or choose another train.out_dir"
        ) from None


class RunLock:
    """An exclusive ``fcntl.flock`` on ``out/.elasticflow.lock``, held while a run trains: a
    second run into the same folder is refused with one line (the lock ends with the process,
    so a killed run never leaves it held)."""

    def __init__(self, out: Path) -> None:
        self.path = out / LOCK_FILE
        with writing("train.out_dir", out):
            out.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise ValueError(f"train.out_dir: {self.path} is not a regular file")
            _lock_or_refuse(fd, out)
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except BaseException:
            os.close(fd)
            raise
        self.fd: int | None = fd

    @staticmethod
    def refuse_if_held(out: Path) -> None:
        """Refuses ``out`` while another process holds its lock, creating nothing: a second
        run must not read the checkpoints a live run is replacing (its ``last/`` is swapped on
        each save). Call it before this process takes the lock (a ``flock`` taken twice by one
        process through two opens conflicts with itself)."""
        path = out / LOCK_FILE
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
        except OSError:
            return  # no lock file (or not a plain one): RunLock will say what is wrong
        try:
            _lock_or_refuse(fd, out)
        except OSError:
            pass
        finally:
            os.close(fd)

    def release(self) -> None:
        """Unlocks (closing the file releases the lock)."""
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _remove(p: Path) -> None:
    """Removes a run entry or temporary: a real folder as a tree (links inside are unlinked,
    never followed), anything else as one name."""
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    else:
        p.unlink(missing_ok=True)


def _prepare_out_dir(out: Path, resume: str | Path | None, overwrite: bool) -> None:
    """Under the run's lock: checks ``out`` again (:func:`check_out_dir`), removes the earlier
    run with ``overwrite`` (only what was recognised as ours, all of it checked first), marks
    the folder as a run's and removes the stale temporaries of a killed run."""
    rf = check_out_dir(out, resume, overwrite)
    with writing("train.out_dir", out):
        for p in (rf.runs if overwrite else []) + rf.temps:
            _remove(p)
        if rf.kind is None:
            write_marker(out, "run")


@contextlib.contextmanager
def _interrupt_deferred() -> Iterator[None]:
    """Runs a checkpoint save to its end through a Ctrl-C: the interrupt is raised when the
    save is complete (a second Ctrl-C stops it at once; the save then removes its temporary,
    and the checkpoints before it are untouched). Only the main thread can handle signals."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        if pending:
            raise KeyboardInterrupt
        pending.append(signum)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)
    if pending:
        raise KeyboardInterrupt


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`train`: ``step`` reached, ``checkpoint`` the last complete one
    (None when none was written)."""

    def __init__(self, step: int, checkpoint: Path | None) -> None:
        super().__init__(step, checkpoint)
        self.step = step
        self.checkpoint = checkpoint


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
    camera: dict[str, Any] | None  # the render settings the frames were recorded with
    step: int = 0
    trained_before: float = 0.0
    t0: float = 0.0
    last_ckpt: Path | None = None  # the last complete checkpoint (written or resumed)
    gen: torch.Generator = field(init=False)  # the per-step draws, seeded after a resume


@dataclass
class _RunLog:
    """The open ``log.csv`` of the main process and its CSV writer."""

    file: typing.TextIO
    writer: Any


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
    return _Run(
        cfg,
        env,
        device,
        ds,
        stats,
        sampler,
        language,
        model,
        net,
        objective,
        params,
        opt,
        ema,
        Path(t.out_dir),
        fold,
        data_camera(cfg),
    )


def _check_same_config(cfg: Config, saved: dict[str, Any], where: Path) -> None:
    """Refuses a checkpoint trained with another network: every ``model`` field, and the
    objective's ``kind`` and ``prediction`` (what the network's output means), must be the
    same; the error names each field that differs."""
    mine = cfg.to_dict()
    diffs = []
    for section, keys in (("model", list(mine["model"])), ("objective", ["kind", "prediction"])):
        theirs = saved.get(section)
        theirs = theirs if isinstance(theirs, dict) else {}
        for k in keys:
            if k in theirs and theirs[k] != mine[section][k]:
                diffs.append(f"{section}.{k} = {theirs[k]!r} there, {mine[section][k]!r} here")
    if diffs:
        more = f" and {len(diffs) - 4} more" if len(diffs) > 4 else ""
        raise ValueError(
            f"resume: {where} was trained with another config ({'; '.join(diffs[:4])}{more}); "
            "resume with the config it was trained with, or start a new train.out_dir"
        )


def _plain_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _load_optimizer(run: _Run, state: dict[str, Any], where: str) -> None:
    """Loads AdamW's state after checking it fits this model: as many parameter groups and
    parameters, every moment tensor of its parameter's shape and finite, every
    hyper-parameter a finite number (or a flag)."""
    groups, slots = state.get("param_groups"), state.get("state")
    mine = run.opt.param_groups
    if not isinstance(groups, list) or len(groups) != len(mine) or not isinstance(slots, dict):
        raise ValueError(f"resume: {where}: the optimiser state has another layout")
    for g, m in zip(groups, mine, strict=True):
        if not isinstance(g, dict) or len(g.get("params", ())) != len(m["params"]):
            raise ValueError(f"resume: {where}: the optimiser state is for another network")
        for k, v in g.items():
            ok = v is None or isinstance(v, bool) or _plain_number(v) or (
                isinstance(v, list | tuple) and all(_plain_number(x) for x in v))  # fmt: skip
            if not ok:
                raise ValueError(f"resume: {where}: optimiser setting {k!r} = {v!r:.40} is invalid")
    params = [p for m in mine for p in m["params"]]
    for idx, slot in slots.items():
        if not isinstance(idx, int) or not 0 <= idx < len(params) or not isinstance(slot, dict):
            raise ValueError(f"resume: {where}: optimiser state entry {idx!r} is invalid")
        for name, t in slot.items():
            if not isinstance(t, torch.Tensor):  # AdamW's step, when not a tensor
                if not _plain_number(t) or (name == "step" and not t >= 0):
                    raise ValueError(
                        f"resume: {where}: optimiser value {idx}.{name} = {t!r:.40} is not a "
                        "finite number" + (" >= 0" if name == "step" else "")
                    )
                continue
            shape_ok = t.shape == params[idx].shape or (name == "step" and t.numel() == 1)
            if not shape_ok or not bool(torch.isfinite(t).all()):
                raise ValueError(
                    f"resume: {where}: optimiser tensor {idx}.{name} has shape "
                    f"{list(t.shape)} (parameter {list(params[idx].shape)}) or holds NaN/inf"
                )
    try:
        run.opt.load_state_dict(state)
    except (ValueError, KeyError, TypeError, RuntimeError) as e:
        raise ValueError(f"resume: {where}: the optimiser state does not fit ({e})") from None


def _resume_from(run: _Run, resume: str | Path) -> bool:
    """Loads the weights, EMA, optimiser, step and training time of a training checkpoint
    (``"auto"``: the run directory's newest), and its torch RNG state in one process, each
    checked first (same config, finite weights of the right shapes, ``0 <= step``); returns
    whether the checkpoint is already at ``train.steps`` (training complete). A step past
    ``train.steps`` is an error (the config asks for fewer steps than were done)."""
    ck_path = _auto_resume_path(run.out) if str(resume) == "auto" else Path(resume)
    ck = read_checkpoint(ck_path)  # config.json and the header's weight shapes, before data
    if "optimizer" not in ck:
        raise ValueError(
            f"resume: {ck_path} holds a policy but no training state "
            "(training_state.safetensors); resume from a training checkpoint"
        )
    _check_same_config(run.cfg, ck["config"], ck_path)
    step, seconds, steps = ck["step"], ck.get("train_seconds", 0.0), run.cfg.train.steps
    if step < 0:
        raise ValueError(f"resume: {ck_path / 'config.json'}: step is {step}, must be >= 0")
    if not (_plain_number(seconds) and seconds >= 0):
        raise ValueError(f"resume: {ck_path / 'config.json'}: train_seconds is {seconds!r}")
    if step > steps:
        raise ValueError(
            f"train.steps: {steps}, but {ck_path} is already at step {step}; raise train.steps "
            "to continue it"
        )
    load_weights(run.model, ck["model"], str(ck_path / "training_state.safetensors"))
    load_weights(run.ema.model, ck["ema"], str(ck_path / "model.safetensors"))
    _load_optimizer(run, ck["optimizer"], str(ck_path / "training_state.safetensors"))
    run.step = int(step)
    run.trained_before = float(seconds)
    run.last_ckpt = ck_path
    rng = ck.get("rng", {}).get("torch")
    if run.env.world == 1 and rng is not None:
        try:
            torch.set_rng_state(rng)
        except (RuntimeError, TypeError) as e:
            raise ValueError(f"resume: {ck_path}: invalid RNG state ({e})") from None
    return bool(step == steps)


def _open_log(run: _Run, resume: str | Path | None) -> _RunLog:
    """Writes ``config.yaml`` (atomically) and opens ``log.csv`` (appended to on a resume that
    has one; a new file starts with the header row). Both were checked to be regular files of
    this project, never links (:func:`check_out_dir`)."""
    import yaml

    out = run.out
    write_output(out / "config.yaml", yaml.safe_dump(run.cfg.to_dict(), sort_keys=False),
                 name="train.out_dir")  # fmt: skip
    path = out / "log.csv"
    new = not path.exists() or resume is None
    with writing("train.out_dir", path):
        log_file = open(path, "w" if new else "a", newline="")
        writer = csv.writer(log_file)
        if new:
            writer.writerow(_LOG_HEADER)
            log_file.flush()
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
        **({"camera": run.camera} if run.camera is not None else {}),
    }


def _save(path: Path, state: dict[str, Any]) -> None:
    """One checkpoint folder of this run, replacing the run's own earlier one at ``path``
    (``overwrite=True``: the run folder was checked to be this run's at start). A Ctrl-C
    waits for the save to end; a full disk is one line naming the folder."""
    with _interrupt_deferred(), writing("train.out_dir", path):
        save_checkpoint(path, state, overwrite=True)


def _save_training_checkpoint(run: _Run, at: int) -> Path:
    """Writes ``ckpt_<at>/`` and ``last/`` (record, weights, EMA, optimiser, RNG); returns the
    former, which is then the run's last complete checkpoint."""
    state = dict(
        _checkpoint_info(run, at),
        model=run.model.state_dict(),
        ema=run.ema.model.state_dict(),
        optimizer=run.opt.state_dict(),
        rng={"torch": torch.get_rng_state()},
    )
    path = run.out / f"ckpt_{at:07d}"
    _save(path, state)
    run.last_ckpt = path
    _save(run.out / "last", state)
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
    if t.elastic_horizon and t.horizon_loss_weight > 0:
        # the head learns the elastic label: the chunk's T in label mode, its own target with
        # head_labels (where the chunk's T is a uniform draw)
        target = batch["horizon_label"].to(run.device) if t.head_labels else horizon
        pred = run.model.predict_horizon(ctx)
        h_loss = (((pred - target) / cfg.model.t_max) ** 2).mean()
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
    with writing("train.out_dir", run.out / "log.csv"):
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

    ``resume``: a checkpoint folder (or the run directory's newest when ``"auto"``) trained
    with the same model config; one already at ``train.steps`` returns at once
    (``TrainResult.complete``). ``overwrite``: replace an earlier run in ``train.out_dir``
    (its ``config.yaml``, ``log.csv``, ``last/`` and ``ckpt_*/``, each recognised as this
    project's; nothing else there is touched). Without either, a folder that holds a run is an
    error (``FileExistsError``) before any work. The folder is checked (:func:`check_out_dir`)
    before the data is read, and written only after the data, the network and the checkpoint
    resumed from have been read and checked, under the folder's lock (:class:`RunLock`).
    Ctrl-C raises :class:`TrainingInterrupted`, naming the last complete checkpoint.
    ``sync=False`` skips the gradient all-reduce (only for testing that it matters).
    """
    cfg.validate()
    t = cfg.train
    env = init_distributed("cuda" if pick_device(t.device, DistEnv()).type == "cuda" else "cpu")
    if env.main:
        check_out_dir(Path(t.out_dir), resume, overwrite)
        RunLock.refuse_if_held(Path(t.out_dir))
    device = pick_device(t.device, env)
    _seed_process(cfg, env)
    run = _build_run(cfg, env, device)
    if resume is not None and _resume_from(run, resume):
        return dataclasses.replace(_result(run, run.last_ckpt, float("nan")), complete=True)
    broadcast_parameters(run.model, env)
    run.gen = torch.Generator(device=device).manual_seed(t.seed * 1000 + env.rank + run.step)
    lock = RunLock(run.out) if env.main else None
    log, bar = None, None
    try:
        if env.main:
            _prepare_out_dir(run.out, resume, overwrite)
            log = _open_log(run, resume)
        batches = _batches(run.sampler, cfg, env, start_epoch=run.step, language=run.language)
        bar = _progress_bar(run) if progress and env.main else None
        run.t0 = time.monotonic()
        last_ckpt, loss_value = _train_loop(run, batches, log, bar, sync)
    except KeyboardInterrupt:
        raise TrainingInterrupted(run.step, run.last_ckpt) from None
    except OutputError as e:
        raise OutputError(f"{e}; the last complete checkpoint is {run.last_ckpt}") from None
    finally:
        _close(bar, log)
        if env.main:
            _clean_temporaries(run.out)
        if lock is not None:
            lock.release()
    if env.world > 1:
        dist.barrier()
    return _result(run, last_ckpt, loss_value)


def _close(bar: Any, log: _RunLog | None) -> None:
    """Closes the progress bar and ``log.csv`` (a close that fails on a full disk is not a
    second error: the write before it was already reported)."""
    if bar is not None:
        bar.close()
    if log is not None:
        try:
            log.file.close()
        except OSError:
            pass


def _clean_temporaries(out: Path) -> None:
    """Removes the temporaries a failed or interrupted save left in the run folder."""
    for p in RunFolder.scan(out).temps:
        try:
            _remove(p)
        except OSError:
            pass


def main(argv: list[str] | None = None) -> int:
    """``elasticflow train`` entry point: 0 trained (or already complete), 2 a bad input, a
    full disk or a refused folder (one line), 130 Ctrl-C (one line naming the last complete
    checkpoint)."""
    import argparse

    from elasticflow.config import load_config

    p = argparse.ArgumentParser(
        prog="elasticflow train",
        description=(
            "Train an ElasticFlow policy (or a baseline) on demonstrations (HDF5 files or "
            "LeRobot v3.0 dataset folders)."
        ),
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
    except TrainingInterrupted as e:
        where = f"last complete checkpoint {e.checkpoint}" if e.checkpoint else "no checkpoint"
        print(f"elasticflow train: interrupted (Ctrl-C) at step {e.step}; {where}",
              file=sys.stderr)  # fmt: skip
        return 130
    except KeyboardInterrupt:
        print("elasticflow train: interrupted (Ctrl-C) before training; nothing was written",
              file=sys.stderr)  # fmt: skip
        return 130
    except (ValueError, OSError, FloatingPointError) as e:
        print(f"elasticflow train: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    if result.complete:
        print(f"elasticflow train: {result.checkpoint} is at step {result.steps} = train.steps;"
              " training is already complete, nothing was written (raise train.steps to "
              "continue it)")  # fmt: skip
    elif result.checkpoint is not None:
        print(
            f"trained {result.steps} steps in {result.seconds:.1f} s, final loss "
            f"{result.final_loss:.4g}; checkpoint {result.checkpoint}"
        )
    return 0
