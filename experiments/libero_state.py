"""The LIBERO state rows of issue 35 (docs/libero.md): ElasticFlow at 1 NFE, regression and
flow matching at 1 and 10 NFE, trained on the scripted demonstrations of one suite at equal
training wall-clock, evaluated with the official protocol (each task's 50 official initial
states, 10 settling steps, the suite's step limit, the environment's own success check).

Data (one command per suite, then optionally the LeRobot layout)::

    elasticflow data libero --tasks SUITE --episodes-per-task 50 --seed 0 --out data/libero/SUITE

Trainings: ``elasticflow train --config libero-state`` with the suite's data and state size and
the method's objective (``TRAININGS``), run by ``train NAME``, which times it and writes
``docs/libero/train/<name>.json`` (command, steps, wall-clock, exit code). Rows: one
``elasticflow eval --suite libero`` command each (``rows()``), writing ``docs/libero/<row>.json``
(which holds its command). Usage::

    .venv/bin/python experiments/libero_state.py list
    .venv/bin/python experiments/libero_state.py train NAME     # run and time a training
    .venv/bin/python experiments/libero_state.py eval ROW [--workers 2]  # a row's evaluation
    .venv/bin/python experiments/libero_state.py table          # docs/libero.md's table

Neither ``train`` nor ``eval`` replaces an existing JSON (delete it to measure again).
Every training runs on one thread (two of them, or a training beside an evaluation, share the
2 cores; two threads per process on 2 busy cores made a step 20-40x slower here).
Equal wall-clock: a MeanFlow step costs about 1.9x a flow-matching or regression step on this
network (benches/bench_train_step.py on the MT50 recipe), so the baselines train 1.9x the steps;
each training's JSON records what it really took.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

from elasticflow.benchmark.libero import STATE_KEYS

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "libero"
#: suite -> state size (15 + 11 x its object slots: elasticflow.benchmark.libero)
SUITES = {"libero_object": 136, "libero_spatial": 92, "libero_goal": 92, "libero_10": 290}
EF_STEPS = 12_000
BASELINE_STEPS = round(EF_STEPS * 1.9)
#: method -> (config overrides, steps, label)
METHODS: dict[str, tuple[str, int, str]] = {
    "ef": ("", EF_STEPS, "ElasticFlow 1-NFE"),
    "regression": ("objective.kind=regression", BASELINE_STEPS,
                   "Regression (MSE)"),
    "cfm": ("objective.kind=cfm", BASELINE_STEPS, "Flow matching"),
    # the same recipe, the state adding the hand's and fingers' velocities (benchmark.libero:
    # MOTION_KEYS, 5 values): does a policy that sees motion stop hovering?
    "efvel": (f"train.state_keys=[{','.join(STATE_KEYS)},ee_vel,gripper_vel]", EF_STEPS,
              "ElasticFlow 1-NFE, + hand velocity"),
}  # fmt: skip
#: method -> state values it adds to the suite's (SUITES)
EXTRA_STATE = {"efvel": 5}
#: the rows evaluated of each training: (suffix, eval flags, label suffix). ``-replan4``:
#: the same policy executing 4 steps of each chunk before the next plan (ACT-style chunk
#: execution), against a plan every step.
EVALS = {
    "ef": [("", "--replan-every 1", ""),
           ("-replan4", "--replan-every 4", ", a plan every 4 steps"),
           ("-20", "--replan-every 1 --episodes 20", ", initial states 0-19 of each task")],
    "efvel": [("", "--replan-every 1", ""),
              ("-replan4", "--replan-every 4", ", a plan every 4 steps")],
    "regression": [("", "--replan-every 1", "")],
    "cfm": [("-nfe1", "--replan-every 1 --nfe 1", " 1-NFE"),
            ("-nfe10", "--replan-every 1 --nfe 10", " 10-NFE")],
}  # fmt: skip
SEEDS = (0, 1, 2)
EVAL = "--episodes 50 --blend-steps 4 --workers 1"
#: Diagnostic trainings beside the table's: name -> (command, steps, label). ``-24k`` continues
#: seed 0's ElasticFlow run from its 12,000-step checkpoint to 24,000 steps (the MT50 recipe's
#: length; the cosine schedule restarts at the longer length, so this is a warm restart, not a
#: 24,000-step run): does more training close the gap to the target?
EXTRA: dict[str, tuple[str, int, str]] = {
    "object-ef-s0-24k": (
        ".venv/bin/elasticflow train --config libero-state --no-progress --resume "
        "runs/libero/object-ef-s0/ckpt_0012000 train.data=[data/libero/libero_object] "
        "model.state_dim=136 train.steps=24000 train.seed=0 train.threads=1 "
        "train.out_dir=runs/libero/object-ef-s0-24k",
        24_000,
        "ElasticFlow 1-NFE, 12k + 12k steps",
    ),
}


def training_name(suite: str, method: str, seed: int) -> str:
    return f"{suite.removeprefix('libero_')}-{method}-s{seed}"


def train_command(name: str) -> str:
    if name in EXTRA:
        return EXTRA[name][0]
    short, method, seed = name.rsplit("-", 2)
    suite = f"libero_{short}"
    overrides, steps, _ = METHODS[method]
    return (
        ".venv/bin/elasticflow train --config libero-state --no-progress "
        f"train.data=[data/libero/{suite}] "
        f"model.state_dim={SUITES[suite] + EXTRA_STATE.get(method, 0)} "
        f"train.steps={steps} train.seed={seed.removeprefix('s')} train.threads=1 "
        f"train.out_dir=runs/libero/{name} {overrides}"
    ).strip()


def trainings() -> list[str]:
    return [training_name(s, m, seed) for s in SUITES for m in METHODS for seed in SEEDS] + list(
        EXTRA
    )


def rows() -> dict[str, tuple[str, str, str]]:
    """row -> (training, eval command, label)."""
    out = {}
    for name in trainings():
        if name in EXTRA:
            short = name.split("-")[0]
            cmd = (f".venv/bin/elasticflow eval --suite libero --tasks libero_{short} "
                   f"--model runs/libero/{name}/last {EVAL} --replan-every 1 "
                   f"--json docs/libero/{name}.json "
                   f"--plot docs/libero/{name}.png --name {name}")  # fmt: skip
            out[name] = (name, cmd, EXTRA[name][2])
            continue
        short, method, _ = name.rsplit("-", 2)
        for suffix, flags, label in EVALS[method]:
            row = name + suffix
            base = EVAL.replace("--episodes 50 ", "") if "--episodes" in flags else EVAL
            cmd = (f".venv/bin/elasticflow eval --suite libero --tasks libero_{short} "
                   f"--model runs/libero/{name}/last {base} {flags} "
                   f"--json docs/libero/{row}.json --plot docs/libero/{row}.png "
                   f"--name {row}").replace("  ", " ")  # fmt: skip
            out[row] = (name, cmd, METHODS[method][2] + label)
    return out


def _run(cmd: str) -> int:
    return subprocess.run(cmd, shell=True, cwd=ROOT, check=False).returncode


def train(name: str) -> int:
    out = OUT / "train" / f"{name}.json"
    if out.exists():
        print(f"{out} exists; delete it to train again", file=sys.stderr)
        return 2
    cmd = train_command(name)
    print(cmd, flush=True)
    t0 = time.time()
    code = _run(cmd)
    steps = EXTRA[name][1] if name in EXTRA else METHODS[name.rsplit("-", 2)[1]][1]
    rec = {"name": name, "command": cmd, "steps": steps,
           "seconds": round(time.time() - t0, 1), "exit_code": code, "date": time.strftime("%F"),
           "machine": "2-core CPU development machine, no GPU"}  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rec, indent=1) + "\n")
    return code


def evaluate(row: str, workers: int | None = None) -> int:
    if (OUT / f"{row}.json").exists():
        print(f"docs/libero/{row}.json exists; delete it to measure again", file=sys.stderr)
        return 2
    cmd = rows()[row][1]
    if workers is not None:
        cmd = cmd.replace("--workers 1", f"--workers {workers}")
    print(cmd, flush=True)
    return _run(cmd)


def table() -> str:
    """One line per (suite, method): the mean over the seeds measured, with the standard
    error across seeds where there are several."""
    import numpy as np

    lines = ["| suite | policy | seeds | success % | per seed | train wall-clock | action jerk "
             "| call p50 ms |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    groups: dict[tuple[str, str], list[tuple[dict[str, object], dict[str, object]]]] = {}
    for row, (name, _, label) in rows().items():
        p = OUT / f"{row}.json"
        if not p.exists():
            continue
        t = OUT / "train" / f"{name}.json"
        tr = json.loads(t.read_text()) if t.exists() else {}
        groups.setdefault((name.split("-")[0], label), []).append((json.loads(p.read_text()), tr))
    for (suite, label), runs in groups.items():
        s = np.array([100 * float(r["mean_success"]) for r, _ in runs])  # type: ignore[arg-type]
        se = f" +- {s.std(ddof=1) / np.sqrt(len(s)):.1f}" if len(s) > 1 else ""
        wall = [float(tr["seconds"]) / 60 for _, tr in runs if "seconds" in tr]  # type: ignore[arg-type]
        jerk = np.mean([float(r["jerk_mean"]) for r, _ in runs])  # type: ignore[arg-type]
        lat = np.mean([float(r["latency_ms"]["p50"]) for r, _ in runs])  # type: ignore[index]
        lines.append(f"| {suite} | {label} | {len(s)} | **{s.mean():.1f}{se}** | "
                     f"{', '.join(f'{x:.1f}' for x in s)} | "
                     f"{np.mean(wall):.0f} min | {jerk:.3g} | {lat:.2f} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if argv[:1] in (["-h"], ["--help"]):
        print(__doc__)
        return 0
    if not argv or argv[0] not in ("list", "train", "eval", "table"):
        print(__doc__, file=sys.stderr)
        return 2
    if argv[0] == "list":
        for name in trainings():
            print(f"train {name}: {train_command(name)}")
        for row, (_, cmd, _) in rows().items():
            print(f"row {row}: {cmd}")
        return 0
    if argv[0] == "table":
        print(table())
        return 0
    known = trainings() if argv[0] == "train" else list(rows())
    workers = None
    if argv[0] == "eval" and len(argv) == 4 and argv[2] == "--workers" and argv[3].isdigit():
        workers, argv = int(argv[3]), argv[:2]  # an evaluation alone on the machine: 2
    if len(argv) != 2 or argv[1] not in known:
        print(f"{argv[0]}: one of {', '.join(known)}", file=sys.stderr)
        return 2
    return train(argv[1]) if argv[0] == "train" else evaluate(argv[1], workers)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
