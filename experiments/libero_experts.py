"""Measures the scripted LIBERO experts (``python/elasticflow/benchmark/libero_expert.py``).

For every task of a LIBERO suite it runs :class:`LiberoExpert` from the suite's official initial
states (the first ``--episodes`` of the 50), and optionally from ``--random-resets`` seeded
``env.reset()`` states as well, with the community protocol: 10 no-op settling steps
(``[0, 0, 0, 0, 0, 0, -1]``) after the state is set, then at most the suite's step limit
(220 libero_spatial, 280 libero_object, 300 libero_goal, 520 libero_10, 400 libero_90), stopping
at the environment's own success check. Per task it records the successes, the mean steps to
success and the expert's phase at every failure, prints a table and writes the JSON (with the
command line in it) after every task.

``python experiments/libero_experts.py --suite libero_object [--tasks 0,3] [--episodes 50]
[--random-resets 10] --json docs/libero/experts/libero_object.json``

Needs a Python with LIBERO (``libero``), robosuite 1.4 and MuJoCo; the expert module is loaded
from its file path, not through ``import elasticflow``. Budget on the 2-core development machine:
1 to 3 s per episode (physics only, no cameras).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shlex
import sys
import time
from collections import Counter
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
EXPERT_PATH = ROOT / "python" / "elasticflow" / "benchmark" / "libero_expert.py"
STEP_LIMITS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}
SETTLE_STEPS = 10
NOOP = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float32)


def load_expert_module() -> ModuleType:
    """Imports ``libero_expert.py`` from its path (no ``elasticflow`` package import)."""
    spec = importlib.util.spec_from_file_location("libero_expert", EXPERT_PATH)
    if spec is None or spec.loader is None:
        raise ImportError(EXPERT_PATH)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def make_env(suite: Any, index: int) -> Any:
    """A physics-only LIBERO environment (no cameras) for task ``index`` of ``suite``."""
    from libero.libero import get_libero_path
    from libero.libero.envs.env_wrapper import ControlEnv

    task = suite.get_task(index)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    return ControlEnv(bddl_file_name=bddl, use_camera_obs=False, has_offscreen_renderer=False)


def run_episode(
    env: Any, expert: Any, limit: int, init_state: Any | None, seed: int, trace: bool
) -> dict[str, Any]:
    """One episode, from ``init_state`` or else from ``env.reset()`` after ``env.seed(seed)``."""
    env.seed(seed)
    obs = env.reset()
    if init_state is not None:
        obs = env.set_init_state(init_state)
    for _ in range(SETTLE_STEPS):
        obs, _, _, _ = env.step(NOOP)
    expert.reset(obs)
    phase = expert.phase
    for step in range(1, limit + 1):
        action = expert.act(obs)
        if trace and expert.phase != phase:
            print(f"    step {step:3d}: {expert.phase}", flush=True)
        phase = expert.phase
        obs, _, _, _ = env.step(action)
        if env.check_success():
            return {"success": True, "steps": step, "phase": expert.phase}
    return {"success": False, "steps": limit, "phase": expert.phase}


def summarise(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    wins = [e["steps"] for e in episodes if e["success"]]
    return {
        "episodes": len(episodes),
        "successes": len(wins),
        "success_rate": len(wins) / len(episodes) if episodes else None,
        "mean_steps_success": float(np.mean(wins)) if wins else None,
        "failure_phases": dict(Counter(e["phase"] for e in episodes if not e["success"])),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--suite", required=True, choices=sorted(STEP_LIMITS))
    parser.add_argument("--tasks", default="", help="comma-separated task indices (default all)")
    parser.add_argument("--episodes", type=int, default=50, help="official initial states per task")
    parser.add_argument("--first", type=int, default=0, help="index of the first initial state")
    parser.add_argument("--random-resets", type=int, default=0, help="seeded env.reset() episodes")
    parser.add_argument("--json", type=Path, default=None, help="where to write the results")
    parser.add_argument("--trace", action="store_true", help="print every phase change")
    parser.add_argument("--verbose", action="store_true", help="print every episode")
    parser.add_argument("--shaped-gripper", action="store_true",
                        help="the gripper opening shaped to the grasp's width with holds (0), as"
                        " before 2026-12-25 (LiberoExpert(binary_gripper=False))")  # fmt: skip
    args = parser.parse_args(argv)

    from libero.libero import benchmark

    expert_module = load_expert_module()
    suite = benchmark.get_benchmark_dict()[args.suite]()
    limit = STEP_LIMITS[args.suite]
    indices = [int(t) for t in args.tasks.split(",") if t] or list(range(suite.n_tasks))
    command = shlex.join([sys.executable, *sys.argv]) if argv is None else shlex.join(argv)
    result: dict[str, Any] = {
        "suite": args.suite,
        "command": command,
        "step_limit": limit,
        "settle_steps": SETTLE_STEPS,
        "tasks": [],
    }
    started = time.time()
    print(f"{'task':>4}  {'official':>9}  {'steps':>6}  {'random':>7}  language / failures")
    for index in indices:
        task = suite.get_task(index)
        env = make_env(suite, index)
        expert = expert_module.LiberoExpert(env, binary_gripper=not args.shaped_gripper)
        states = suite.get_task_init_states(index)
        runs: dict[str, list[dict[str, Any]]] = {"official": [], "random": []}
        tick = time.time()
        plan = [(k, states[k], 0) for k in range(args.first, args.first + args.episodes)]
        plan += [(k, None, 1000 + k) for k in range(args.random_resets)]
        for k, state, seed in plan:
            if args.trace or args.verbose:
                print(f"  task {index} {'init' if state is not None else 'seed'} {k}", flush=True)
            episode = run_episode(env, expert, limit, state, seed, args.trace)
            episode["init" if state is not None else "seed"] = k if state is not None else seed
            runs["official" if state is not None else "random"].append(episode)
            if args.verbose:
                print(f"    -> {episode}", flush=True)
        goal = env.env.parsed_problem["goal_state"]
        env.close()
        row = {
            "index": index,
            "name": task.name,
            "language": task.language,
            "goal": goal,
            "official": summarise(runs["official"]),
            "random_resets": summarise(runs["random"]) if runs["random"] else None,
            "failures": [e for e in runs["official"] + runs["random"] if not e["success"]],
            "seconds": round(time.time() - tick, 1),
        }
        result["tasks"].append(row)
        official = row["official"]
        rnd = row["random_resets"]
        steps = official["mean_steps_success"]
        print(
            f"{index:>4}  {official['successes']:>4}/{official['episodes']:<4}  "
            f"{'-' if steps is None else round(steps):>6}  "
            f"{'-' if rnd is None else str(rnd['successes']) + '/' + str(rnd['episodes']):>7}  "
            f"{task.language}  {official['failure_phases'] or ''}"
            f"{'' if rnd is None or not rnd['failure_phases'] else rnd['failure_phases']}",
            flush=True,
        )
        result["seconds"] = round(time.time() - started, 1)
        result["summary"] = _totals(result["tasks"])
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(result, indent=1) + "\n")
    totals = result["summary"]
    print(f"official: {totals['official']}  random resets: {totals['random_resets']}")
    return 0


def _totals(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in ("official", "random_resets"):
        parts = [r[key] for r in rows if r[key] is not None]
        n = sum(p["episodes"] for p in parts)
        wins = sum(p["successes"] for p in parts)
        out[key] = {"episodes": n, "successes": wins, "success_rate": wins / n if n else None}
    return out


if __name__ == "__main__":
    raise SystemExit(main())
