"""The multimodal experiments of issue 20 (docs/design.md section 8b; docs/multimodal.md):
trainings on two-route scripted demonstrations and their evaluations with route labels.

Every experiment is a *training* (one ``elasticflow train`` command on the shipped recipe,
``--config metaworld``, written to ``runs/multimodal/<training>/``) and *rows* (one
``elasticflow eval`` command each on that training's ``last`` checkpoint, all seven tasks of
``--tasks multimodal``, written to ``docs/multimodal/<row>.json``). A row's JSON holds its own
eval command (``config.command``) and, added here, the training command, steps and wall-clock
(``config.train_command``, ``config.train_steps``, ``config.train_seconds``).

Data (``elasticflow data metaworld --tasks multimodal --seed 0``):

- ``data/multimodal_50.hdf5``: ``--modes all --episodes-per-task 50`` (25 initial states x 2
  strategies per task, 350 demonstrations);
- ``data/multimodal_10.hdf5``: ``--modes all --episodes-per-task 10`` (the low-data row);
- ``data/multimodal_first_50.hdf5``: ``--modes first --episodes-per-task 50`` (one strategy per
  task: the one-route control);
- ``data/multimodal_first_10.hdf5``: ``--modes first --episodes-per-task 10`` (the one-route
  control of the low-data row);
- ``data/multimodal_20.hdf5``, ``data/multimodal_first_20.hdf5``: the same at 20 per task (10
  initial states x 2 strategies; 20 initial states x 1), where the low-data row's control fell
  short of 90 % at 10.

Usage::

    .venv/bin/python experiments/multimodal.py list
    .venv/bin/python experiments/multimodal.py run ROW [ROW ...]   # trains any missing first
    .venv/bin/python experiments/multimodal.py table               # docs/multimodal.md's tables
    .venv/bin/python experiments/multimodal.py paths ROW [ROW ...]  # docs/multimodal/paths.png

``run`` skips a row whose JSON exists and a training whose ``last`` checkpoint exists. Rows are
``<training>__r<R>`` (a plan every R control steps), with ``-nfe<N>`` for a sampler of N steps
``-T<seconds>`` for a forced horizon and ``-w<scale>`` for a guidance scale.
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
OUT = ROOT / "docs" / "multimodal"
RUNS = Path("runs") / "multimodal"
BIN = ".venv/bin/elasticflow"
DATA = {"50": "data/multimodal_50.hdf5", "10": "data/multimodal_10.hdf5",
        "first": "data/multimodal_first_50.hdf5",
        "first10": "data/multimodal_first_10.hdf5", "20": "data/multimodal_20.hdf5",
        "first20": "data/multimodal_first_20.hdf5"}  # fmt: skip

#: MeanFlow steps of a training; the one-step baselines get EQUAL steps, the same wall-clock (a
#: MeanFlow step costs 1.87x a flow-matching step on this network, benches/bench_train_step.py,
#: as in experiments/recipe_ablations.py).
STEPS = 4000
EQUAL = round(STEPS * 1.87)
#: The shipped recipe's objective (meanflow, x-prediction), and the baselines' changes to it.
OBJECTIVES: dict[str, list[str]] = {
    "ef": [f"train.steps={STEPS}"],
    # the undertraining check: 3x the steps (the baselines at equal cost would need 22,440)
    "ef12k": [f"train.steps={3 * STEPS}"],
    "imf": [f"train.steps={STEPS}", "objective.kind=imf", "model.guidance_input=true"],
    "regression": [f"train.steps={EQUAL}", "objective.kind=regression",
                   "objective.prediction=u"],
    "cfm": [f"train.steps={EQUAL}", "objective.kind=cfm", "objective.prediction=u"],
    "cfm-x": [f"train.steps={EQUAL}", "objective.kind=cfm"],
    "diffusion": [f"train.steps={EQUAL}", "objective.kind=diffusion", "objective.prediction=u"],
    # the ladder: T drawn uniformly in [0.2, 1.0] s instead of the data's horizon label, which
    # differs between the two routes from one state (docs/multimodal.md, "The horizon label")
    "ef-uT": [f"train.steps={STEPS}", "train.horizon=uniform"],
    "cfm-uT": [f"train.steps={EQUAL}", "objective.kind=cfm", "objective.prediction=u",
               "train.horizon=uniform"],
    # regression with the same change: the mean given (state, T) is still the mean of the routes
    "regression-uT": [f"train.steps={EQUAL}", "objective.kind=regression",
                      "objective.prediction=u", "train.horizon=uniform"],
    # ... and on top of it, one change each (docs/multimodal.md, "The ladder")
    "ef-uT-rt75": [f"train.steps={STEPS}", "train.horizon=uniform",
                   "objective.r_neq_t_fraction=0.75"],
    "ef-uT-end25": [f"train.steps={STEPS}", "train.horizon=uniform",
                    "objective.endpoint_fraction=0.25"],
    "ef-uT-u": [f"train.steps={STEPS}", "train.horizon=uniform", "objective.prediction=u"],
    "ef-uT-tu": [f"train.steps={STEPS}", "train.horizon=uniform", "objective.time_dist=uniform"],
    # both horizon uses: chunks at uniform T (the route stays with the sampler) and a horizon
    # head trained on the elastic label (the policy still chooses its T at run time)
    "ef-uTh": [f"train.steps={STEPS}", "train.horizon=uniform", "train.head_labels=true"],
}  # fmt: skip
#: The same objectives at the cost of ``ef12k`` (3x): ``<objective>12k``, 22,440 steps for the
#: one-step baselines and 12,000 for the MeanFlow ones.
for _name, _over in list(OBJECTIVES.items()):
    if _name not in ("ef", "ef12k") and not _name.endswith("12k"):
        OBJECTIVES[f"{_name}12k"] = [f"train.steps={3 * int(_over[0].split('=')[1])}", *_over[1:]]


def training_overrides(training: str) -> list[str]:
    """``<objective>[-<data>]-s<seed>`` -> the overrides of its ``elasticflow train``."""
    name, _, seed = training.rpartition("-s")
    objective, _, data = name.partition("@")
    if objective not in OBJECTIVES or data not in ("", *DATA) or not seed.isdigit():
        raise ValueError(
            f"training {training!r}: expected OBJECTIVE[@DATA]-sSEED with OBJECTIVE in "
            f"{', '.join(OBJECTIVES)} and DATA in {', '.join(DATA)}"
        )
    return [*OBJECTIVES[objective], f"train.data=[{DATA[data or '50']}]", f"train.seed={seed}",
            "train.ckpt_every=1000", f"train.out_dir={RUNS / training}"]  # fmt: skip


def train_command(training: str, threads: int = 0) -> list[str]:
    """The training's command; ``threads`` > 0 pins torch to that many CPU threads (two
    single-thread trainings side by side train about 1.35x faster than one on both cores)."""
    return [BIN, "train", "--config", "metaworld", "--no-progress",
            *training_overrides(training),
            *([f"train.threads={threads}"] if threads > 0 else [])]  # fmt: skip


class Row(NamedTuple):
    training: str
    replan: int  # control steps between plans
    nfe: int | None  # sampler steps (None: the model's)
    horizon: float | None  # forced T, seconds (None: the model's horizon head)
    guidance: float | None  # guidance scale w (None: the model's)


def _number(text: str, kind: type[int] | type[float]) -> float | None:
    """``text`` as a positive ``kind``; None when empty; -1 when it is not one."""
    if not text:
        return None
    try:
        value = kind(text)
    except ValueError:
        return -1
    return value if value > 0 else -1


def parse_row(row: str) -> Row:
    """``<training>__r<R>[-nfe<N>][-T<seconds>][-w<scale>]`` -> its :class:`Row`."""
    training, sep, rest = row.partition("__r")
    rest, _, scale = rest.partition("-w")
    rest, _, horizon = rest.partition("-T")
    replan, _, nfe = rest.partition("-nfe")
    steps = _number(nfe, int)
    parsed = Row(
        training,
        int(replan) if replan.isdigit() else -1,
        None if steps is None else int(steps),
        _number(horizon, float),
        _number(scale, float),
    )
    if not sep or -1 in parsed[1:]:
        raise ValueError(f"row {row!r}: expected TRAINING__rR[-nfeN][-TSECONDS][-wSCALE]")
    training_overrides(training)
    return parsed


def eval_command(row: str, episodes: int) -> list[str]:
    training, replan, nfe, horizon, guidance = parse_row(row)
    cmd = [BIN, "eval", "--model", str(RUNS / training / "last"), "--tasks", "multimodal",
           "--episodes", str(episodes), "--replan-every", str(replan), "--coverage", "10",
           "--json", str(OUT.relative_to(ROOT) / f"{row}.json"), "--name", row]  # fmt: skip
    return (cmd + (["--nfe", str(nfe)] if nfe else [])
            + (["--horizon", f"{horizon:g}"] if horizon else [])
            + (["--guidance-scale", f"{guidance:g}"] if guidance else []))  # fmt: skip


def _sh(cmd: list[str]) -> int:
    print("+", shlex.join(cmd), flush=True)
    return subprocess.run(cmd, cwd=ROOT).returncode


def run_row(row: str, episodes: int, threads: int = 0) -> int:
    """Trains the row's model if its checkpoint is missing, evaluates it, and records the
    training's command and cost in the row's JSON."""
    training = parse_row(row)[0]
    out = OUT / f"{row}.json"
    if out.exists():
        print(f"{row}: {out} exists, skipped")
        return 0
    if not (ROOT / RUNS / training / "last").exists() and _sh(train_command(training, threads)):
        return 1
    OUT.mkdir(parents=True, exist_ok=True)
    if _sh(eval_command(row, episodes)):
        return 1
    result = json.loads(out.read_text())
    cfg = json.loads((ROOT / RUNS / training / "last" / "config.json").read_text())
    result["config"].update(
        train_command=shlex.join(train_command(training, cfg["config"]["train"].get("threads", 0))),
        train_steps=cfg.get("step"),
        train_seconds=cfg.get("train_seconds"),
    )
    from elasticflow.outputs import report_text

    body = {k: v for k, v in result.items() if k != "written_by"}
    out.write_text(report_text(body, "eval"))
    return 0


def _stats(result: dict[str, Any], controls: bool) -> dict[str, Any]:
    """Mean success over the wall/dial tasks (or the controls) with its standard error
    (binomial over the pooled episodes), and the mode figures per task."""
    from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS

    tasks = {t: v for t, v in result["tasks"].items()
             if MULTIMODAL_TASKS[t].control == controls}  # fmt: skip
    n = sum(v["episodes"] for v in tasks.values())
    p = sum(v["success_rate"] * v["episodes"] for v in tasks.values()) / max(n, 1)
    balanced = sum(all(0.35 <= f <= 0.65 for f in v["modes"]["fractions"].values())
                   for v in tasks.values())  # fmt: skip
    return {"success": p, "se": math.sqrt(p * (1 - p) / max(n, 1)), "tasks": tasks,
            "balanced": balanced, "episodes": n}  # fmt: skip


def table() -> int:
    """Prints the markdown table of every row's JSON in docs/multimodal/."""
    rows = sorted(p for p in OUT.glob("*__r*.json"))
    print("| row | wall/dial success | balanced tasks | controls | per task: success, modes, "
          "entropy, blocked, coverage | train s |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- |")
    for path in rows:
        r = json.loads(path.read_text())
        main, ctrl = _stats(r, False), _stats(r, True)
        cells = []
        for t, v in main["tasks"].items():
            m = v["modes"]
            frac = "/".join(f"{f:.2f}" for f in m["fractions"].values())
            cov = v.get("coverage", {}).get("modes_seen", "-")
            name = t.removesuffix("-v3")
            cells.append(f"{name} {100 * v['success_rate']:.0f}% {frac} H {m['entropy']:.2f}"
                         f" b {100 * m['blocked_rate']:.0f}% c {cov}")  # fmt: skip
        secs = r["config"].get("train_seconds")
        print(f"| {path.stem} | {100 * main['success']:.1f} +- {100 * main['se']:.1f} % | "
              f"{main['balanced']} of {len(main['tasks'])} | {100 * ctrl['success']:.1f} % | "
              f"{'; '.join(cells)} | {f'{secs:.0f}' if secs else '-'} |")  # fmt: skip
    return 0


def _seed_rows(template: str) -> dict[int, dict[str, Any]]:
    """``<objective>-s*__r<R>...`` -> {seed: that row's wall/dial statistics} for every seed
    whose row JSON exists."""
    if template.count("-s*__r") != 1:
        raise ValueError(
            f"{template!r}: expected OBJECTIVE[@DATA]-s*__rR[-nfeN][-TSECONDS][-wSCALE]"
        )
    found = {}
    for path in OUT.glob(template.replace("*", "[0-9]*") + ".json"):
        seed = path.stem[len(template.split("*")[0]) :].split("__r")[0]
        if seed.isdigit() and path.stem == template.replace("*", seed):
            found[int(seed)] = _stats(json.loads(path.read_text()), False)
    return dict(sorted(found.items()))


def seeds(templates: list[str], out: Path) -> int:
    """Mean success over training seeds with its standard error, and each row's difference to
    the first one with a 95 % Welch interval (t quantile, the seeds' degrees of freedom).

    The standard error is that of the seed means (sd / sqrt(n)), floored at the binomial
    standard error of all the seeds' episodes pooled: with 2-3 seeds the spread of the seed
    means can come out below the episode noise it contains (two seeds at the same success give
    0). Prints the markdown table and writes ``out``."""
    from scipy import stats

    from elasticflow.outputs import check_output

    check_output("--out", out, overwrite=True)  # a file this script wrote, never another
    rows: dict[str, dict[str, Any]] = {}
    for tpl in templates:
        per_seed = _seed_rows(tpl)
        if len(per_seed) < 2:
            print(f"{tpl}: {len(per_seed)} seed rows in {OUT}; need at least 2", file=sys.stderr)
            return 2
        xs = [v["success"] for v in per_seed.values()]
        n, mean = len(xs), sum(xs) / len(xs)
        sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
        episodes = sum(v["episodes"] for v in per_seed.values())
        se_episodes = math.sqrt(mean * (1 - mean) / max(episodes, 1))
        tasks = {t: sum(v["tasks"][t]["success_rate"] for v in per_seed.values()) / n
                 for t in next(iter(per_seed.values()))["tasks"]}  # fmt: skip
        rows[tpl] = {"seeds": list(per_seed), "success": xs, "mean": mean, "sd": sd,
                     "se_seeds": sd / math.sqrt(n), "se_episodes": se_episodes,
                     "se": max(sd / math.sqrt(n), se_episodes), "n": n, "tasks": tasks,
                     "balanced": [v["balanced"] for v in per_seed.values()],
                     # per task, per seed: the mode fractions among the successes
                     "fractions": {t: [v["tasks"][t]["modes"]["fractions"]
                                       for v in per_seed.values()] for t in tasks}}  # fmt: skip
    first = rows[templates[0]]
    print(f"| row | seeds | per seed | mean +- se | difference to {templates[0]} (95 % Welch) |")
    print("| --- | --- | --- | --- | --- |")
    for tpl, r in rows.items():
        diff = ""
        if tpl != templates[0]:
            d = first["mean"] - r["mean"]
            se = math.hypot(first["se"], r["se"])
            df = se**4 / (first["se"] ** 4 / (first["n"] - 1) + r["se"] ** 4 / (r["n"] - 1))
            half = float(stats.t.ppf(0.975, df)) * se
            r["difference"] = {"first_minus_row": d, "se": se, "df": df,
                               "ci95": [d - half, d + half]}  # fmt: skip
            diff = f"{100 * d:+.1f} ({100 * (d - half):+.1f} to {100 * (d + half):+.1f})"
        per = ", ".join(f"{100 * x:.1f}" for x in r["success"])
        print(f"| {tpl} | {r['n']} | {per} | {100 * r['mean']:.1f} +- {100 * r['se']:.1f} % "
              f"| {diff} |")  # fmt: skip
    for tpl, r in rows.items():
        cells = [f"{t.removesuffix('-v3')} " + ", ".join(
            "/".join(f"{f:.2f}" for f in fr.values()) for fr in per) for t, per in
            r["fractions"].items()]  # fmt: skip
        print(f"{tpl} route fractions per seed: " + "; ".join(cells))
    from elasticflow.outputs import report_text

    shown = out.resolve().relative_to(ROOT) if out.resolve().is_relative_to(ROOT) else out
    cmd = shlex.join(["python", "experiments/multimodal.py", "seeds", *templates,
                      "--out", str(shown)])  # fmt: skip
    out.write_text(report_text({"command": cmd, "rows": rows}, "multimodal seeds"))
    print(f"wrote {out}")
    return 0


#: The walls seen from above (x range, y), m: v3 XMLs (docs/design.md section 8b).
WALLS = {"reach-wall-v3": ((-0.02, 0.22), 0.75), "push-wall-v3": ((-0.02, 0.22), 0.75),
         "pick-place-wall-v3": ((-0.02, 0.22), 0.75),
         "button-press-wall-v3": ((0.0, 0.2), 0.60)}  # fmt: skip
COLOURS = {"left": "#4C72B0", "cw": "#4C72B0", "right": "#DD8452", "ccw": "#DD8452",
           "blocked": "#999999"}  # fmt: skip


def paths_plot(rows: list[str], out: Path) -> int:
    """Hand paths seen from above (x, y, m), coloured by the route each episode took (grey:
    blocked), one row of panels per method and one panel per task, the walls drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = [json.loads((OUT / f"{r}.json").read_text()) for r in rows]
    tasks = list(results[0]["tasks"])
    fig, axes = plt.subplots(len(rows), len(tasks), figsize=(2.1 * len(tasks), 2.2 * len(rows)),
                             squeeze=False)  # fmt: skip
    for i, (row, res) in enumerate(zip(rows, results, strict=True)):
        for j, task in enumerate(tasks):
            ax = axes[i][j]
            v = res["tasks"][task]
            for path in v.get("paths", []):
                xy = list(zip(*path["xy"], strict=True))
                ax.plot(*xy, lw=0.8, alpha=0.7, color=COLOURS.get(path["mode"], "#55A868"),
                        ls="-" if path["success"] else ":")  # fmt: skip
            if task in WALLS:
                (x0, x1), y = WALLS[task]
                ax.plot([x0, x1], [y, y], color="black", lw=3)
            if i == 0:
                ax.set_title(task.removesuffix("-v3"), fontsize=8)
            if j == 0:
                ax.set_ylabel(row, fontsize=7)
            ax.text(0.02, 0.02, f"{100 * v['success_rate']:.0f}%", transform=ax.transAxes,
                    fontsize=7)  # fmt: skip
            ax.tick_params(labelsize=5)
            ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle("hand paths seen from above (x, y in m); colour: route (blue left / cw, orange"
                 " right / ccw, grey blocked); dotted: failed", fontsize=8)  # fmt: skip
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    print(f"wrote {out}")
    return 0


#: Open-loop samples: chunks drawn per initial state, and the control steps compared (the first
#: 0.2 s, the shortest horizon: which way a chunk sets off; the two routes of reach-wall,
#: button-press-wall and the dial differ from the first step).
SAMPLES, WINDOW = 16, 16
#: A task whose two routes differ less than this over a chunk's steps (mean squared action,
#: xyz) is not counted: both routes start the same way there (push-wall, pick-place-wall).
SAME_START_MSE = 1e-3


def _pairs(path: str) -> dict[str, list[tuple[Any, Any, Any, str]]]:
    """Per multimodal (not control) task, its paired demonstrations: (initial state [39],
    first-mode actions [N, 4], second-mode actions [M, 4], instruction), one per initial
    state."""
    import h5py
    import numpy as np

    from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS

    by_seed: dict[tuple[str, int], dict[str, Any]] = {}
    with h5py.File(ROOT / path, "r") as f:
        for d in f["data"].values():
            task = str(d.attrs["task"])
            if task not in MULTIMODAL_TASKS or MULTIMODAL_TASKS[task].control:
                continue
            entry = by_seed.setdefault((task, int(d.attrs["seed"])), {})
            entry[str(d.attrs["mode"])] = (np.asarray(d["obs/state"][0]),
                                           np.asarray(d["actions"]),
                                           str(d.attrs["instruction"]))  # fmt: skip
    out: dict[str, list[tuple[Any, Any, Any, str]]] = {}
    for (task, _), modes in sorted(by_seed.items()):
        a, b = (modes.get(m) for m in MULTIMODAL_TASKS[task].modes)
        if a is not None and b is not None:
            out.setdefault(task, []).append((a[0], a[1], b[1], a[2]))
    return out


def open_loop_samples(spec: str, horizon: float | None = None, data: str = "50") -> dict[str, Any]:
    """``TRAINING[:NFE]``: at each paired initial state (where the demonstrations are exactly
    bimodal), SAMPLES chunks with independent noise, ``T`` the policy's own (or ``horizon``).
    Each chunk's first WINDOW control steps (xyz) are labelled by the nearest of the two
    demonstrations and their mean."""
    import numpy as np
    import torch

    from elasticflow._core import resample_chunk
    from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS
    from elasticflow.modeling.inference import ChunkPolicy

    training, _, nfe = spec.partition(":")
    policy = ChunkPolicy(ROOT / RUNS / training / "last", nfe=int(nfe) if nfe else None,
                         horizon_s=horizon, seed=0)  # fmt: skip
    result: dict[str, Any] = {}
    for task, pairs in _pairs(DATA[data]).items():
        states = np.repeat(np.stack([p[0] for p in pairs]), SAMPLES, axis=0)
        instr = [p[3] for p in pairs for _ in range(SAMPLES)]
        noise = torch.randn(len(states), policy.num_knots, policy.action_dim,
                            generator=torch.Generator().manual_seed(0))  # fmt: skip
        chunks = policy(states, instr, noise)
        counts = {"first": 0, "second": 0, "mean": 0}
        gap, window, horizons = [], [], []
        for i, (knots, t) in enumerate(zip(chunks.knots, chunks.horizon_s, strict=True)):
            _, a, b, _ = pairs[i // SAMPLES]
            steps = resample_chunk(knots, float(t), policy.control_hz)[:, :3]
            n = min(WINDOW, len(steps), len(a), len(b))
            a3, b3 = a[:n, :3], b[:n, :3]
            refs = {"first": a3, "second": b3, "mean": (a3 + b3) / 2}
            dist = {k: float(np.mean((steps[:n] - r) ** 2)) for k, r in refs.items()}
            counts[min(dist, key=dist.__getitem__)] += 1
            gap.append(float(np.mean((a3 - b3) ** 2)))
            window.append(n)
            horizons.append(float(t))
        names = dict(zip(("first", "second"), MULTIMODAL_TASKS[task].modes, strict=True))
        same = float(np.mean(gap)) < SAME_START_MSE
        result[task] = {
            "chunks": len(window),
            "fractions": None
            if same
            else {names.get(k, k): v / len(window) for k, v in counts.items()},
            "mode_gap_mse": float(np.mean(gap)),
            "window_steps_mean": float(np.mean(window)),
            "horizon_s_mean": float(np.mean(horizons)),
        }
    return result


def route_labels(data: str = "50") -> dict[str, dict[str, float]]:
    """The training data's elastic-horizon label ``T*`` (s) at each demonstration's first step,
    averaged per task and route: what the horizon head learns to predict, and what the chunk
    is conditioned on in training (docs/design.md section 4; the statistics and settings of the
    shipped recipe, from ``ef12k-s0``'s checkpoint as shipped:
    ``models/elasticflow-multimodal``)."""
    import numpy as np

    from elasticflow import _core
    from elasticflow.modeling.inference import ChunkPolicy
    from elasticflow.training.chunks import ChunkSampler

    policy = ChunkPolicy(ROOT / "models" / "elasticflow-multimodal")
    m, tr = policy.config.model, policy.config.train
    grid = ChunkSampler._default_grid(m.t_min, m.t_max, policy.control_hz)
    out: dict[str, dict[str, list[float]]] = {}
    for task, pairs in _pairs(DATA[data]).items():
        labels = out.setdefault(task, {})
        for _, a, b, _ in pairs:
            for name, actions in zip(_mode_names(task), (a, b), strict=True):
                norm = policy.stats.normalize_actions(actions.astype(np.float32))
                label = _core.horizon_labels(norm, 1.0 / policy.control_hz, m.num_knots, grid,
                                             tr.label_tol, "cubic")[0]  # fmt: skip
                labels.setdefault(name, []).append(float(label))
    return {t: {k: float(np.mean(v)) for k, v in ms.items()} for t, ms in out.items()}


def _mode_names(task: str) -> tuple[str, ...]:
    from elasticflow.benchmark.multimodal import MULTIMODAL_TASKS

    return MULTIMODAL_TASKS[task].modes


def samples(specs: list[str], out: Path, horizon: float | None) -> int:
    """Writes :func:`open_loop_samples` of every ``TRAINING[:NFE]`` to ``out`` and prints a
    table (first mode / second mode / their mean; n/a: the routes start alike)."""
    from elasticflow.outputs import check_output, report_text

    check_output("--out", out, overwrite=True)  # a file this script wrote, never another
    argv = ["python", "experiments/multimodal.py", "samples", *specs, "--out",
            str(out.resolve().relative_to(ROOT))]  # fmt: skip
    data = {"samples_per_state": SAMPLES, "window_steps": WINDOW, "horizon_s": horizon,
            "command": shlex.join(argv + ([] if horizon is None else ["--horizon", str(horizon)])),
            "route_labels_s": route_labels(),
            "rows": {spec: open_loop_samples(spec, horizon) for spec in specs}}  # fmt: skip
    print("horizon label T* at the first step, s:", json.dumps(data["route_labels_s"]))
    out.write_text(report_text(data, "eval"))
    print("| model | " + " | ".join(t.removesuffix("-v3") for t in
                                    next(iter(data["rows"].values()))) + " |")  # fmt: skip
    for spec, tasks in data["rows"].items():
        cells = ["n/a" if v["fractions"] is None
                 else "/".join(f"{f:.2f}" for f in v["fractions"].values())
                 for v in tasks.values()]  # fmt: skip
        print(f"| {spec} | " + " | ".join(cells) + " |")
    print(f"wrote {out}")
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list")
    r = sub.add_parser("run")
    r.add_argument("rows", nargs="+")
    r.add_argument("--episodes", type=int, default=100)
    r.add_argument(
        "--train-threads",
        type=int,
        default=0,
        help="torch threads of a training this run starts (0: every core)",
    )
    sub.add_parser("table")
    pp = sub.add_parser("paths")
    pp.add_argument("rows", nargs="+")
    pp.add_argument("--out", type=Path, default=OUT / "paths.png")
    se = sub.add_parser("seeds", help="mean over training seeds and 95 %% Welch differences")
    se.add_argument("templates", nargs="+", help="rows with the seed as *, e.g. ef12k-s*__r4")
    se.add_argument("--out", type=Path, default=OUT / "seeds.json")
    sp = sub.add_parser("samples", help="open-loop chunk modes at the paired initial states")
    sp.add_argument("specs", nargs="+", help="TRAINING[:NFE], e.g. ef12k-s0 cfm12k-s0:10")
    sp.add_argument("--out", type=Path, default=OUT / "samples.json")
    sp.add_argument("--horizon", type=float, default=None, help="force T (s)")
    args = p.parse_args()
    if args.cmd == "seeds":
        try:
            return seeds(args.templates, args.out)
        except ValueError as e:
            print(e, file=sys.stderr)
            return 2
    if args.cmd == "samples":
        return samples(args.specs, args.out, args.horizon)
    if args.cmd == "paths":
        return paths_plot(args.rows, args.out)
    if args.cmd == "list":
        print("objectives:", ", ".join(OBJECTIVES), "| data:", ", ".join(DATA))
        print(
            "rows: OBJECTIVE[@DATA]-sSEED__rR[-nfeN][-TSECONDS][-wSCALE], e.g. ef-s0__r4, "
            "cfm-s0__r4-nfe10, ef12k-s0__r4-w2"
        )
        return 0
    if args.cmd == "table":
        return table()
    for row in args.rows:
        try:
            parse_row(row)
        except ValueError as e:
            print(e, file=sys.stderr)
            return 2
        if run_row(row, args.episodes, args.train_threads):
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
