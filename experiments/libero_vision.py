"""The LIBERO camera rows of issue 35 (docs/libero.md): policies that see both cameras
(agentview and the wrist's eye-in-hand), the 8-D proprioception and the instruction, never
object poses, evaluated with the official protocol.

Data: the frames are what costs here (85-200 ms per pair of views in software, against 13 ms for
a physics step: docs/libero/render.json), so a camera suite is recorded with fewer episodes per
task than the state one::

    elasticflow data libero --tasks libero_object --episodes-per-task 20 --seed 0 --images \\
        --image-size 64 --workers 1 --out data/libero/libero_object_img64

Trainings (``TRAININGS``): ``elasticflow train --config libero-vision``, run and timed by
``train NAME``, which writes ``docs/libero/train/<name>.json``. Rows (``ROWS``): one
``elasticflow eval --suite libero`` each, writing ``docs/libero/<row>.json`` (which holds its
command); ``run ROW`` exports the training's policy and drives it through ``elasticflow run``
with the LIBERO camera thread, writing ``docs/libero/<row>.json``. Usage::

    .venv/bin/python experiments/libero_vision.py list
    .venv/bin/python experiments/libero_vision.py train NAME
    .venv/bin/python experiments/libero_vision.py eval ROW
    .venv/bin/python experiments/libero_vision.py run ROW

Nothing replaces an existing JSON (delete it to measure again). A camera evaluation renders
both views at every planning step only (a plan every 4 control steps), not at every step.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "libero"
MACHINE = "2-core CPU development machine, no GPU"

#: name -> (suite, config overrides, steps)
TRAININGS: dict[str, tuple[str, str, int]] = {
    "object-vision-ef-s0": ("libero_object", "", 6000),
    # flow matching at equal wall-clock (a MeanFlow step costs about 1.9x a CFM step)
    "object-vision-cfm-s0": ("libero_object", "objective.kind=cfm", 11_400),
}
EVAL = "--replan-every 4 --blend-steps 4 --workers 2 --lockstep 1"
#: row -> (training, kind, flags): kind "eval" (official episodes) or "run" (elasticflow run)
ROWS: dict[str, tuple[str, str, str]] = {
    # the first 10 official initial states of every task (100 episodes): 500 would take
    # about 2 hours of rendering here
    "object-vision-ef-s0": ("object-vision-ef-s0", "eval", "--episodes 10"),
    "object-vision-cfm-s0-nfe10": ("object-vision-cfm-s0", "eval", "--episodes 10 --nfe 10"),
    "object-vision-ef-s0-run": ("object-vision-ef-s0", "run", "--task libero_object/0 "
                                "--seconds 30"),
    # LIBERO-PRO: the same policy on reworded instructions, replaced objects, swapped
    # positions and changed tasks of the suite it was trained on (5 episodes per task)
    **{f"object-vision-ef-s0-{v}": ("object-vision-ef-s0", "eval",
                                    f"--tasks libero_object_{v} --episodes 5")
       for v in ("lan", "object", "swap", "task")},
}  # fmt: skip


def train_command(name: str) -> str:
    suite, overrides, steps = TRAININGS[name]
    return (
        ".venv/bin/elasticflow train --config libero-vision --no-progress "
        f"train.data=[data/libero/{suite}_img64] train.steps={steps} train.seed=0 train.threads=1 "
        f"train.out_dir=runs/libero/{name} {overrides}"
    ).strip()


def row_command(row: str) -> str:
    name, kind, flags = ROWS[row]
    suite = TRAININGS[name][0]
    if kind == "eval":
        tasks = "" if "--tasks" in flags else f"--tasks {suite} "
        return (
            f".venv/bin/elasticflow eval --suite libero {tasks}"
            f"--model runs/libero/{name}/last {EVAL} {flags} --json docs/libero/{row}.json "
            f"--plot docs/libero/{row}.png --name {row}"
        )
    export = f"runs/libero/{name}/policy.pt"
    return (
        f"( test -f {export} || .venv/bin/elasticflow export runs/libero/{name}/last "
        f"--out {export} --format torchscript ) && .venv/bin/elasticflow run --model {export} "
        f"{flags} --json docs/libero/{row}.json"
    )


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
    rec = {"name": name, "command": cmd, "steps": TRAININGS[name][2],
           "seconds": round(time.time() - t0, 1), "exit_code": code,
           "date": time.strftime("%F"), "machine": MACHINE}  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rec, indent=1) + "\n")
    return code


def measure(row: str) -> int:
    if (OUT / f"{row}.json").exists():
        print(f"docs/libero/{row}.json exists; delete it to measure again", file=sys.stderr)
        return 2
    cmd = row_command(row)
    print(cmd, flush=True)
    return _run(cmd)


def main(argv: list[str]) -> int:
    if argv[:1] in (["-h"], ["--help"]):
        print(__doc__)
        return 0
    if not argv or argv[0] not in ("list", "train", "eval", "run"):
        print(__doc__, file=sys.stderr)
        return 2
    if argv[0] == "list":
        for name in TRAININGS:
            print(f"train {name}: {train_command(name)}")
        for row in ROWS:
            print(f"{ROWS[row][1]} {row}: {row_command(row)}")
        return 0
    known = list(TRAININGS) if argv[0] == "train" else [
        r for r, (_, kind, _) in ROWS.items() if kind == argv[0]]  # fmt: skip
    if len(argv) != 2 or argv[1] not in known:
        print(f"{argv[0]}: one of {', '.join(known)}", file=sys.stderr)
        return 2
    return train(argv[1]) if argv[0] == "train" else measure(argv[1])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
