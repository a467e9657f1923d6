"""Slow replanning (issue 20): the plan arrives 0, 2, 4 or 8 control steps late, and the next
request goes out when it arrives, so the policy replans every max(1, L) steps.

8 steps = 100 ms, a large model's latency. Time is simulated: ``elasticflow eval --latency MS``
(docs/design.md section 7), 12.5 ms per step. While a chunk is on its way, the robot executes
what was scheduled, and the rows of the late chunk that are already past are dropped, as on a
robot. Rows, per model:

- ``head``: the policy's own horizon head picks ``T`` per call;
- ``T0.2``, ``T1.0``: ``T`` forced to 0.2 s or 1.0 s (``--horizon``);
- ``head-hard``: the head, with the runner switching to a late chunk at once instead of the
  scheduler's 4-step cross-fade (``--blend-steps 0``).
- ``head-ep``: the head, with one sampler-noise draw per episode instead of one per chunk
  (``--noise episode``), so that successive chunks of a sampling policy follow one route.

Models:

- ``mt50``: the shipped MT50 policy (``--model default``), all 50 tasks, 10 episodes per task.
- ``new``, ``nohz``, ``short``: the shipped recipe at 6,000 steps (the shipped policy had
  24,000), and the no-horizon and fixed-short models of docs/metaworld/recipe/, trained alike:
  trainings ``new``, ``no-horizon`` and ``fixed-short`` of ``experiments/recipe_ablations.py``,
  which ``run`` trains first when ``runs/recipe/<training>/last`` is missing (needs
  ``data/metaworld_mt50.hdf5``). On MT50 as ``mt50``. ``nohz`` and ``short`` have only ``head``
  and ``head-hard``: the first has no horizon input to force, the second was trained at 0.2 s.
- ``unif``: the shipped recipe at 6,000 steps with ``T`` drawn uniformly in [0.2, 1.0] s in
  training instead of the elastic label (``train.horizon=uniform``, the multimodal fix of
  docs/multimodal.md); it has no trained horizon head, so ``head`` runs at the middle of the
  range, 0.6 s. Training ``uniform-horizon`` of ``experiments/recipe_ablations.py``.
- ``mm``: the shipped multimodal policy (``--model elasticflow-multimodal``: ElasticFlow trained
  with ``T`` uniform, so its ``head`` rows run at 0.6 s), the seven tasks of docs/multimodal.md,
  50 episodes per task.
- ``mmlabel``: the label-conditioned multimodal policy shipped before it (``ef12k-s0``; its rows
  ran as ``--model elasticflow-multimodal`` then, each JSON's ``config.model_note`` says so).
- ``mmboth``: uniform-``T`` chunks with a horizon head trained on the label beside them
  (``ef-uTh12k-s1`` of experiments/multimodal.py, trained by its ``run``), at the head's ``T``.

Usage::

    .venv/bin/python experiments/slow_replanning.py list
    .venv/bin/python experiments/slow_replanning.py run ROW [ROW ...]  # e.g. mt50-head-d8
    .venv/bin/python experiments/slow_replanning.py run all
    .venv/bin/python experiments/slow_replanning.py run --train-threads 1 nohz-head-d8
    .venv/bin/python experiments/slow_replanning.py table              # docs/slow-replanning.md
    .venv/bin/python experiments/slow_replanning.py plot               # docs/slow_replanning/
    .venv/bin/python experiments/slow_replanning.py trace mm --task push-wall-v3  # the grasp

Each row writes ``docs/slow_replanning/<row>.json``, whose ``config.command`` is its command.
``run`` skips a row whose JSON exists.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any, NamedTuple

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "slow_replanning"
BIN = ".venv/bin/elasticflow"
STEP_MS = 12.5
DELAYS = (0, 2, 4, 8)
#: variant -> extra eval flags
VARIANTS: dict[str, list[str]] = {
    "head": [],
    "T0.2": ["--horizon", "0.2"],
    "T1.0": ["--horizon", "1.0"],
    "head-hard": ["--blend-steps", "0"],
    # one sampler-noise draw per episode instead of per chunk: successive chunks keep one route
    "head-ep": ["--noise", "episode"],
}


class Model(NamedTuple):
    spec: str  # --model
    tasks: str  # --tasks
    episodes: int  # per task
    delays: tuple[int, ...]  # control steps late
    variants: tuple[str, ...] = tuple(VARIANTS)
    training: str | None = None  # an experiments/recipe_ablations.py training, trained if missing
    #: trained with T uniform (no horizon head): its "head" rows run at 0.6 s, the range's middle
    no_head: bool = False


def variant_label(model: Model, variant: str) -> str:
    """The variant as tables and plots show it: ``head`` is ``T0.6`` for a model without a
    trained horizon head."""
    return variant.replace("head", "T0.6") if model.no_head else variant


RECIPE_RUNS = Path("runs") / "recipe"
MODELS: dict[str, Model] = {
    "mt50": Model("default", "mt50", 10, DELAYS),
    "mm": Model("elasticflow-multimodal", "multimodal", 50, DELAYS, no_head=True),
    # the label-conditioned ef12k-s0, shipped as elasticflow-multimodal before the uniform-T one
    # (its rows ran as --model elasticflow-multimodal then; this checkpoint is the same policy)
    "mmlabel": Model("runs/multimodal/ef12k-s0/last", "multimodal", 50, DELAYS),
    # both horizon uses (experiments/multimodal.py's ef-uTh12k): chunks at uniform T, seed 1 as
    # the shipped one, and a horizon head trained on the elastic labels
    "mmboth": Model("runs/multimodal/ef-uTh12k-s1/last", "multimodal", 50, DELAYS,
                    ("head", "T0.2", "T1.0", "head-hard")),
    # the shipped policy's recipe at the ablations' 6,000 steps (the shipped one had 24,000)
    "new": Model(str(RECIPE_RUNS / "new" / "last"), "mt50", 10, DELAYS, training="new"),
    "nohz": Model(str(RECIPE_RUNS / "no-horizon" / "last"), "mt50", 10, DELAYS,
                  ("head", "head-hard"), "no-horizon"),
    "short": Model(str(RECIPE_RUNS / "fixed-short" / "last"), "mt50", 10, DELAYS,
                   ("head", "head-hard"), "fixed-short"),
    # T uniform in training: "head" runs at the middle of the range, 0.6 s (no head is trained)
    "unif": Model(str(RECIPE_RUNS / "uniform-horizon" / "last"), "mt50", 10, DELAYS,
                  ("head", "T0.2", "T1.0"), "uniform-horizon", no_head=True),
}  # fmt: skip


def rows() -> list[str]:
    return [f"{m}-{v}-d{d}" for m, spec in MODELS.items() for v in spec.variants
            for d in spec.delays]  # fmt: skip


def parse_row(row: str) -> tuple[str, str, int]:
    """``<model>-<variant>-d<L>`` -> (model, variant, L)."""
    model, _, rest = row.partition("-")
    variant, sep, delay = rest.rpartition("-d")
    if model not in MODELS or variant not in VARIANTS or not sep or not delay.isdigit():
        raise ValueError(
            f"row {row!r}: expected MODEL-VARIANT-dL with MODEL in {', '.join(MODELS)}, "
            f"VARIANT in {', '.join(VARIANTS)}"
        )
    if int(delay) not in MODELS[model].delays:
        raise ValueError(f"row {row!r}: {model} is measured at delays {MODELS[model].delays}")
    if variant not in MODELS[model].variants:
        raise ValueError(f"row {row!r}: {model} has the variants {MODELS[model].variants}")
    return model, variant, int(delay)


def eval_command(row: str) -> list[str]:
    model, variant, delay = parse_row(row)
    spec, tasks, episodes = MODELS[model][:3]
    latency = "none" if delay == 0 else f"{delay * STEP_MS:g}"
    return [BIN, "eval", "--model", spec, "--tasks", tasks, "--episodes", str(episodes),
            "--latency", latency, "--replan-every", str(max(1, delay)), *VARIANTS[variant],
            "--json", str((OUT / f"{row}.json").relative_to(ROOT)), "--name", row]  # fmt: skip


def run(row: str, threads: int = 0) -> int:
    """Evaluates the row (training its model first when it is a missing recipe training)."""
    out = OUT / f"{row}.json"
    if out.exists():
        print(f"{row}: {out} exists, skipped")
        return 0
    model = MODELS[parse_row(row)[0]]
    if model.training is not None and not (ROOT / model.spec).exists():
        cmd = [sys.executable, "experiments/recipe_ablations.py", "train", model.training,
               "--threads", str(threads)]  # fmt: skip
        print("+", shlex.join(cmd), flush=True)
        if subprocess.run(cmd, cwd=ROOT).returncode:
            return 1
    OUT.mkdir(parents=True, exist_ok=True)
    cmd = eval_command(row)
    print("+", shlex.join(cmd), flush=True)
    return subprocess.run(cmd, cwd=ROOT).returncode


def success(result: dict[str, Any], model: str) -> tuple[float, float, int]:
    """(success, binomial standard error, episodes) pooled over the tasks that count: every
    task on MT50; the five wall and dial tasks (not the controls) on the multimodal set."""
    from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS

    tasks = [v for t, v in result["tasks"].items()
             if MODELS[model].tasks == "mt50" or not MULTIMODAL_TASKS[t].control]  # fmt: skip
    n = sum(v["episodes"] for v in tasks)
    p = sum(v["success_rate"] * v["episodes"] for v in tasks) / max(n, 1)
    return p, math.sqrt(p * (1 - p) / max(n, 1)), n


def _load(row: str) -> dict[str, Any] | None:
    p = OUT / f"{row}.json"
    return json.loads(p.read_text()) if p.exists() else None


def table() -> int:
    """One markdown table per model: success +- standard error by variant and delay, and the
    late rows dropped per episode."""
    for model, m in MODELS.items():
        spec, tasks, episodes, delays, variants = m[:5]
        print(f"\n{model} (`--model {spec} --tasks {tasks} --episodes {episodes}`):\n")
        print("| variant | " + " | ".join(f"{d} steps late ({d * STEP_MS:g} ms)" for d in delays)
              + " |")  # fmt: skip
        print("| --- |" + " --- |" * len(delays))
        for v in variants:
            cells = []
            for d in delays:
                r = _load(f"{model}-{v}-d{d}")
                if r is None:
                    cells.append("-")
                    continue
                p, se, _ = success(r, model)
                cells.append(f"{100 * p:.1f} +- {100 * se:.1f} %, jerk {r['jerk_mean']:.3g}")
            print(f"| {variant_label(m, v)} | " + " | ".join(cells) + " |")
    return 0


def plot(out: Path) -> int:
    """Success against delay, one line per variant, one panel per model with a measured row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = {m: spec for m, spec in MODELS.items() if any(_load(r) for r in rows()
                                                          if r.startswith(f"{m}-"))}  # fmt: skip
    cols = min(4, len(shown))
    rows_ = math.ceil(len(shown) / cols)
    fig, axes = plt.subplots(rows_, cols, figsize=(4.2 * cols, 3.2 * rows_), squeeze=False,
                             sharey=True)  # fmt: skip
    for ax in axes.flat[len(shown) :]:
        ax.set_visible(False)
    for ax, (model, m) in zip(axes.flat, shown.items(), strict=False):
        spec, tasks, _, delays, variants = m[:5]
        for v in variants:
            pts = [(d, success(r, model)) for d in delays if (r := _load(f"{model}-{v}-d{d}"))]
            if not pts:
                continue
            xs = [d for d, _ in pts]
            ys = [100 * s[0] for _, s in pts]
            es = [100 * 1.96 * s[1] for _, s in pts]
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=variant_label(m, v),
                        ls="--" if "hard" in v else "-")  # fmt: skip
        ax.set_xticks(list(delays))
        ax.set_xlabel("plan arrives L control steps late (12.5 ms each); replan every max(1, L)")
        ax.set_ylabel("success, % (95 % interval)")
        title = "MT50" if tasks == "mt50" else "wall and dial tasks"
        ax.set_title(f"{title}: --model {spec}", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.xaxis.label.set_size(7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"wrote {out}")
    return 0


class _Tracer:
    """A learned evaluation policy that keeps, for every planning call of a one-episode wave,
    the state it planned from ``[39]`` and the chunk's rows ``[N, 4]``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.calls: list[tuple[Any, Any]] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def plan(
        self, tasks: Any, states: Any, instructions: Any, noise: Any = None, images: Any = None
    ) -> Any:
        rows = self.inner.plan(tasks, states, instructions, noise, images)
        self.calls.append((states[0].copy(), rows[0]))
        return rows


def _held(state: Any) -> bool:
    """The scripted puck experts' rule: the hand within 4 cm of the puck in xy and in z."""
    import numpy as np

    hand, puck = state[0:3], state[4:7]
    return bool(np.linalg.norm(hand[:2] - puck[:2]) <= 0.04 and abs(hand[2] - puck[2]) <= 0.04)


#: "High above the puck" in a trace (m): the scripted expert keeps its gripper open there (it
#: closes within 10 cm of the puck, as the hand comes down to 3 cm above it).
HIGH_M = 0.1


def _trace_episode(calls: list[tuple[Any, Any]], delay: int, success: bool) -> dict[str, Any]:
    """One episode's outcome from its planning calls: ``success``, ``lost`` (held at a call,
    then more than 6 cm away in xy at a later one), ``never_held`` or ``held_failed``; the call
    of the first grasp and the gripper command executed from each call (its rows ``delay``
    onwards, mean of column 3; ``grip_high`` its mean over the calls made more than
    :data:`HIGH_M` above the puck), ``turn_height_m`` (the hand's height above the puck at the
    last call before it moved more than 2.5 cm away in xy, having come within 1.5 cm: a turn to
    the carry without the puck; None if it never did), and the hand's distance to the puck at
    each call (xy, and height above it; m)."""
    import numpy as np

    held = [_held(st) for st, _ in calls]
    first = held.index(True) if any(held) else None
    lost = first is not None and any(
        float(np.linalg.norm(st[0:2] - st[4:6])) > 0.06 for st, _ in calls[first:]
    )
    outcome = ("success" if success else "lost" if lost else "never_held" if first is None
               else "held_failed")  # fmt: skip
    grip = [round(float(np.mean(r[delay : delay + max(1, delay), 3])), 2) if len(r) > delay
            else None for _, r in calls]  # fmt: skip
    d_xy = [round(float(np.linalg.norm(st[0:2] - st[4:6])), 3) for st, _ in calls]
    d_z = [round(float(st[2] - st[6]), 3) for st, _ in calls]
    high = [g for g, z in zip(grip, d_z, strict=True) if g is not None and z > HIGH_M]
    turn = None  # the height the hand turned away at, after it came over the puck
    near = next((i for i, v in enumerate(d_xy) if v < 0.015), None)
    if near is not None:
        turn = next((d_z[i - 1] for i in range(near + 1, len(d_xy)) if d_xy[i] > 0.025), None)
    return {"outcome": outcome, "first_held_call": first, "calls": len(calls),
            "grip_high": round(float(np.mean(high)), 3) if high else None,
            "turn_height_m": turn, "grip": grip,
            "hand_puck_xy_m": d_xy, "hand_above_puck_m": d_z}  # fmt: skip


def trace(model: str, task: str, delays: list[int], episodes: int, overwrite: bool = False) -> int:
    """Runs ``episodes`` one-episode waves of a puck task per delay (initial-state seeds 1..E,
    the default variant) and prints how each ended: the question is whether late plans lose
    the puck before or after the grasp."""
    from collections import Counter
    from dataclasses import replace

    from elasticflow.benchmark.evaluate import EvalSettings, make_policy, run_task

    path = OUT / f"trace_{model}_{task}.json"
    if path.exists() and not overwrite:
        print(f"trace: {path.relative_to(ROOT)} exists; --overwrite replaces it", file=sys.stderr)
        return 2
    spec = MODELS[model].spec
    base = EvalSettings(model=spec, episodes=1, lockstep=1)
    policy = _Tracer(make_policy(base))
    out: dict[str, Any] = {"model": model, "spec": spec, "task": task, "delays": {}}
    for delay in delays:
        latency = "none" if delay == 0 else f"{delay * STEP_MS:g}"
        settings = replace(base, latency=latency, replan_every=max(1, delay))
        eps = []
        for e in range(episodes):
            policy.calls = []
            r = run_task(task, replace(settings, seed=1 + e), policy)
            eps.append(_trace_episode(policy.calls, delay, bool(r["success"][0])))
        count = Counter(ep["outcome"] for ep in eps)
        high = [ep["grip_high"] for ep in eps if ep["grip_high"] is not None]
        mean_high = round(sum(high) / len(high), 3) if high else None
        turns = sorted(ep["turn_height_m"] for ep in eps if ep["turn_height_m"] is not None)
        print(f"{model} {task} {delay} steps late: {dict(count)}; gripper command while the "
              f"hand is over {HIGH_M * 100:g} cm above the puck: {mean_high}; turned away "
              f"over the puck at heights (m) {turns}", flush=True)  # fmt: skip
        out["delays"][str(delay)] = {"outcomes": dict(count), "grip_high": mean_high,
                                     "turn_heights_m": turns, "episodes": eps}  # fmt: skip
    cmd = ["python", "experiments/slow_replanning.py", "trace", model, "--task", task,
           "--delays", *map(str, delays), "--episodes", str(episodes)]  # fmt: skip
    out["command"] = shlex.join(cmd)
    path.write_text(json.dumps(out, indent=1))
    print(f"wrote {path.relative_to(ROOT)}")
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list")
    r = sub.add_parser("run")
    r.add_argument("rows", nargs="+")
    r.add_argument("--train-threads", type=int, default=0,
                   help="torch threads of a training this run starts (0: every core)")  # fmt: skip
    sub.add_parser("table")
    pp = sub.add_parser("plot")
    pp.add_argument("--out", type=Path, default=OUT / "success_vs_delay.png")
    t = sub.add_parser("trace", help="how late plans fail on a puck task: grasp or carry")
    t.add_argument("model", choices=list(MODELS))
    t.add_argument("--task", default="push-wall-v3",
                   choices=["push-wall-v3", "pick-place-wall-v3"])  # fmt: skip
    t.add_argument("--delays", type=int, nargs="+", default=[0, 8])
    t.add_argument("--episodes", type=int, default=10)
    t.add_argument("--overwrite", action="store_true", help="replace an existing trace JSON")
    args = p.parse_args()
    if args.cmd == "trace":
        if args.episodes < 1 or any(d < 0 or d > 64 for d in args.delays):
            print("trace: --episodes must be >= 1 and each delay in 0..64", file=sys.stderr)
            return 2
        return trace(args.model, args.task, args.delays, args.episodes, args.overwrite)
    if args.cmd == "list":
        print("\n".join(rows()))
        return 0
    if args.cmd == "table":
        return table()
    if args.cmd == "plot":
        OUT.mkdir(parents=True, exist_ok=True)
        return plot(args.out)
    todo = rows() if args.rows == ["all"] else args.rows
    for row in todo:
        try:
            parse_row(row)
        except ValueError as e:
            print(e, file=sys.stderr)
            return 2
    return max((run(row, args.train_threads) for row in todo), default=0)


if __name__ == "__main__":
    raise SystemExit(main())
