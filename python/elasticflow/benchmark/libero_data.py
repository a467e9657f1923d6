"""``elasticflow data libero``: scripted-expert LIBERO demonstrations in the official layout.

Each episode resets the task to a fresh placement drawn from its BDDL regions (seeded; never
one of the official initial states, which are kept for evaluation), lets the objects settle
(:data:`~elasticflow.benchmark.libero.SETTLE_STEPS` no-op steps, not recorded), then runs the
privileged-state :class:`~elasticflow.benchmark.libero_expert.LiberoExpert` until the
environment's own check succeeds, within the suite's step limit. Only successful episodes are
kept. Physics runs without cameras; with ``--images`` the frames of a kept episode are rendered
afterwards from its recorded MuJoCo states (how LIBERO's own datasets were made), so a failed
episode costs no render.

Layout written: one file per task, ``<DIR>/<task name>_demo.hdf5``, as the official LIBERO
datasets (robomimic; read back by :class:`elasticflow.training.demo_file.DemoDataset`)::

    data/                      attrs: problem_info (JSON: problem_name, domain_name,
                               language_instruction), env_name, bddl_file_name, env_args
                               (JSON, env_kwargs.control_freq = 20), macros_image_convention
                               ("opengl": rows bottom-up, as MuJoCo renders), num_demos,
                               total, tag, expert_stats (JSON), written_by
    data/demo_<i>/actions      [L, 7] float64, in [-1, 1]
    data/demo_<i>/states       [L, n] float64, the flattened MuJoCo state before each action
    data/demo_<i>/robot_states [L, 9] gripper joints 2, end-effector position 3, quaternion 4
    data/demo_<i>/rewards      [L], dones [L] (1 at the last step)
    data/demo_<i>/obs/ee_pos [L, 3], ee_ori [L, 3] (axis-angle), ee_states [L, 6],
                     gripper_states [L, 2], joint_states [L, 7],
                     object_slots [L, N x 11] (ours: the object poses of a state policy),
                     agentview_rgb, eye_in_hand_rgb [L, H, W, 3] uint8 (with --images)
    data/demo_<i>            attrs: num_samples, seed, success_step, instruction

A folder is written atomically (a temporary folder, renamed into place) and replaces only a
folder this command wrote, with ``--overwrite``.
"""

from __future__ import annotations

import argparse
import io
import json
import multiprocessing as mp
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from elasticflow.benchmark.libero import (
    CONTROL_HZ,
    LIBERO,
    SUITE_NAMES,
    LiberoTask,
    require_libero,
    slot_names,
    task_info,
)
from elasticflow.checks import add_option, check_count
from elasticflow.outputs import WRITTEN_BY
from elasticflow.training.cameras import IMAGE_KEYS, libero_camera

__all__ = ["LiberoEpisode", "collect_task", "main", "render_episode", "task_file_bytes"]

#: What marks a folder as this command's (``--overwrite`` replaces only such a folder).
MARKER = ".elasticflow-libero-data"


@dataclass
class LiberoEpisode:
    """One expert episode: per step ``obs`` (the named observation vectors), ``states`` (MuJoCo,
    before the action), ``robot_states`` and ``actions`` [L, 7]."""

    task: str
    seed: int
    obs: dict[str, npt.NDArray[np.float64]]
    states: npt.NDArray[np.float64]
    robot_states: npt.NDArray[np.float64]
    actions: npt.NDArray[np.float64]
    success: bool
    failed_phase: str | None = None
    images: dict[str, npt.NDArray[np.uint8]] | None = None


def _episode(env: LiberoTask, seed: int) -> LiberoEpisode:
    from elasticflow.benchmark.libero_expert import LiberoExpert

    first = env.reset_random(seed)
    expert = LiberoExpert(env.env)
    expert.reset(env.raw_obs)
    rows: dict[str, list[npt.NDArray[np.float64]]] = {}
    states, robot, actions = [], [], []
    r, success = first, first.success
    while not success and env.steps < env.max_steps:
        assert r.obs is not None
        for k, v in r.obs.items():
            rows.setdefault(k, []).append(np.asarray(v, dtype=np.float64))
        raw = env.raw_obs
        states.append(env.sim_state())
        robot.append(np.concatenate([raw["robot0_gripper_qpos"], raw["robot0_eef_pos"],
                                     raw["robot0_eef_quat"]]))  # fmt: skip
        a = np.clip(np.asarray(expert.act(raw), dtype=np.float64), -1.0, 1.0)
        actions.append(a)
        r = env.step(a)
        success = r.success
    obs = {k: np.stack(v) for k, v in rows.items()}
    return LiberoEpisode(
        env.task, seed, obs, np.stack(states) if states else np.zeros((0, 0)),
        np.stack(robot) if robot else np.zeros((0, 9)),
        np.stack(actions) if actions else np.zeros((0, 7)), bool(success) and bool(actions),
        None if success else expert.phase,
    )  # fmt: skip


def render_episode(env: LiberoTask, ep: LiberoEpisode, size: int) -> dict[str, Any]:
    """The frames of ``ep`` re-rendered from its MuJoCo states, in the official files' opengl
    convention (rows bottom-up): ``{obs key: uint8 [L, size, size, 3]}``."""
    sim = env.env.sim
    out: dict[str, list[npt.NDArray[np.uint8]]] = {k: [] for k in IMAGE_KEYS.values()}
    for state in ep.states:
        env.env.set_state(state)
        sim.forward()
        for cam, key in IMAGE_KEYS.items():
            out[key].append(np.asarray(sim.render(camera_name=cam, width=size, height=size)))
    return {k: np.stack(v).astype(np.uint8) for k, v in out.items()}


def collect_task(
    task: str, keep: int, seed: int, max_tries: int, image_size: int | None = None
) -> tuple[list[LiberoEpisode], list[LiberoEpisode]]:
    """Runs expert episodes of ``task`` from seeds ``seed * 100_003 + i`` until ``keep``
    succeeded or ``keep * max_tries`` ran; returns ``(kept, failed)``. With ``image_size``
    the kept episodes' frames are rendered."""
    camera = libero_camera(image_size) if image_size else None
    env = LiberoTask(task, camera=camera)
    kept: list[LiberoEpisode] = []
    failed: list[LiberoEpisode] = []
    try:
        for i in range(keep * max_tries):
            ep = _episode(env, seed * 100_003 + i)
            (kept if ep.success else failed).append(ep)
            if ep.success and image_size:
                ep.images = render_episode(env, ep, image_size)
            if len(kept) >= keep:
                break
    finally:
        env.close()
    return kept, failed


def _collect_star(args: tuple[Any, ...]) -> tuple[list[LiberoEpisode], list[LiberoEpisode]]:
    return collect_task(*args)


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _terminated(signum: int, frame: object) -> None:
    """SIGTERM in the parent: leave through the pool's context, which terminates the workers
    (the default action would end the parent alone and orphan them)."""
    raise KeyboardInterrupt


def task_file_bytes(
    task: str, kept: list[LiberoEpisode], stats: dict[str, Any], image_size: int | None
) -> bytes:
    """The HDF5 file of one task's kept episodes in the official layout, built in memory."""
    import h5py  # type: ignore[import-untyped]

    info = task_info(task)
    suite = info.suite
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f.attrs["written_by"] = f"{WRITTEN_BY} data libero"
        data = f.create_group("data")
        problem = {"problem_name": info.name.partition("/")[2], "domain_name": "robosuite",
                   "language_instruction": info.instruction}  # fmt: skip
        data.attrs["problem_info"] = json.dumps(problem)
        data.attrs["env_name"] = suite
        data.attrs["bddl_file_name"] = str(info.bddl.relative_to(info.bddl.parents[1]))
        kwargs = {"control_freq": int(CONTROL_HZ), "controller": "OSC_POSE",
                  "camera_names": list(IMAGE_KEYS), "camera_heights": image_size,
                  "camera_widths": image_size}  # fmt: skip
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": suite, "env_kwargs": kwargs})
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["num_demos"] = len(kept)
        data.attrs["total"] = int(sum(len(e.actions) for e in kept))
        data.attrs["tag"] = "libero-v1"
        data.attrs["object_slots"] = json.dumps(list(slot_names(suite)))
        data.attrs["expert_stats"] = json.dumps(stats)
        for i, e in enumerate(kept):
            g = data.create_group(f"demo_{i}")
            n = len(e.actions)
            g.create_dataset("actions", data=e.actions)
            g.create_dataset("states", data=e.states)
            g.create_dataset("robot_states", data=e.robot_states)
            g.create_dataset("rewards", data=np.eye(1, n, n - 1).reshape(n))
            g.create_dataset("dones", data=np.eye(1, n, n - 1, dtype=np.uint8).reshape(n))
            for k, v in e.obs.items():
                g.create_dataset(f"obs/{k}", data=v)
            g.create_dataset(
                "obs/ee_states", data=np.concatenate([e.obs["ee_pos"], e.obs["ee_ori"]], axis=1)
            )
            for key, frames in (e.images or {}).items():
                g.create_dataset(f"obs/{key}", data=frames, chunks=(1, *frames.shape[1:]),
                                 compression="gzip", compression_opts=4)  # fmt: skip
            g.attrs["num_samples"] = n
            g.attrs["seed"] = e.seed
            g.attrs["success_step"] = n
            g.attrs["instruction"] = info.instruction
    return buf.getvalue()


def _task_stats(kept: list[LiberoEpisode], failed: list[LiberoEpisode]) -> dict[str, Any]:
    """One task's expert figures: kept and failed episodes, success rate, mean steps of the
    kept ones, and how many failures ended in each expert phase."""
    phases: dict[str, int] = {}
    for ep in failed:
        phases[str(ep.failed_phase)] = phases.get(str(ep.failed_phase), 0) + 1
    steps = [len(ep.actions) for ep in kept]
    return {"kept": len(kept), "failed": len(failed),
            "success_rate": len(kept) / max(1, len(kept) + len(failed)),
            "mean_steps": float(np.mean(steps)) if steps else None,
            "failed_phases": phases}  # fmt: skip


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="elasticflow data libero",
        description="Scripted-expert LIBERO demonstrations -> the official LIBERO HDF5 layout"
        " (one file per task in --out).",
    )
    count = {"check": check_count}
    p.add_argument("--tasks", default="libero_object",
                   help=f"a suite ({', '.join(SUITE_NAMES[:5])}, ...), SUITE/NAME or"
                   " SUITE/INDEX, comma-separated")  # fmt: skip
    add_option(p, "--episodes-per-task", 50, "kept episodes per task", **count, low=1,
               high=10_000)  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder (one .hdf5 file per task)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an --out folder this command wrote")  # fmt: skip
    p.add_argument("--images", action="store_true",
                   help="render agentview and wrist frames of the kept episodes")  # fmt: skip
    add_option(p, "--image-size", 128, "image side in pixels", **count, low=8, high=512)
    add_option(p, "--max-tries", 3, "attempts per kept episode, at most", **count, low=1,
               high=1000)  # fmt: skip
    add_option(p, "--workers", 0, "processes (0: number of cores)")
    return p


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / MARKER).is_file():
            raise ValueError(f"--out: {out} holds files this command did not write; choose "
                             "another folder")  # fmt: skip
        if not overwrite:
            raise ValueError(f"--out: {out} exists; pass --overwrite to replace it")


def _write_folder(out: Path, files: dict[str, bytes], summary: dict[str, Any]) -> None:
    """Writes ``files`` into a temporary sibling folder, then renames it to ``out`` (an old
    folder of this command's is replaced only after the new one is complete)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
        (tmp / MARKER).write_text(json.dumps(summary, indent=1) + "\n")
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def main(argv: list[str] | None = None) -> int:
    """``elasticflow data libero ...``; returns the exit code."""
    args = _parser().parse_args(argv)
    out = Path(args.out)
    try:
        _check_out(out, args.overwrite)
        require_libero()
        tasks = LIBERO.resolve_tasks(args.tasks)
        from elasticflow.benchmark.libero_expert import expert_supported

        for t in tasks:
            if not expert_supported([list(p) for p in task_info(t).goal]):
                raise ValueError(f"--tasks: the scripted expert has no plan for {t}'s goal "
                                 f"{task_info(t).goal}")  # fmt: skip
    except (ValueError, ImportError) as e:
        print(f"elasticflow data: {e}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    t0 = time.perf_counter()
    size = args.image_size if args.images else None
    jobs = [(t, args.episodes_per_task, args.seed, args.max_tries, size) for t in tasks]
    workers = min(args.workers or os.cpu_count() or 1, len(jobs))
    ctx = mp.get_context("spawn")
    results = []
    old = signal.signal(signal.SIGTERM, _terminated)  # the pool's workers end with the command
    try:
        with ctx.Pool(workers, initializer=_ignore_sigint) as pool:
            for r in tqdm(pool.imap(_collect_star, jobs), total=len(jobs), desc="tasks",
                          unit="task"):  # fmt: skip
                results.append(r)
    finally:
        signal.signal(signal.SIGTERM, old)
    files: dict[str, bytes] = {}
    summary: dict[str, Any] = {"command": "elasticflow data libero " + " ".join(
        sys.argv[3:] if argv is None else argv), "tasks": {}}  # fmt: skip
    short = []
    for task, (kept, failed) in zip(tasks, results, strict=True):
        stats = _task_stats(kept, failed)
        summary["tasks"][task] = stats
        if len(kept) < args.episodes_per_task:
            short.append(task)
        if kept:
            name = task.partition("/")[2]
            files[f"{name}_demo.hdf5"] = task_file_bytes(task, kept, stats, size)
    summary["seconds"] = time.perf_counter() - t0
    if not files:
        print("elasticflow data: no expert episode succeeded; nothing was written",
              file=sys.stderr)  # fmt: skip
        return 1
    try:
        _write_folder(out, files, summary)
    except OSError as e:
        print(f"elasticflow data: --out: {e}", file=sys.stderr)
        return 2
    print(f"{'task':70s} {'kept':>5s} {'failed':>6s} {'mean steps':>10s}")
    for task, s in summary["tasks"].items():
        ms = "-" if s["mean_steps"] is None else f"{s['mean_steps']:.1f}"
        print(f"{task[:70]:70s} {s['kept']:5d} {s['failed']:6d} {ms:>10s}")
    n = sum(s["kept"] for s in summary["tasks"].values())
    print(f"wrote {out}: {n} demonstrations of {len(files)} tasks, {summary['seconds']:.0f} s")
    if short:
        print(f"warning: fewer than {args.episodes_per_task} successes for: {', '.join(short)}")
    return 0
