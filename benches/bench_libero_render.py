"""What a LIBERO step costs on this machine: physics alone, and each camera's frame rendered
(Mesa's software EGL here), side by side in one run on the same scene and initial state.

    .venv/bin/python benches/bench_libero_render.py [--task libero_object/0] [--frames 20]
        [--json docs/libero/render.json]

Prints, per image size, the physics step (ms), the agentview and wrist frames (ms, one reused
renderer each, after warm-up) and the ratio of a both-camera step to a physics step: what
sizes the camera matrix of docs/libero.md (recording, evaluation).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def _ms(fn: object, n: int) -> float:
    """Median wall time of ``n`` calls of ``fn`` (ms), after 3 warm-up calls."""
    for _ in range(3):
        fn()  # type: ignore[operator]
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def _measure(task: str, size: int, frames: int) -> dict[str, float]:
    """One image size: the physics step and each camera's frame (ms, medians)."""
    from elasticflow.benchmark.libero import LiberoTask
    from elasticflow.config import Camera

    env = LiberoTask(task, camera=Camera("agentview", size))
    try:
        env.reset(0)
        noop = np.array([0, 0, 0, 0, 0, 0, -1.0])
        sim = env.env.sim
        step = _ms(lambda: env.step(noop), frames)
        agent = _ms(lambda: sim.render(camera_name="agentview", width=size, height=size), frames)
        wrist = _ms(lambda: sim.render(camera_name="robot0_eye_in_hand", width=size,
                                       height=size), frames)  # fmt: skip
    finally:
        env.close()
    return {"size": size, "physics_step_ms": step, "agentview_ms": agent, "wrist_ms": wrist,
            "both_cameras_step_over_physics": (step + agent + wrist) / step}  # fmt: skip


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="libero_object/0")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--sizes", default="64,128")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    from elasticflow.benchmark.libero import LIBERO

    task = LIBERO.resolve_tasks(args.task)[0]
    rows = [_measure(task, int(s), args.frames) for s in args.sizes.split(",")]
    for row in rows:
        ratio = row["both_cameras_step_over_physics"]
        print(f"{row['size']:4d} px: physics step {row['physics_step_ms']:6.1f} ms, agentview "
              f"{row['agentview_ms']:6.1f} ms, wrist {row['wrist_ms']:6.1f} ms; a step with both"
              f" frames costs {ratio:.1f}x a physics step")  # fmt: skip
    if args.json is not None:
        out = {"task": task, "frames": args.frames, "rows": rows,
               "command": "benches/bench_libero_render.py " + " ".join(
                   f"--{k} {v}" for k, v in (("task", args.task), ("frames", args.frames),
                                              ("sizes", args.sizes))),
               "load_average": os.getloadavg()}  # fmt: skip
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
