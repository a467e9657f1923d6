"""Meta-World MT50 results (docs/results.md): runs the evaluation matrix and writes the tables.

Each row is one ``elasticflow eval`` command (printed before it runs and stored in its JSON), on
the checkpoints of ``runs/mt50-<objective>/last`` trained by::

    elasticflow data metaworld --tasks mt50 --episodes-per-task 10 --seed 0 \\
        --out data/metaworld_mt50.hdf5
    elasticflow train --config metaworld-dit train.steps=4000 train.out_dir=runs/mt50-meanflow
    for k in regression cfm diffusion; do
        elasticflow train --config metaworld-dit train.steps=4000 objective.kind=$k \\
            train.out_dir=runs/mt50-$k
    done

Usage::

    .venv/bin/python experiments/metaworld_summary.py run [--only NAME[,NAME]] [--episodes 20]
    .venv/bin/python experiments/metaworld_summary.py table   # docs/metaworld/summary.md + plots

Results land in ``docs/metaworld/<row>.json`` (and ``.png``); ``run`` skips rows whose JSON
exists (delete it to re-run).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "metaworld"

#: method -> (label, checkpoint, eval flags)
METHODS: dict[str, tuple[str, str, list[str]]] = {
    "elasticflow": ("ElasticFlow 1-NFE, w=2", "runs/mt50-meanflow/last", ["--nfe", "1"]),
    "elasticflow-noguid": (
        "ElasticFlow 1-NFE, no guidance",
        "runs/mt50-meanflow/last",
        ["--nfe", "1", "--guidance-scale", "1"],
    ),
    "regression": ("Regression (MSE)", "runs/mt50-regression/last", ["--guidance-scale", "1"]),
    "cfm-1": ("Flow matching 1-NFE, w=2", "runs/mt50-cfm/last", ["--nfe", "1"]),
    "cfm-10": ("Flow matching 10-NFE, w=2", "runs/mt50-cfm/last", ["--nfe", "10"]),
    "ddim-16": ("DDIM 16 steps, w=2", "runs/mt50-diffusion/last", ["--nfe", "16"]),
    "elasticflow-6000": (
        "ElasticFlow 1-NFE, no guidance, 6,000 steps (shipped)",
        "runs/mt50-meanflow-long/ckpt_0006000",
        ["--nfe", "1", "--guidance-scale", "1"],
    ),
    "expert": ("Scripted expert (reference)", "expert", []),
}
MODES: dict[str, list[str]] = {
    "standard": [],
    "latency": ["--latency", "measured"],
    "perturb": ["--perturb"],
    "paraphrase": ["--instructions", "paraphrase"],
    "zero-noise": ["--noise", "zero"],
    "horizon-short": ["--horizon", "0.2"],
    "horizon-long": ["--horizon", "1.0"],
}
#: (method, mode) rows of the matrix, in run order.
ROWS: list[tuple[str, str]] = (
    [(m, "standard") for m in METHODS]
    + [(m, "latency") for m in METHODS if m != "expert"]
    + [(m, "perturb") for m in METHODS]
    + [(m, "paraphrase") for m in ("elasticflow", "regression", "cfm-10")]
    + [("elasticflow", "horizon-short"), ("elasticflow", "horizon-long")]
    + [(m, "zero-noise") for m in ("elasticflow-noguid", "cfm-10", "elasticflow")]
)
#: The interval every row was measured at: a plan every 8 control steps, 4 blended steps (then
#: ``elasticflow eval``'s defaults; its defaults now come from the model's operating point, so
#: they are passed explicitly and a rerun reproduces the stored row).
PROTOCOL = ["--replan-every", "8", "--blend-steps", "4"]
#: Latencies of the method paper's 150M model (RTX 4090): ElasticFlow 14 ms, CFM 10-NFE 140 ms.
PAPER_LATENCY = {"elasticflow": "14", "cfm-10": "140"}


def row_name(method: str, mode: str) -> str:
    return f"{method}__{mode}"


def command(method: str, mode: str, episodes: int, workers: int = 0) -> list[str]:
    _, model, flags = METHODS[method]
    name = row_name(method, mode)
    mode_flags = MODES.get(mode, [])
    if mode == "paper-latency":
        mode_flags = ["--latency", PAPER_LATENCY[method]]
    return (
        ["elasticflow", "eval", "--model", model, "--suite", "metaworld", "--tasks", "mt50",
         "--episodes", str(episodes), "--seed", "1", *flags, *mode_flags,
         "--json", f"docs/metaworld/{name}.json", "--plot", f"docs/metaworld/{name}.png",
         "--name", f"{METHODS[method][0]} [{mode}]",
         *(["--workers", str(workers)] if workers else []), *PROTOCOL]
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    rows = ROWS + [(m, "paper-latency") for m in PAPER_LATENCY]
    if args.only:
        wanted = set(args.only.split(","))
        rows = [r for r in rows if row_name(*r) in wanted or r[0] in wanted or r[1] in wanted]
    OUT.mkdir(parents=True, exist_ok=True)
    exe = str(Path(sys.executable).with_name("elasticflow"))
    for method, mode in rows:
        if (OUT / f"{row_name(method, mode)}.json").exists():
            continue
        cmd = command(method, mode, args.episodes, args.workers)
        print("$", shlex.join(cmd), flush=True)
        code = subprocess.call([exe, *cmd[1:]], cwd=ROOT)
        if code != 0:
            print(f"row {row_name(method, mode)} failed with exit code {code}", file=sys.stderr)
            return code
    return 0


def _load(method: str, mode: str) -> dict[str, Any] | None:
    p = OUT / f"{row_name(method, mode)}.json"
    return json.loads(p.read_text()) if p.exists() else None


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def _sci(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def table(args: argparse.Namespace) -> int:
    from elasticflow.benchmark.metaworld import MT10

    lines = ["<!-- generated by: .venv/bin/python experiments/metaworld_summary.py table -->", ""]
    header = (
        "| method | NFE | params | standard | short | medium | long | MT10 | latency mode "
        "| perturb | paraphrase | jerk (actions) | jerk (EE) | p50 ms | p99 ms |"
    )
    lines += [header, "|" + "---|" * 15]
    points = []
    for method, (label, _, _) in METHODS.items():
        std = _load(method, "standard")
        if std is None:
            continue
        lat, per, par = (_load(method, m) for m in ("latency", "perturb", "paraphrase"))
        cfg = std["config"]
        mt10 = sum(std["tasks"][t]["success_rate"] for t in MT10) / len(MT10)
        g = std["groups"]
        lines.append(
            f"| {label} | {cfg.get('nfe', '-')} | {cfg.get('parameters', 0):,} "
            f"| **{_pct(std['mean_success'])}** | {_pct(g['short']['success_rate'])} "
            f"| {_pct(g['medium']['success_rate'])} | {_pct(g['long']['success_rate'])} "
            f"| {_pct(mt10)} | {_pct(lat['mean_success'] if lat else None)} "
            f"| {_pct(per['mean_success'] if per else None)} "
            f"| {_pct(par['mean_success'] if par else None)} | {_sci(std['jerk_mean'])} "
            f"| {_sci(std['jerk_ee_mean'])} | {_sci(std['latency_ms']['p50'])} "
            f"| {_sci(std['latency_ms']['p99'])} |"
        )
        if std["latency_ms"]["p50"] is not None:
            points.append((label, std["latency_ms"]["p50"], std["mean_success"],
                           lat["mean_success"] if lat else None))  # fmt: skip
    paper = [(m, _load(m, "paper-latency")) for m in PAPER_LATENCY]
    if any(r for _, r in paper):
        lines += ["", "Simulated at the method paper's latencies (150M model on an RTX 4090):", "",
                  "| method | simulated latency | MT50 success |", "|---|---|---|"]  # fmt: skip
        for m, r in paper:
            if r is not None:
                lines.append(
                    f"| {METHODS[m][0]} | {PAPER_LATENCY[m]} ms | {_pct(r['mean_success'])} |"
                )
    horizon = [(m, _load("elasticflow", m)) for m in ("standard", "horizon-short", "horizon-long")]
    if all(r is not None for _, r in horizon[1:]):
        lines += ["", "Control horizon T at inference (ElasticFlow 1-NFE, w=2, standard mode):", ""]
        lines += ["| T | MT50 | short | medium | long | jerk (actions) |", "|---" * 6 + "|"]
        for mode, r in horizon:
            assert r is not None
            g = r["groups"]
            label = {"standard": "auto (horizon head)", "horizon-short": "0.2 s (forced)",
                     "horizon-long": "1.0 s (forced)"}[mode]  # fmt: skip
            lines.append(
                f"| {label} | {_pct(r['mean_success'])} | {_pct(g['short']['success_rate'])} "
                f"| {_pct(g['medium']['success_rate'])} | {_pct(g['long']['success_rate'])} "
                f"| {_sci(r['jerk_mean'])} |"
            )
    # per-task table
    std_rows = {m: _load(m, "standard") for m in METHODS}
    present = [m for m, r in std_rows.items() if r is not None]
    if present:
        lines += ["", "Per task, standard mode (success %, 20 episodes each):", "",
                  "| task | group | " + " | ".join(METHODS[m][0] for m in present) + " |",
                  "|" + "---|" * (2 + len(present))]  # fmt: skip
        first = std_rows[present[0]]
        assert first is not None
        for t, v in first["tasks"].items():
            cells = []
            for m in present:
                r = std_rows[m]
                assert r is not None
                cells.append(_pct(r["tasks"][t]["success_rate"]))
            lines.append(f"| {t} | {v['group']} | " + " | ".join(cells) + " |")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    if points:
        simulated = [
            (METHODS[m][0], float(PAPER_LATENCY[m]), r["mean_success"]) for m, r in paper if r
        ]
        _plot_latency(points, simulated, OUT / "success_vs_latency.png")
    return 0


def _plot_latency(
    points: list[tuple[str, float, float, float | None]],
    simulated: list[tuple[str, float, float]],
    path: Path,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.2, 4.6))
    colors = {}
    for label, ms, std, lat in points:
        (line,) = ax.plot([ms], [100 * std], "o")
        colors[label] = line.get_color()
        if lat is not None:
            ax.plot([ms], [100 * lat], "x", color=line.get_color(), ms=8)
        ax.annotate(label, (ms, 100 * std), fontsize=6.5, xytext=(4, 3), textcoords="offset points")
    for label, ms, success in simulated:
        ax.plot([ms], [100 * success], "^", color=colors.get(label, "k"), ms=7)
        ax.annotate(f"{label} at {ms:.0f} ms (simulated)", (ms, 100 * success), fontsize=6.5,
                    xytext=(4, -9), textcoords="offset points")  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlim(1.5, 400)
    ax.set_xlabel("policy latency p50, batch 1, 1 CPU thread (ms, log)")
    ax.set_ylabel("MT50 success (%)")
    ax.set_title("o: standard mode   x: latency mode (measured latency)   ^: latency mode at the "
                 "method paper's latencies", fontsize=7.5)  # fmt: skip
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--only", default=None)
    r.add_argument("--episodes", type=int, default=20)
    r.add_argument("--workers", type=int, default=0)
    sub.add_parser("table")
    args = p.parse_args()
    return run(args) if args.cmd == "run" else table(args)


if __name__ == "__main__":
    raise SystemExit(main())
