"""The policy-recipe experiments of docs/results.md (issue 10): trainings and MT50 evaluations.

Every experiment is a *training* (one ``elasticflow train`` command, written to
``runs/recipe/<training>/``) and one or more *rows* (one ``elasticflow eval`` command each, on
that training's ``last`` checkpoint, written to ``docs/metaworld/recipe/<row>.json`` and
``.png``). A row's JSON holds its own eval command (``config.command``) and, added here, the
training command, steps and wall-clock (``config.train_command``).

Usage::

    .venv/bin/python experiments/recipe_ablations.py list
    .venv/bin/python experiments/recipe_ablations.py run ROW [ROW ...]  # trains any missing first
    .venv/bin/python experiments/recipe_ablations.py train TRAINING [...]  # only the trainings
    .venv/bin/python experiments/recipe_ablations.py table  # the tables of docs/results.md, plot

``run`` skips a row whose JSON exists and a training whose ``last`` checkpoint exists (delete
them to redo). Needs ``data/metaworld_mt50.hdf5`` (``elasticflow data metaworld --tasks mt50
--episodes-per-task 10 --seed 0 --out data/metaworld_mt50.hdf5``).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "metaworld" / "recipe"
RUNS = Path("runs") / "recipe"
BIN = ".venv/bin/elasticflow"

#: The shipped recipe before issue 10 (the DiT, u-prediction, adaptive weight p = 1).
OLD = ["train.batch_size=128", "train.steps=6000"]
#: The MLP backbone at the recipe's size.
MLP = ["model.backbone=mlp", "model.hidden=256", "model.depth=3", "model.mlp_ratio=2"]
#: The new recipe (each piece is one ladder row).
NEW = [
    *MLP,
    "train.batch_size=256",
    "model.fourier_sigma=1",
    "objective.prediction=x",
    "objective.adaptive_p=0",
    "objective.r_neq_t_fraction=0.25",
    "train.steps=6000",
]


#: Baseline steps at the training wall-clock of 6,000 MeanFlow steps (see TRAININGS).
EQUAL = 11000


def _with(base: list[str], *changes: str) -> list[str]:
    """``base`` with the ``key=value`` items of ``changes`` replacing those of the same key."""
    keys = {c.split("=", 1)[0] for c in changes}
    return [b for b in base if b.split("=", 1)[0] not in keys] + list(changes)


#: training id -> ``elasticflow train`` overrides (on ``--config metaworld``).
TRAININGS: dict[str, list[str]] = {
    # the ladder: one change per rung, from the shipped recipe to the new one
    "l1-mlp": _with(OLD, *MLP, "train.batch_size=256"),
    "l3-sigma1": _with(OLD, *MLP, "train.batch_size=256", "model.fourier_sigma=1"),
    "l4-xpred": _with(
        OLD, *MLP, "train.batch_size=256", "model.fourier_sigma=1", "objective.prediction=x"
    ),
    "l5-p0": _with(NEW, "objective.r_neq_t_fraction=0.5"),
    "new": NEW,
    # flow-time sampling, on the new recipe
    "t-uniform": _with(NEW, "objective.time_dist=uniform"),
    "t-gap-uniform": _with(NEW, "objective.gap_dist=uniform"),
    "t-endpoint": _with(NEW, "objective.endpoint_fraction=0.25"),
    # Improved MeanFlow on the new recipe
    "imf": _with(NEW, "objective.kind=imf", "model.guidance_input=true"),
    # DiT with the state in the conditioning vector, else the old recipe
    "dit-state": _with(OLD, "model.state_to_cond=true"),
    # Baselines on the new recipe's network at equal training wall-clock: a MeanFlow step costs
    # 1.87x a flow-matching step on this network (benches/bench_train_step.py, side by side), so
    # the baselines get 11,000 steps against MeanFlow's 6,000.
    "regression": _with(
        NEW, "objective.kind=regression", "objective.prediction=u", f"train.steps={EQUAL}"
    ),
    # flow matching as in the paper (velocity prediction), and with x-prediction
    "cfm": _with(NEW, "objective.kind=cfm", "objective.prediction=u", f"train.steps={EQUAL}"),
    "cfm-x": _with(NEW, "objective.kind=cfm", f"train.steps={EQUAL}"),
    "diffusion": _with(
        NEW, "objective.kind=diffusion", "objective.prediction=u", f"train.steps={EQUAL}"
    ),
    # horizon ablation: no horizon input; every chunk 0.2 s long (no elastic labels)
    "no-horizon": _with(NEW, "model.horizon_input=false"),
    "fixed-short": _with(NEW, "train.horizon=0.2"),
    # T drawn uniformly in [0.2, 1.0] s instead of the elastic label (the multimodal fix,
    # docs/multimodal.md "The ladder"), measured on MT50 by experiments/slow_replanning.py
    "uniform-horizon": _with(NEW, "train.horizon=uniform"),
    # the shipped default: the new recipe trained 4x longer
    "shipped": _with(NEW, "train.steps=24000", "train.ckpt_every=2000"),
}


@dataclass
class Row:
    """One evaluation: a training, the eval flags, a label and what changed."""

    training: str
    label: str
    flags: list[str] = field(default_factory=list)
    change: str = ""


W1 = ["--nfe", "1", "--guidance-scale", "1"]
#: The shipped policy's rows replan every 4 steps, as it is deployed (the ladder's "shipped" row
#: and "new" rows keep the evaluation protocol's 8).
SHIPPED_REPLAN = ["--replan-every", "4"]
ROWS: dict[str, Row] = {
    "l1-mlp": Row(
        "l1-mlp", "MLP backbone", W1, "backbone DiT -> residual FiLM-MLP (and batch 128 -> 256)"
    ),
    "l3-sigma1": Row("l3-sigma1", "Fourier sigma 1", W1, "time-feature sigma 4 -> 1"),
    "l4-xpred": Row("l4-xpred", "x-prediction", W1, "network predicts x_hat, loss in data units"),
    "l5-p0": Row("l5-p0", "plain MSE (p = 0)", W1, "adaptive weight p = 1 -> 0"),
    "new": Row("new", "r != t on 25 % of rows", W1, "r_neq_t_fraction 0.5 -> 0.25"),
    "new-replan4": Row(
        "new", "replan every 4 steps", [*W1, "--replan-every", "4"], "replan every 8 -> 4 steps"
    ),
    "new-zero-noise": Row(
        "new", "zero noise", [*W1, "--noise", "zero"], "sampler noise z_1 = 0 at inference"
    ),
}
for _name, _label, _flags in (
    ("main-regression", "Regression (MSE)", []),
    ("main-regression-latency", "Regression (MSE) [latency]", ["--latency", "measured"]),
    ("main-regression-perturb", "Regression (MSE) [perturb]", ["--perturb"]),
    ("main-regression-replan4", "Regression (MSE) [replan 4]", ["--replan-every", "4"]),
    ("main-cfm-1", "Flow matching 1-NFE", ["--nfe", "1"]),
    (
        "main-cfm-1-latency",
        "Flow matching 1-NFE [latency]",
        ["--nfe", "1", "--latency", "measured"],
    ),
    ("main-cfm-1-perturb", "Flow matching 1-NFE [perturb]", ["--nfe", "1", "--perturb"]),
    ("main-cfm-10", "Flow matching 10-NFE", ["--nfe", "10"]),
    (
        "main-cfm-10-latency",
        "Flow matching 10-NFE [latency]",
        ["--nfe", "10", "--latency", "measured"],
    ),
    ("main-cfm-10-perturb", "Flow matching 10-NFE [perturb]", ["--nfe", "10", "--perturb"]),
    ("main-cfm-x-1", "Flow matching x-prediction 1-NFE", ["--nfe", "1"]),
    ("main-cfm-x-10", "Flow matching x-prediction 10-NFE", ["--nfe", "10"]),
    ("main-ddim-16", "DDIM 16", ["--nfe", "16"]),
    ("main-ddim-16-latency", "DDIM 16 [latency]", ["--nfe", "16", "--latency", "measured"]),
    ("main-ddim-16-perturb", "DDIM 16 [perturb]", ["--nfe", "16", "--perturb"]),
):
    _training = _name.split("-")[1]
    _training = {"ddim": "diffusion"}.get(_training, _training)
    if _name.startswith("main-cfm-x"):
        _training = "cfm-x"
    ROWS[_name] = Row(_training, _label, ["--guidance-scale", "1", *_flags], f"baseline: {_label}")
for _mode, _flags in (
    ("latency", ["--latency", "measured"]),
    ("perturb", ["--perturb"]),
    ("paraphrase", ["--instructions", "paraphrase"]),
    ("horizon-short", ["--horizon", "0.2"]),
    ("horizon-long", ["--horizon", "1.0"]),
    ("horizon-mismatch", ["--horizon-mismatch"]),
    ("w1.5", ["--guidance-scale", "1.5"]),
    ("w2", ["--guidance-scale", "2"]),
    ("w3", ["--guidance-scale", "3"]),
    ("w4", ["--guidance-scale", "4"]),
    ("replan4", ["--replan-every", "4"]),
    ("replan2", ["--replan-every", "2"]),
    ("replan1", ["--replan-every", "1"]),
    ("zero-noise", ["--noise", "zero"]),
):
    for _training in ("new", "imf", "shipped"):
        if f"{_training}-{_mode}" in ROWS:
            continue
        _w1 = ["--nfe", "1"] + (["--guidance-scale", "1"] if not _mode.startswith("w") else [])
        if _training == "shipped" and not _mode.startswith("replan"):
            _w1 += SHIPPED_REPLAN  # the shipped policy is deployed replanning every 4 steps
        ROWS[f"{_training}-{_mode}"] = Row(
            _training, f"ElasticFlow ({_training}) [{_mode}]", _w1 + _flags, f"{_mode} mode"
        )
ROWS["fixed-short-replan4"] = Row(
    "fixed-short",
    "trained on 0.2 s chunks only, replan every 4",
    [*W1, "--horizon", "0.2", "--replan-every", "4"],
    "every training chunk 0.2 s (no elastic labels); replan every 4 steps",
)
ROWS["shipped"] = Row(
    "shipped", "ElasticFlow shipped (24,000 steps)", W1, "train 6,000 -> 24,000 steps"
)
for _name, _change in (
    ("t-uniform", "t uniform instead of logit-normal(-0.4, 1)"),
    ("t-gap-uniform", "t - r uniform on [0, t] instead of the smaller of two draws"),
    ("t-endpoint", "25 % of rows at the one-step endpoint (r, t) = (0, 1)"),
    ("imf", "Improved MeanFlow objective, w as an input"),
    ("dit-state", "DiT (old recipe) with the state in the conditioning vector"),
    ("no-horizon", "no horizon input"),
):
    ROWS[_name] = Row(_name, _change, W1, _change)

#: Every row again with a plan at every control step (``-r1``): one network call per 12.5 ms
#: step, which 1-NFE policies afford (docs/design.md section 7) and the deployed runner does.
R1 = ["--replan-every", "1"]


def _replan1(flags: list[str]) -> list[str]:
    out, skip = [], False
    for f in flags:
        if skip:
            skip = False
            continue
        if f == "--replan-every":
            skip = True
            continue
        out.append(f)
    return out + R1


for _name, _row in list(ROWS.items()):
    if "replan" in _name or _row.training not in (
        "regression",
        "cfm",
        "cfm-x",
        "diffusion",
        "new",
        "shipped",
        "no-horizon",
        "fixed-short",
    ):
        continue
    ROWS[f"{_name}-r1"] = Row(
        _row.training, f"{_row.label} [replan 1]", _replan1(_row.flags),
        f"{_row.change}; a plan every control step",
    )  # fmt: skip
ROWS["fixed-short-r1"] = Row(
    "fixed-short",
    "trained on 0.2 s chunks only, a plan every control step",
    [*W1, "--horizon", "0.2", "--replan-every", "1"],
    "every training chunk 0.2 s (no elastic labels); a plan every control step",
)


def train_command(training: str, threads: int = 0) -> list[str]:
    """The training's command; ``threads`` > 0 pins torch to that many CPU threads (for two
    single-thread trainings side by side)."""
    out = RUNS / training
    return [BIN, "train", "--config", "metaworld-dit", "--no-progress", *TRAININGS[training],
            f"train.out_dir={out}",
            *([f"train.threads={threads}"] if threads > 0 else [])]  # fmt: skip


#: The evaluation protocol of a row whose flags do not set it: a plan every 8 control steps, 4
#: blended steps (then ``elasticflow eval``'s defaults; its defaults now come from the model's
#: operating point, so they are passed explicitly and a rerun reproduces the stored row).
PROTOCOL = {"--replan-every": "8", "--blend-steps": "4"}


def eval_command(name: str, row: Row, episodes: int) -> list[str]:
    ck = RUNS / row.training / "last"
    protocol = [x for flag, v in PROTOCOL.items() if flag not in row.flags for x in (flag, v)]
    return [BIN, "eval", "--model", str(ck), "--suite", "metaworld", "--tasks", "mt50",
            "--episodes", str(episodes), "--seed", "1", *row.flags,
            "--json", str(OUT.relative_to(ROOT) / f"{name}.json"),
            "--plot", str(OUT.relative_to(ROOT) / f"{name}.png"),
            "--name", row.label, "--workers", "2", *protocol]  # fmt: skip


def _sh(cmd: list[str]) -> int:
    print("+", shlex.join(cmd), flush=True)
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.run(cmd, cwd=ROOT, env=env).returncode


def ensure_trained(training: str, threads: int = 0) -> int:
    if training not in TRAININGS:
        print(f"unknown training {training!r}; known: {', '.join(TRAININGS)}", file=sys.stderr)
        return 2
    if (ROOT / RUNS / training / "last" / "config.json").exists():
        return 0
    t0 = time.monotonic()
    rc = _sh(train_command(training, threads))
    print(f"trained {training} in {time.monotonic() - t0:.0f} s (rc {rc})", flush=True)
    return rc


def run_row(name: str, episodes: int) -> int:
    if name not in ROWS:
        print(f"unknown row {name!r}; known: {', '.join(ROWS)}", file=sys.stderr)
        return 2
    row = ROWS[name]
    path = OUT / f"{name}.json"
    if path.exists():
        print(f"{name}: {path.relative_to(ROOT)} exists, skipped")
        return 0
    rc = ensure_trained(row.training)
    if rc:
        return rc
    OUT.mkdir(parents=True, exist_ok=True)
    rc = _sh(eval_command(name, row, episodes))
    if rc:
        return rc
    result = json.loads(path.read_text())
    cfg = json.loads((ROOT / RUNS / row.training / "last" / "config.json").read_text())
    threads = cfg["config"]["train"].get("threads", 0)
    result["config"]["train_command"] = shlex.join(train_command(row.training, threads))
    result["config"]["change"] = row.change
    path.write_text(json.dumps(result, indent=1))
    return 0


def _load(name: str) -> dict[str, Any] | None:
    p = OUT / f"{name}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _pct(d: dict[str, Any] | None, group: str | None = None) -> str:
    if d is None:
        return "-"
    v = d["mean_success"] if group is None else d["groups"][group]["success_rate"]
    return f"{100 * v:.1f}"


def _train_s(d: dict[str, Any]) -> str:
    return f"{float(d['config'].get('train_seconds') or 0):,.0f}"


#: Table sections: title -> rows (row name, label).
LADDER = [
    ("../elasticflow-6000__standard", "shipped before issue 10: DiT, u-prediction, p = 1"),
    ("l1-mlp", "+ MLP backbone, batch 256"),
    ("l3-sigma1", "+ Fourier sigma 1"), ("l4-xpred", "+ x-prediction"),
    ("l5-p0", "+ plain MSE (p = 0)"), ("new", "+ r != t on 25 % of rows"),
    ("new-replan4", "+ replan every 4 steps (evaluation)"),
    ("shipped", "+ 24,000 training steps (shipped)"),
    ("shipped-replan4", "shipped, replan every 4 steps"),
    ("shipped-zero-noise", "shipped, replan every 4 steps, zero sampler noise"),
    ("shipped-replan2", "shipped, replan every 2 steps"),
    ("shipped-replan1", "shipped, a plan at every control step (as deployed)"),
]  # fmt: skip
VARIANTS = [
    ("new", "new recipe (reference)"), ("new-zero-noise", "zero sampler noise at inference"),
    ("t-uniform", "t uniform"), ("t-gap-uniform", "t - r uniform on [0, t]"),
    ("t-endpoint", "25 % of rows at (r, t) = (0, 1)"), ("imf", "Improved MeanFlow"),
    ("no-horizon", "no horizon input (trained without FF(T))"),
    ("dit-state", "DiT, old recipe, state in the conditioning vector"),
    ("new-r1", "new recipe, a plan every control step (reference)"),
    ("no-horizon-r1", "no horizon input, a plan every control step"),
    ("fixed-short-replan4", "every chunk 0.2 s, no elastic labels, replan every 4"),
    ("fixed-short-r1", "every chunk 0.2 s, no elastic labels, a plan every control step"),
]  # fmt: skip


def _section_rows(rows: list[tuple[str, str]]) -> list[str]:
    out = [
        "| row | MT50 | short | medium | long | action jerk | train steps | train s | command |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, label in rows:
        d = _load(name)
        if d is None:
            continue
        c = d["config"]
        out.append(
            f"| {label} | **{_pct(d)}** | {_pct(d, 'short')} | {_pct(d, 'medium')} | "
            f"{_pct(d, 'long')} | {d['jerk_mean']:.3g} | {c.get('train_steps')} | "
            f"{_train_s(d)} | `{name.removeprefix('../')}` |"
        )
    return out


#: Main-table methods: label, standard row, latency-mode row, perturb row (None: not run).
MAIN_R8 = [
    ("ElasticFlow 1-NFE (new recipe, 6,000 steps)", "new", "new-latency", "new-perturb"),
    ("Regression (MSE)", "main-regression", "main-regression-latency", "main-regression-perturb"),
    ("Flow matching 1-NFE", "main-cfm-1", "main-cfm-1-latency", "main-cfm-1-perturb"),
    ("Flow matching 10-NFE", "main-cfm-10", "main-cfm-10-latency", "main-cfm-10-perturb"),
    ("Flow matching, x-prediction, 1-NFE", "main-cfm-x-1", None, None),
    ("Flow matching, x-prediction, 10-NFE", "main-cfm-x-10", None, None),
    ("DDIM 16", "main-ddim-16", "main-ddim-16-latency", "main-ddim-16-perturb"),
    ("ElasticFlow 1-NFE, shipped (24,000 steps), replan every 4", "shipped-replan4",
     "shipped-latency", "shipped-perturb"),
]  # fmt: skip
MAIN_R1 = [
    (label, f"{std}-r1", f"{lat}-r1" if lat else None, f"{per}-r1" if per else None)
    for label, std, lat, per in MAIN_R8[:-1]
] + [("ElasticFlow 1-NFE, shipped (24,000 steps)", "shipped-replan1", "shipped-latency-r1",
      "shipped-perturb-r1")]  # fmt: skip


def _main_rows(methods: list[tuple[str, str, str | None, str | None]]) -> list[str]:
    out = [
        "| method | NFE | train steps | train s | standard | short | medium | long | latency "
        "mode | perturb | action jerk | p50 ms | p99 ms |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, std, lat, per in methods:
        d = _load(std)
        if d is None:
            continue
        c = d["config"]
        lat_d = _load(lat) if lat else None
        per_d = _load(per) if per else None
        out.append(
            f"| {label} | {c['nfe']} | {c.get('train_steps')} | {_train_s(d)} | **{_pct(d)}** | "
            f"{_pct(d, 'short')} | {_pct(d, 'medium')} | {_pct(d, 'long')} | {_pct(lat_d)} | "
            f"{_pct(per_d)} | {d['jerk_mean']:.3g} | {d['latency_ms']['p50']:.2f} | "
            f"{d['latency_ms']['p99']:.2f} |"
        )
    return out


def _replan_rows() -> list[str]:
    """MT50 against the replanning interval, per policy."""
    policies = [
        ("ElasticFlow shipped (24,000 steps)", "shipped", "shipped-replan4", "shipped-replan2",
         "shipped-replan1"),
        ("ElasticFlow new recipe (6,000 steps)", "new", "new-replan4", None, "new-r1"),
        ("Regression (MSE, 11,000 steps)", "main-regression", "main-regression-replan4", None,
         "main-regression-r1"),
        ("Flow matching 1-NFE (11,000 steps)", "main-cfm-1", None, None, "main-cfm-1-r1"),
        ("Flow matching 10-NFE (11,000 steps)", "main-cfm-10", None, None, "main-cfm-10-r1"),
        ("DDIM 16 (11,000 steps)", "main-ddim-16", None, None, "main-ddim-16-r1"),
    ]  # fmt: skip
    out = [
        "| policy | every 8 steps | every 4 | every 2 | every step | jerk, every 8 | jerk, every "
        "step |",
        "|---|---|---|---|---|---|---|",
    ]
    for label, *names in policies:
        ds = [_load(n) if n else None for n in names]
        if sum(d is not None for d in ds) < 2:
            continue
        jerk = [f"{d['jerk_mean']:.3g}" if d else "-" for d in (ds[0], ds[3])]
        out.append(
            f"| {label} | " + " | ".join(_pct(d) for d in ds) + f" | {jerk[0]} | {jerk[1]} |"
        )
    return out


def _sweep(prefix: str) -> tuple[list[str], list[tuple[float, float]]]:
    out = ["| w | MT50 | short | medium | long | action jerk |", "|---|---|---|---|---|---|"]
    points = []
    base = f"{prefix}-replan4" if prefix == "shipped" else prefix
    for w, name in ((1.0, base), (1.5, f"{prefix}-w1.5"), (2.0, f"{prefix}-w2"),
                    (3.0, f"{prefix}-w3"), (4.0, f"{prefix}-w4")):  # fmt: skip
        d = _load(name)
        if d is None:
            continue
        points.append((w, 100 * d["mean_success"]))
        out.append(
            f"| {w:g} | **{_pct(d)}** | {_pct(d, 'short')} | {_pct(d, 'medium')} | "
            f"{_pct(d, 'long')} | {d['jerk_mean']:.3g} |"
        )
    return out, points


def _horizon(prefix: str, no_input: str | None) -> list[str]:
    rows = [
        ("automatic (horizon head)", f"{prefix}-replan4" if prefix == "shipped" else prefix),
        ("fixed short, T = 0.2 s", f"{prefix}-horizon-short"),
        ("fixed long, T = 1.0 s", f"{prefix}-horizon-long"),
        ("mismatched (0.2 s on long tasks, 1.0 s on short)", f"{prefix}-horizon-mismatch"),
    ]
    if no_input:
        rows.append(("no horizon input (trained without FF(T))", no_input))
    out = ["| horizon | MT50 | short | medium | long | action jerk | mean T (s) |",
           "|---|---|---|---|---|---|---|"]  # fmt: skip
    for label, name in rows:
        d = _load(name)
        if d is None:
            continue
        hs = [v.get("horizon_s_mean") for v in d["tasks"].values() if v.get("horizon_s_mean")]
        mean_t = f"{sum(hs) / len(hs):.2f}" if hs else "-"
        out.append(
            f"| {label} | **{_pct(d)}** | {_pct(d, 'short')} | {_pct(d, 'medium')} | "
            f"{_pct(d, 'long')} | {d['jerk_mean']:.3g} | {mean_t} |"
        )
    return out


RESULTS = ROOT / "docs" / "results.md"
BEGIN, END = "<!-- recipe tables: begin -->", "<!-- recipe tables: end -->"


def table(args: argparse.Namespace) -> int:
    """Writes the generated tables into docs/results.md (between its BEGIN / END markers) and
    the guidance-sweep plot."""
    generated = "*Generated from the JSON files by `experiments/recipe_ablations.py table`.*"
    parts = [BEGIN, "", generated, ""]
    parts += ["### Ablation ladder", "", *_section_rows(LADDER), ""]
    parts += ["### Variants of the new recipe", "", *_section_rows(VARIANTS), ""]
    parts += ["### Main table, a plan at every control step", "", *_main_rows(MAIN_R1), ""]
    parts += ["### Main table, a plan every 8 steps (the evaluation protocol)", ""]
    parts += [*_main_rows(MAIN_R8), ""]
    parts += ["### Replanning interval", "", *_replan_rows(), ""]
    curves = {}
    names = {
        "shipped": "shipped policy, a plan every 4 steps",
        "new": "new recipe, every 8 steps",
        "imf": "Improved MeanFlow, every 8 steps",
    }
    for prefix in ("shipped", "new", "imf"):
        lines, pts = _sweep(prefix)
        if len(pts) > 1:
            parts += [f"### Guidance sweep ({names[prefix]})", "", *lines, ""]
            curves[prefix] = pts
        hz = _horizon(prefix, None)
        if len(hz) > 3:
            parts += [f"### Control horizon ({names[prefix]})", "", *hz, ""]
    parts.append(END)
    text = RESULTS.read_text()
    if BEGIN not in text or END not in text:
        print(f"{RESULTS}: no {BEGIN} ... {END} markers to fill", file=sys.stderr)
        return 2
    head, rest = text.split(BEGIN, 1)
    RESULTS.write_text(head + "\n".join(parts) + rest.split(END, 1)[1])
    print("\n".join(parts))
    if curves:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.2))
        for prefix, pts in curves.items():
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=prefix)
        ax.set_xlabel("guidance scale w")
        ax.set_ylabel("MT50 success (%)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(OUT / "guidance_sweep.png", dpi=120)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list")
    r = sub.add_parser("run")
    r.add_argument("rows", nargs="+")
    r.add_argument("--episodes", type=int, default=20)
    t = sub.add_parser("train")
    t.add_argument("trainings", nargs="+")
    t.add_argument("--threads", type=int, default=0, help="torch threads (0: every core)")
    sub.add_parser("table")
    args = ap.parse_args()
    if args.cmd == "list":
        for n, row in ROWS.items():
            print(f"{n:16s} {row.training:16s} {row.change}")
        return 0
    if args.cmd == "train":
        return max(ensure_trained(t, args.threads) for t in args.trainings)
    if args.cmd == "run":
        return max(run_row(n, args.episodes) for n in args.rows)
    return table(args)


if __name__ == "__main__":
    raise SystemExit(main())
