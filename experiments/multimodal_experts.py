"""Checks the two-route scripted experts of issue 20 (``elasticflow.benchmark.multimodal``).

For every task of ``MULTIMODAL_TASKS``: each route expert alone and the average expert, on the
same ``--episodes`` initial states (``task_seed(seed, task, i)``), each episode up to
``MAX_EPISODE_STEPS`` steps or Meta-World's success flag. Per task and expert it records the
successes, the :class:`ModeTracker` label of every episode (each route's episodes should carry
its own mode), the blocked count and the mean steps to success.

``.venv/bin/python experiments/multimodal_experts.py [--episodes 20] [--seed 0]
[--tasks a,b] [--out docs/multimodal/experts.json]`` prints a table and writes the JSON (with
the command in it). Budget on the 2-core development machine: about a minute per task.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

from elasticflow.benchmark.metaworld import MAX_EPISODE_STEPS, MetaWorldTask, task_seed
from elasticflow.benchmark.multimodal import (
    MULTIMODAL_TASKS,
    Expert,
    ModeTracker,
    average_expert,
    mode_metrics,
    route_expert,
)


def run_episode(env: MetaWorldTask, expert: Expert, seed: int) -> dict[str, Any]:
    """One episode from ``seed``: success, steps, the tracker's mode label."""
    tracker = ModeTracker(env.task)
    state = env.reset(seed).state
    tracker.update(state)
    for step in range(1, MAX_EPISODE_STEPS + 1):
        r = env.step(expert.get_action(state))
        state = r.state
        tracker.update(state)
        if r.success:
            return {"success": True, "steps": step, "mode": tracker.mode}
    return {"success": False, "steps": MAX_EPISODE_STEPS, "mode": tracker.mode}


def check_task(task: str, episodes: int, seed: int) -> dict[str, Any]:
    """Every route expert and the average on ``episodes`` initial states of ``task``."""
    env = MetaWorldTask(task)
    tm = MULTIMODAL_TASKS[task]
    experts: dict[str, Expert] = {m: route_expert(task, m) for m in tm.modes}
    experts["average"] = average_expert(task)
    out: dict[str, Any] = {"modes": list(tm.modes), "control": tm.control, "note": tm.note}
    for name, expert in experts.items():
        t0 = time.perf_counter()
        eps = [run_episode(env, expert, task_seed(seed, task, i)) for i in range(episodes)]
        labels = [e["mode"] for e in eps]
        ok = [e["success"] for e in eps]
        won_steps = [e["steps"] for e in eps if e["success"]]
        out[name] = {
            "successes": sum(ok),
            "episodes": episodes,
            "labels": dict(Counter(labels)),
            "labels_correct": sum(1 for m in labels if m == name) if name in tm.modes else None,
            "blocked": labels.count("blocked"),
            "mean_steps_to_success": (sum(won_steps) / len(won_steps)) if won_steps else None,
            "metrics": mode_metrics(labels, ok, tm.modes),
            "per_episode": eps,
            "seconds": round(time.perf_counter() - t0, 2),
        }
    return out


def verdict(task: str, r: dict[str, Any]) -> str:
    """ "ok" when the task meets issue 20's targets (>= 19/20 per route, labels right, the
    average at 0 on wall/dial tasks and succeeding on controls), else what misses."""
    n = r["average"]["episodes"]
    need = n - max(1, n // 20)
    miss = []
    for m in r["modes"]:
        if r[m]["successes"] < need or r[m]["labels_correct"] < need:
            miss.append(f"{m} route")
    avg = r["average"]["successes"]
    if r["control"] and avg < need:
        miss.append("control average fails")
    if not r["control"] and avg > 0:
        miss.append("average succeeds")
    return "ok" if not miss else "; ".join(miss)


def main(argv: list[str] | None = None) -> int:
    """Runs the check and writes the JSON; exit 0 when every task meets the targets."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tasks", default=",".join(MULTIMODAL_TASKS))
    p.add_argument("--out", type=Path, default=Path("docs/multimodal/experts.json"))
    a = p.parse_args(argv)
    command = shlex.join(["python", "experiments/multimodal_experts.py", *(argv or sys.argv[1:])])
    tasks = [t.strip() for t in a.tasks.split(",") if t.strip()]
    results: dict[str, Any] = {}
    print(f"{'task':<22} {'route A':>14} {'route B':>14} {'average':>9}  labels A/B  verdict")
    for task in tasks:
        r = check_task(task, a.episodes, a.seed)
        r["verdict"] = verdict(task, r)
        results[task] = r
        ma, mb = r["modes"]
        print(
            f"{task:<22} {ma:>5} {r[ma]['successes']:>3}/{a.episodes:<3} "
            f"{mb:>5} {r[mb]['successes']:>3}/{a.episodes:<3} {r['average']['successes']:>5}/"
            f"{a.episodes:<3} {r[ma]['labels_correct']:>3}/{r[mb]['labels_correct']:<3}   "
            f"{r['verdict']}  (average labels {r['average']['labels']})",
            flush=True,
        )
    doc = {"command": command, "episodes": a.episodes, "seed": a.seed,
           "max_episode_steps": MAX_EPISODE_STEPS, "tasks": results}  # fmt: skip
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"wrote {a.out}")
    return 0 if all(r["verdict"] == "ok" for r in results.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
