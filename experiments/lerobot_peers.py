"""The LeRobot rows of issue 23 (docs/lerobot.md): ElasticFlow trained through LeRobot's loop
beside ``elasticflow train`` at equal steps, and LeRobot's ACT and Diffusion Policy, all on the
same MT50 demonstrations and evaluated by ``elasticflow eval`` under one protocol.

Data (both commands, in order)::

    elasticflow data metaworld --tasks mt50 --episodes-per-task 10 --seed 0 \\
        --out data/metaworld_mt50.hdf5
    elasticflow data lerobot data/metaworld_mt50.hdf5 --out data/lerobot/metaworld_mt50

Trainings: each one command (``TRAININGS``; LeRobot's in ``.venv-lerobot``), run by
``record``, which times it and writes ``docs/lerobot/train/<name>.json`` (command, steps,
wall-clock seconds, exit code). Rows: each one ``elasticflow eval`` command (``ROWS``), MT50,
20 episodes per task, a plan every 4 control steps without blending, writing
``docs/lerobot/<row>.json`` (which holds its command). Usage::

    .venv/bin/python experiments/lerobot_peers.py list
    .venv/bin/python experiments/lerobot_peers.py record NAME     # run and time a training
    .venv/bin/python experiments/lerobot_peers.py eval ROW        # run a row's evaluation
    .venv/bin/python experiments/lerobot_peers.py table           # docs/lerobot.md's table

Neither ``record`` nor ``eval`` replaces an existing JSON (delete it to measure again).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "lerobot"
DATA = "data/lerobot/metaworld_mt50"
LR = ".venv-lerobot/bin/lerobot-train"
COMMON = (f"--dataset.repo_id=local/metaworld_mt50 --dataset.root={DATA} --policy.device=cpu "
          "--policy.push_to_hub=false --num_workers=1 --seed=0 --trackio.enable=false "
          "--env_eval_freq=0")  # fmt: skip

#: name -> (command, steps, the checkpoint its row evaluates). ACT ran with --steps=10000 and was
#: stopped after its step-5000 checkpoint, for time (its learning rate is constant, so that
#: checkpoint is what a 5,000-step run gives); its record says so.
TRAININGS: dict[str, tuple[str, int, str]] = {
    "elasticflow-lerobot": (
        f"{LR} {COMMON} --policy.type=elasticflow --policy.recipe=metaworld "
        "'--policy.overrides=[\"train.steps=6000\"]' --batch_size=256 --steps=6000 "
        "--ema.type=constant --ema.decay=0.999 --log_freq=200 --save_freq=6000 "
        "--output_dir=runs/lerobot/elasticflow_mt50",
        6000,
        "runs/lerobot/elasticflow_mt50/checkpoints/006000/pretrained_model_ema",
    ),
    "elasticflow-native": (
        ".venv/bin/elasticflow train --config metaworld --no-progress --overwrite "
        f"train.steps=6000 train.out_dir=runs/native_mt50_6k train.data=[{DATA}] "
        "'train.state_keys=[observation.environment_state]'",
        6000,
        "runs/native_mt50_6k/last",
    ),
    "act": (
        f"{LR} {COMMON} --policy.type=act --policy.chunk_size=32 --policy.n_action_steps=8 "
        "--policy.dim_model=128 --policy.n_heads=8 --policy.dim_feedforward=512 "
        "--policy.n_encoder_layers=2 --policy.n_vae_encoder_layers=2 --policy.optimizer_lr=3e-4 "
        "--policy.optimizer_lr_backbone=3e-4 --policy.pretrained_backbone_weights=null "
        "--batch_size=64 --steps=10000 --log_freq=500 --save_freq=5000 "
        "--output_dir=runs/lerobot/act_mt50",
        5000,
        "lerobot:runs/lerobot/act_mt50/checkpoints/005000/pretrained_model",
    ),
    "diffusion": (
        f"{LR} {COMMON} --policy.type=diffusion --policy.n_obs_steps=1 --policy.horizon=16 "
        "--policy.n_action_steps=8 --policy.drop_n_last_frames=8 "
        "'--policy.down_dims=[64,128,256]' --policy.noise_scheduler_type=DDIM "
        "--policy.num_inference_steps=10 --policy.pretrained_backbone_weights=null "
        "--policy.optimizer_lr=3e-4 --batch_size=64 --steps=3000 --log_freq=500 "
        "--save_freq=3000 --output_dir=runs/lerobot/diffusion_mt50",
        3000,
        "lerobot:runs/lerobot/diffusion_mt50/checkpoints/003000/pretrained_model",
    ),
}
#: row -> (training, label)
ROWS: dict[str, tuple[str, str]] = {
    "elasticflow-lerobot": ("elasticflow-lerobot", "ElasticFlow 1-NFE, trained by lerobot-train"),
    "elasticflow-native": ("elasticflow-native", "ElasticFlow 1-NFE, trained by elasticflow train"),
    "act": ("act", "LeRobot ACT (chunk 32)"),
    "diffusion": ("diffusion", "LeRobot Diffusion Policy (10 DDIM steps)"),
}
EVAL = "--tasks mt50 --episodes 20 --replan-every 4 --blend-steps 0"


def eval_command(row: str) -> str:
    model = TRAININGS[ROWS[row][0]][2]
    env = ".venv-lerobot" if model.startswith("lerobot:") else ".venv"
    return f"{env}/bin/elasticflow eval --model {model} {EVAL} --json docs/lerobot/{row}.json"


def _run(cmd: str) -> int:
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    return subprocess.run(cmd, shell=True, cwd=ROOT, env=env, check=False).returncode


def record(name: str) -> int:
    out = OUT / "train" / f"{name}.json"
    if out.exists():
        print(f"{out} exists; delete it to train again", file=sys.stderr)
        return 2
    cmd, steps, ckpt = TRAININGS[name]
    t0 = time.time()
    code = _run(cmd)
    rec = {"name": name, "command": cmd, "steps": steps, "checkpoint": ckpt,
           "seconds": round(time.time() - t0, 1), "exit_code": code, "date": time.strftime("%F"),
           "machine": "2-core CPU development machine, no GPU"}  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rec, indent=1) + "\n")
    return code


def evaluate(row: str) -> int:
    if (OUT / f"{row}.json").exists():
        print(f"docs/lerobot/{row}.json exists; delete it to measure again", file=sys.stderr)
        return 2
    return _run(eval_command(row))


def table() -> str:
    lines = [
        "| policy | train steps | train wall-clock | MT50 success | short | medium | long "
        "| action jerk | call p50 / p99 ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row, (train, label) in ROWS.items():
        p = OUT / f"{row}.json"
        if not p.exists():
            continue
        r = json.loads(p.read_text())
        t = OUT / "train" / f"{train}.json"
        tr = json.loads(t.read_text()) if t.exists() else {}
        g = {k: v.get("success_rate") for k, v in r.get("groups", {}).items()}
        lat = r.get("latency_ms", {})
        wall = f"{tr['seconds'] / 60:.0f} min" if "seconds" in tr else "-"

        def pct(x: object) -> str:
            return f"{100 * float(x):.1f}" if isinstance(x, (int, float)) else "-"

        lines.append(
            f"| {label} | {tr.get('steps', '-'):,} | {wall} | **{pct(r['mean_success'])}** | "
            f"{pct(g.get('short'))} | {pct(g.get('medium'))} | {pct(g.get('long'))} | "
            f"{r.get('jerk_mean', float('nan')):.3g} | {lat.get('p50', 0):.2f} / "
            f"{lat.get('p99', 0):.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    if argv[:1] in (["-h"], ["--help"]):
        print(__doc__)
        return 0
    if not argv or argv[0] not in ("list", "record", "eval", "table"):
        print(__doc__, file=sys.stderr)
        return 2
    if argv[0] == "list":
        for name, (cmd, _, _) in TRAININGS.items():
            print(f"train {name}: {cmd}")
        for row in ROWS:
            print(f"row {row}: {eval_command(row)}")
        return 0
    if argv[0] == "table":
        print(table())
        return 0
    fn = record if argv[0] == "record" else evaluate
    known = TRAININGS if argv[0] == "record" else ROWS
    if len(argv) != 2 or argv[1] not in known:
        print(f"{argv[0]}: one of {', '.join(known)}", file=sys.stderr)
        return 2
    return fn(argv[1])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
