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
    data/demo_<i>/obs/proprio [L, 8] float32 (with --images): hand xyz, gripper, and the same
                             one step earlier (metaworld.PROPRIO_INDEX): what a real arm measures
    data/demo_<i>/obs/<camera>_image  [L, H, W, 3] uint8 (with --images), upright, chunked one
                             frame per chunk, gzip; env_args["camera"] holds the render settings
    data/demo_<i>            attrs: instruction, task, seed, num_samples, success_step,
                             mode (with --modes: the scripted strategy that made it)

With ``--modes`` (docs/design.md section 8b) each task of
:data:`elasticflow.benchmark.multimodal.MULTIMODAL_TASKS` is collected with its scripted
strategies instead of Meta-World's expert: every initial state once per strategy, with the same
instruction (no mode in the words), kept only if every strategy succeeded from it; the file's
``env_args["modes"]`` lists each task's strategies.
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
    proprio,
    require_metaworld,
    resolve_tasks,
    task_seed,
)
from elasticflow.checks import add_option, check_count, check_float
from elasticflow.config import Camera
from elasticflow.outputs import WRITTEN_BY, check_free_space, check_output, write_output

__all__ = [
    "Episode",
    "collect_paired",
    "collect_task",
    "hdf5_bytes",
    "main",
    "resolve_modes",
    "write_hdf5",
]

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
    #: the scripted strategy that made it (multimodal demonstrations), else None
    mode: str | None = None


def collect_task(
    task: str,
    episodes: int,
    seed: int,
    noise: float = 0.0,
    camera: Camera | None = None,
    keep: int | None = None,
) -> list[Episode]:
    """Runs up to ``episodes`` expert episodes of ``task``; returns all of them (failed ones
    too), stopping early once ``keep`` of them succeeded (None: run all). With a ``camera``,
    each step's frame is recorded too. Episode ``i`` always starts from the state of seed
    ``task_seed(seed, task, i)``, so stopping early changes which episodes run, never what they
    are."""
    env = MetaWorldTask(task, camera=camera)
    images = camera is not None
    expert = env.expert()
    phrasings = instructions(task, "train")
    out = []
    succeeded = 0
    for ep in range(episodes):
        s = task_seed(seed, task, ep)
        out.append(_episode(env, expert, s, phrasings[ep % len(phrasings)], noise, images))
        succeeded += out[-1].success
        if keep is not None and succeeded >= keep:
            break
    env.close()
    return out


def collect_paired(
    task: str,
    states: int,
    seed: int,
    modes: tuple[str, ...],
    noise: float = 0.0,
    max_tries: int = 3,
    camera: Camera | None = None,
) -> tuple[list[Episode], int]:
    """Multimodal demonstrations (docs/design.md section 8b): each of up to
    ``states * max_tries`` initial states of ``task`` is recorded once per strategy in
    ``modes`` (:func:`elasticflow.benchmark.multimodal.route_expert`), with the same
    instruction, and kept only if every strategy succeeded from it, so the kept episodes are
    exactly balanced at identical observations. Returns the episodes of the first ``states``
    such states (``states * len(modes)`` episodes, each with its ``mode``) and how many states
    were discarded."""
    from elasticflow.benchmark.multimodal import route_expert

    env = MetaWorldTask(task, camera=camera)
    images = camera is not None
    experts = {m: route_expert(task, m) for m in modes}
    phrasings = instructions(task, "train")
    kept: list[Episode] = []
    discarded = 0
    for i in range(states * max(1, max_tries)):
        if len(kept) == states * len(modes):
            break
        s = task_seed(seed, task, i)
        text = phrasings[(len(kept) // len(modes)) % len(phrasings)]
        eps = [_episode(env, experts[m], s, text, noise, images, mode=m) for m in modes]
        if all(e.success for e in eps):
            kept += eps
        else:
            discarded += 1
    env.close()
    return kept, discarded


def _episode(
    env: MetaWorldTask,
    expert: Any,
    seed: int,
    instruction: str,
    noise: float,
    images: bool,
    mode: str | None = None,
) -> Episode:
    """One expert episode from the initial state of ``seed``, until Meta-World's success flag
    or the step limit; the executed actions (with the optional correlated noise) are recorded.
    An expert with a ``reset()`` (a strategy with phases) is reset first."""
    rng = np.random.default_rng(seed)
    state = env.reset(seed).state
    if hasattr(expert, "reset"):
        expert.reset()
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
    return Episode(
        task=env.task,
        seed=seed,
        instruction=instruction,
        states=np.stack(states),
        actions=np.stack(actions),
        success=success,
        images=np.stack(frames) if images else None,
        mode=mode,
    )


def _collect_star(args: tuple[Any, ...]) -> list[Episode]:
    return collect_task(*args)


def _collect_paired_star(args: tuple[Any, ...]) -> tuple[list[Episode], int]:
    return collect_paired(*args)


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
                key = f"obs/{env_args['camera']['name']}_image"
                chunk = (1, *e.images.shape[1:])  # one frame per chunk: a sampler reads frames
                g.create_dataset(
                    key, data=e.images, chunks=chunk, compression="gzip", compression_opts=4
                )
                g.create_dataset("obs/proprio", data=proprio(e.states))
            g.attrs["instruction"] = e.instruction
            g.attrs["task"] = e.task
            g.attrs["seed"] = e.seed
            g.attrs["num_samples"] = len(e.actions)
            g.attrs["success_step"] = len(e.actions)
            if e.mode is not None:
                g.attrs["mode"] = e.mode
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
    p.add_argument(
        "--images",
        action="store_true",
        help="also store camera frames and the proprioceptive state obs/proprio",
    )
    cam = Camera()
    add_option(p, "--image-size", cam.size, "image side in pixels", **count, low=8, high=1024)
    p.add_argument("--camera", default=cam.name, help=f"Meta-World camera (default {cam.name})")
    add_option(
        p,
        "--fovy",
        cam.fovy_deg,
        "the camera's vertical field of view (degrees; the scene's own is 45)",
        check=check_float,
        low=1.0,
        high=170.0,
    )
    add_option(
        p,
        "--goal-marker",
        cam.goal_marker_m,
        "radius (m) the goal site is drawn at (0: the scene's own 5-20 mm dot)",
        check=check_float,
        low=0.0,
        high=0.2,
    )
    p.add_argument(
        "--scene-effects",
        action="store_true",
        help="keep shadows, reflections and skybox (about 10x slower a frame)",
    )
    add_option(p, "--expert-noise", 0.0, "std of correlated action noise (actions span [-1, 1];"
               " at most 1)", check=check_float, low=0.0, high=MAX_EXPERT_NOISE)  # fmt: skip
    add_option(p, "--workers", 0, "processes (0: number of cores)")
    add_option(p, "--max-tries", 3, "attempts per kept episode (or initial state), at most",
               **count, low=1, high=1000)  # fmt: skip
    p.add_argument(
        "--modes", default=None,
        help="multimodal demonstrations: 'all' (every scripted strategy of each task), 'first'"
        " (its first: a one-route control) or NAME[,NAME...]; each initial state is recorded once"
        " per strategy, --episodes-per-task counts the demonstrations (--tasks multimodal: the"
        " tasks that have strategies)",
    )  # fmt: skip
    return p


def resolve_modes(spec: str | None, tasks: list[str]) -> dict[str, tuple[str, ...]] | None:
    """``--modes`` -> each task's strategies (None: Meta-World's own expert). ``all``: every
    strategy of each task; ``first``: its first one (the one-strategy control of every task);
    ``NAME[,NAME...]``: those; every task must
    be one of :data:`elasticflow.benchmark.multimodal.MULTIMODAL_TASKS` and have them."""
    if spec is None:
        return None
    from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS

    out = {}
    for t in tasks:
        if t not in MULTIMODAL_TASKS:
            raise ValueError(
                f"--modes: {t} has no scripted strategies; tasks with them: "
                + ", ".join(MULTIMODAL_TASKS)
            )
        have = MULTIMODAL_TASKS[t].modes
        named = tuple(m.strip() for m in spec.split(","))
        want = {"all": have, "first": have[:1]}.get(spec.strip(), named)
        bad = [m for m in want if m not in have]
        if bad or not want or len(set(want)) != len(want):
            raise ValueError(
                f"--modes: {spec!r} is not a set of {t}'s strategies ({', '.join(have)}) or all"
            )
        out[t] = want
    return out


def _collect(
    args: argparse.Namespace, tasks: list[str], modes: dict[str, tuple[str, ...]] | None
) -> tuple[list[Episode], dict[str, dict[str, float]], list[str], int]:
    """Runs the collection in worker processes: ``(kept, stats per task, tasks short of
    episodes, episodes run)``."""
    from tqdm import tqdm

    workers = args.workers or os.cpu_count() or 1
    camera = _camera(args)
    n_want = args.episodes_per_task
    jobs: list[tuple[Any, ...]]
    if modes is None:  # up to max_tries x the requested episodes, the first N successes kept
        run: Any = _collect_star
        jobs = [
            (t, n_want * max(1, args.max_tries), args.seed, args.expert_noise, camera, n_want)
            for t in tasks
        ]
    else:  # whole initial states, once per strategy
        run = _collect_paired_star
        jobs = [
            (
                t,
                n_want // len(modes[t]),
                args.seed,
                modes[t],
                args.expert_noise,
                args.max_tries,
                camera,
            )
            for t in tasks
        ]
    results: list[Any] = []
    ctx = mp.get_context("spawn")
    with ctx.Pool(min(workers, len(jobs)), initializer=_ignore_sigint) as pool:
        for r in tqdm(pool.imap(run, jobs), total=len(jobs), desc="tasks", unit="task"):
            results.append(r)
    kept: list[Episode] = []
    stats: dict[str, dict[str, float]] = {}
    short, ran = [], 0
    for task, res in zip(tasks, results, strict=True):
        if modes is None:
            eps = res
            good = [e for e in eps if e.success][:n_want]
            used = eps.index(good[-1]) + 1 if good else len(eps)
            failed = sum(1 for e in eps[:used] if not e.success)
            ran += len(eps)
        else:
            good, failed = res  # failed: initial states where a strategy failed
            ran += len(good) + failed * len(modes[task])
        kept += good
        steps = [len(e.actions) for e in good]
        stats[task] = {"kept": len(good), "discarded": failed,
                       "mean_steps": float(np.mean(steps)) if steps else float("nan")}  # fmt: skip
        if len(good) < n_want:
            short.append(task)
    return kept, stats, short, ran


def main(argv: list[str] | None = None) -> int:
    """``elasticflow data metaworld ...`` (or ``data libero ...``, ``data lerobot ...``);
    returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "lerobot":  # HDF5 demonstrations -> a LeRobotDataset v3.0 folder
        from elasticflow.benchmark.lerobot_data import main as lerobot_main

        return lerobot_main(argv[1:])
    if argv and argv[0] == "libero":  # LIBERO demonstrations in the official layout
        from elasticflow.benchmark.libero_data import main as libero_main

        return libero_main(argv[1:])
    if not argv or argv[0] != "metaworld":
        print(
            "usage: elasticflow data metaworld [options]   (record Meta-World demonstrations)\n"
            "       elasticflow data libero [options]   (record LIBERO demonstrations)\n"
            "       elasticflow data lerobot FILE... --out DIR   (write them as a LeRobot dataset)"
        )
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    args = _parser().parse_args(argv[1:])
    try:
        out = check_output("--out", args.out, overwrite=args.overwrite)
        if args.images:
            _camera(args)  # the settings checked before any work
            # before anything imports mujoco, which reads MUJOCO_GL once
            choose_gl_backend()
        require_metaworld()
        tasks = resolve_tasks(args.tasks)
        camera = _camera(args)
        if camera is not None:  # the camera exists (every task has the same ones)
            probe = MetaWorldTask(tasks[0])
            try:
                probe.apply_camera(camera)
            finally:
                probe.close()
        modes = resolve_modes(args.modes, tasks)
        for t, ms in (modes or {}).items():
            if args.episodes_per_task % len(ms):
                raise ValueError(
                    f"--episodes-per-task: {args.episodes_per_task} demonstrations of {t} do not"
                    f" split into whole initial states of {len(ms)} strategies each"
                )
        least = len(tasks) * args.episodes_per_task * MIN_EPISODE_STEPS * STEP_BYTES
        check_free_space("--out", out, least)
    except (ValueError, ImportError, RuntimeError) as e:
        print(f"elasticflow data: {e}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    kept, stats, short, ran = _collect(args, tasks, modes)
    camera = _camera(args)
    env_args = {
        "env_name": "metaworld",
        "env_version": "v3",
        "tasks": tasks,
        "seed": args.seed,
        "expert_noise": args.expert_noise,
        "control_hz": CONTROL_HZ,
        "camera": camera.describe() if camera is not None else None,
        "images": bool(args.images),
        # each task's scripted strategies, each initial state recorded once per strategy
        "modes": None if modes is None else {t: list(m) for t, m in modes.items()},
    }
    if not kept:
        print(
            f"elasticflow data: no expert episode succeeded ({ran} run with --expert-noise"
            f" {args.expert_noise:g}); nothing was written to {out}",
            file=sys.stderr,
        )
        return 1
    try:
        write_hdf5(out, kept, env_args, stats)
    except ValueError as e:  # a full disk (OutputError), or --out replaced by a folder meanwhile
        print(f"elasticflow data: {e}", file=sys.stderr)
        return 2
    _print_stats(stats, modes is not None)
    discarded = sum(int(s["discarded"]) for s in stats.values())
    what = "initial states where a strategy failed" if modes else "failed expert episodes"
    print(
        f"wrote {out}: {len(kept)} demonstrations of {len(tasks)} tasks, {discarded} {what}"
        f" discarded, {time.perf_counter() - t0:.1f} s"
    )
    if short:
        print(f"warning: fewer than {args.episodes_per_task} successes for: {', '.join(short)}")
    return 0


def _camera(args: argparse.Namespace) -> Camera | None:
    """The render settings of ``--images`` (``None`` without it)."""
    if not args.images:
        return None
    return Camera(args.camera, args.image_size, args.fovy, args.goal_marker, args.scene_effects)


def _print_stats(stats: dict[str, dict[str, float]], paired: bool) -> None:
    head = "states dropped" if paired else "discarded"
    print(f"{'task':30s} {'kept':>5s} {head:>9s} {'mean steps':>10s}")
    for task, s in stats.items():
        print(f"{task:30s} {s['kept']:5.0f} {s['discarded']:9.0f} {s['mean_steps']:10.1f}")


if __name__ == "__main__":
    raise SystemExit(main())
