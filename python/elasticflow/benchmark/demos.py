"""``elasticflow data metaworld``: scripted-expert demonstrations in the robomimic HDF5 layout.

Each episode resets the task from its own seed (:func:`elasticflow.benchmark.metaworld.task_seed`),
runs the task's scripted expert until Meta-World reports success (or the 500-step limit), and is
kept only if it succeeded. Optional temporally correlated noise (an AR(1) process with
correlation 0.9 per step and stationary standard deviation ``--expert-noise``) is added to the
*executed* actions, which are what the file records, so demonstrations vary the way human ones
do. Every episode carries one instruction from the task's ``train`` phrasings (round-robin);
the ``paraphrase`` phrasings never appear in the file.

Layout written (read back by :class:`elasticflow.training.demo_file.DemoDataset`)::

    data/                    attrs: env_args (JSON), control_hz = 80, total, expert_stats (JSON)
    data/demo_<i>/actions    [L, 4] float32, executed actions in [-1, 1]
    data/demo_<i>/obs/state  [L, 39] float32, the state each action was chosen from
    data/demo_<i>/obs/<camera>_image  [L, H, W, 3] uint8 (with --images)
    data/demo_<i>            attrs: instruction, task, seed, num_samples, success_step
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing as mp
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from elasticflow.benchmark.instructions import instructions
from elasticflow.benchmark.metaworld import (
    CONTROL_HZ,
    MAX_EPISODE_STEPS,
    MetaWorldTask,
    choose_gl_backend,
    require_metaworld,
    resolve_tasks,
    task_seed,
)
from elasticflow.checks import add_option, check_count, check_float
from elasticflow.outputs import WRITTEN_BY, check_free_space, check_output, write_output

__all__ = ["Episode", "collect_task", "hdf5_bytes", "main", "write_hdf5"]

#: Per-step correlation of the injected action noise.
NOISE_RHO = 0.9


@dataclass
class Episode:
    """One expert episode. ``states`` [L, 39], ``actions`` [L, 4], ``images`` [L, H, W, 3]."""

    task: str
    seed: int
    instruction: str
    states: npt.NDArray[np.float32]
    actions: npt.NDArray[np.float32]
    success: bool
    images: npt.NDArray[np.uint8] | None = None


def collect_task(
    task: str,
    episodes: int,
    seed: int,
    noise: float = 0.0,
    images: bool = False,
    image_size: int = 64,
    camera: str = "corner2",
) -> list[Episode]:
    """Runs ``episodes`` expert episodes of ``task``; returns all of them (failed ones too)."""
    env = MetaWorldTask(task, render=images, render_size=image_size, camera=camera)
    expert = env.expert()
    phrasings = instructions(task, "train")
    out = []
    for ep in range(episodes):
        s = task_seed(seed, task, ep)
        rng = np.random.default_rng(s)
        state = env.reset(s)
        states, actions, frames = [], [], []
        n = np.zeros(4)
        success = False
        for _ in range(MAX_EPISODE_STEPS):
            a = np.clip(np.asarray(expert.get_action(state), dtype=np.float64), -1.0, 1.0)
            if noise > 0:
                n = NOISE_RHO * n + np.sqrt(1 - NOISE_RHO**2) * noise * rng.standard_normal(4)
                a = np.clip(a + n, -1.0, 1.0)
            states.append(state.astype(np.float32))
            actions.append(a.astype(np.float32))
            if images:
                frames.append(env.render())
            r = env.step(a)
            state = r.state
            if r.success:
                success = True
                break
        out.append(
            Episode(
                task=task,
                seed=s,
                instruction=phrasings[ep % len(phrasings)],
                states=np.stack(states),
                actions=np.stack(actions),
                success=success,
                images=np.stack(frames) if images else None,
            )
        )
    env.close()
    return out


def _collect_star(args: tuple[Any, ...]) -> list[Episode]:
    return collect_task(*args)


def _ignore_sigint() -> None:
    """Pool workers leave Ctrl-C to the parent, which stops the pool and prints one line
    (a worker that took the interrupt itself would print its own traceback)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


#: Bytes per recorded step without images (39-D state and 4-D action, float32), and the fewest
#: steps an expert episode takes: the lower bound of the file size checked before collecting.
STEP_BYTES = (39 + 4) * 4
MIN_EPISODE_STEPS = 20


def hdf5_bytes(kept: list[Episode], env_args: dict[str, Any], stats: Any) -> bytes:
    """The HDF5 file of ``kept`` episodes, built in memory (libhdf5 never writes to disk, so a
    full disk cannot crash it; the bytes are written by :func:`write_hdf5`)."""
    import h5py  # type: ignore[import-untyped]

    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f.attrs["written_by"] = f"{WRITTEN_BY} data metaworld"  # what --overwrite recognises
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["control_hz"] = CONTROL_HZ
        data.attrs["total"] = int(sum(len(e.actions) for e in kept))
        data.attrs["expert_stats"] = json.dumps(stats)
        for i, e in enumerate(kept):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=e.actions)
            g.create_dataset("obs/state", data=e.states)
            if e.images is not None:
                g.create_dataset(
                    f"obs/{env_args['camera']}_image", data=e.images, compression="gzip"
                )
            g.attrs["instruction"] = e.instruction
            g.attrs["task"] = e.task
            g.attrs["seed"] = e.seed
            g.attrs["num_samples"] = len(e.actions)
            g.attrs["success_step"] = len(e.actions)
    return buf.getvalue()


def write_hdf5(path: Path, kept: list[Episode], env_args: dict[str, Any], stats: Any) -> None:
    """Writes ``kept`` episodes atomically, through a link to its target: the file is built in
    memory, its size checked against the free space, then written to a ``tempfile`` temporary
    and renamed into place (:func:`elasticflow.outputs.write_output`). A full disk is one
    :class:`~elasticflow.outputs.OutputError` naming ``--out``; nothing is left behind."""
    data = hdf5_bytes(kept, env_args, stats)
    check_free_space("--out", path, len(data))
    write_output(path, data, name="--out")


#: Largest ``--expert-noise`` (standard deviation, in the action units of [-1, 1]).
MAX_EXPERT_NOISE = 1.0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="elasticflow data metaworld",
        description="Scripted-expert Meta-World demonstrations -> robomimic HDF5.",
    )
    count = {"check": check_count}
    p.add_argument("--tasks", default="mt50", help="mt10 | mt50 | NAME[,NAME...] (default mt50)")
    add_option(p, "--episodes-per-task", 10, "kept episodes per task", **count, low=1,
               high=100_000)  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output .hdf5 file")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out file written by elasticflow",
    )
    p.add_argument("--images", action="store_true", help="also store rendered camera images")
    add_option(p, "--image-size", 64, "image side in pixels", **count, low=8, high=1024)
    p.add_argument("--camera", default="corner2", help="Meta-World camera name")
    add_option(p, "--expert-noise", 0.0, "std of correlated action noise (actions span [-1, 1];"
               " at most 1)", check=check_float, low=0.0, high=MAX_EXPERT_NOISE)  # fmt: skip
    add_option(p, "--workers", 0, "processes (0: number of cores)")
    add_option(p, "--max-tries", 3, "attempts per kept episode, at most", **count, low=1,
               high=1000)  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    """``elasticflow data metaworld ...``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "metaworld":
        print("usage: elasticflow data metaworld [options] (the only data source for now)")
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    args = _parser().parse_args(argv[1:])
    try:
        out = check_output("--out", args.out, overwrite=args.overwrite)
        if args.images:
            # before anything imports mujoco, which reads MUJOCO_GL once
            choose_gl_backend()
        require_metaworld()
        tasks = resolve_tasks(args.tasks)
        least = len(tasks) * args.episodes_per_task * MIN_EPISODE_STEPS * STEP_BYTES
        check_free_space("--out", out, least)
    except (ValueError, ImportError, RuntimeError) as e:
        print(f"elasticflow data: {e}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    workers = args.workers or os.cpu_count() or 1
    # Run up to max_tries x the requested episodes, keep the first N successes per task.
    n_run = args.episodes_per_task * max(1, args.max_tries)
    jobs = [
        (t, n_run, args.seed, args.expert_noise, args.images, args.image_size, args.camera)
        for t in tasks
    ]
    t0 = time.perf_counter()
    results: list[list[Episode]] = []
    ctx = mp.get_context("spawn")
    with ctx.Pool(min(workers, len(jobs)), initializer=_ignore_sigint) as pool:
        for r in tqdm(pool.imap(_collect_star, jobs), total=len(jobs), desc="tasks", unit="task"):
            results.append(r)
    kept: list[Episode] = []
    stats: dict[str, dict[str, float]] = {}
    short = []
    for task, eps in zip(tasks, results, strict=True):
        good = [e for e in eps if e.success][: args.episodes_per_task]
        used = eps.index(good[-1]) + 1 if good else len(eps)
        failed = sum(1 for e in eps[:used] if not e.success)
        kept += good
        steps = [len(e.actions) for e in good]
        stats[task] = {
            "kept": len(good),
            "discarded": failed,
            "mean_steps": float(np.mean(steps)) if steps else float("nan"),
        }
        if len(good) < args.episodes_per_task:
            short.append(task)
    env_args = {
        "env_name": "metaworld",
        "env_version": "v3",
        "tasks": tasks,
        "seed": args.seed,
        "expert_noise": args.expert_noise,
        "control_hz": CONTROL_HZ,
        "camera": args.camera,
        "images": bool(args.images),
    }
    if not kept:
        print(
            f"elasticflow data: no expert episode succeeded ({sum(len(r) for r in results)} run"
            f" with --expert-noise {args.expert_noise:g}); nothing was written to {out}",
            file=sys.stderr,
        )
        return 1
    try:
        write_hdf5(out, kept, env_args, stats)
    except ValueError as e:  # a full disk (OutputError), or --out replaced by a folder meanwhile
        print(f"elasticflow data: {e}", file=sys.stderr)
        return 2
    discarded = sum(int(s["discarded"]) for s in stats.values())
    print(f"{'task':30s} {'kept':>5s} {'discarded':>9s} {'mean steps':>10s}")
    for task, s in stats.items():
        print(f"{task:30s} {s['kept']:5.0f} {s['discarded']:9.0f} {s['mean_steps']:10.1f}")
    print(
        f"wrote {out}: {len(kept)} demonstrations of {len(tasks)} tasks, {discarded} failed "
        f"expert episodes discarded, {time.perf_counter() - t0:.1f} s"
    )
    if short:
        print(f"warning: fewer than {args.episodes_per_task} successes for: {', '.join(short)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
