"""An independent sweep of what ElasticFlow reads from outside (issue 24): every field of a
checkpoint's ``config.json`` deleted, mistyped and out of range (through ``eval`` and
``export``), legacy ``torch.save`` files of every shape (``convert``), MCAP logs damaged at
every offset (``recover-log``), and states and noise a sensor could send (``ExportedPolicy``).

Each case runs in a worker process (so a native crash or a hang is recorded, not fatal) and is
classified:

- ``ok``: refused with exit 2 (1 for an unrecoverable log) and one line on stderr that names the
  key (the field cases), with no output written; or accepted where acceptance is right (a valid
  value; an export that its own loader then loads and plans with).
- a defect: ``traceback`` (an exception escaped the command), ``crash`` (the process died),
  ``hang`` (past the time limit), ``multiline`` (more than one line of error), ``unnamed``
  (the error does not name the key), ``written`` (a refused command left an output or a
  temporary), ``accepted`` (a deleted or nonsense field accepted), ``unloadable`` (export wrote
  a file that ExportedPolicy refuses), ``garbage`` (a plan returned for a bad state).

``python experiments/input_sweep.py --out out/input_sweep.json [--only checkpoint,legacy,log,state]
[--workers 2]`` prints one line per defect and a count per family and class; the JSON holds
every case. Budget on the 2-core development machine: see the closing note of issue 24.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SHIPPED = REPO / "models" / "elasticflow-mt50"
SHIPPED_EXPORT = REPO / "models" / "elasticflow-mt50.pt2"
CASE_TIMEOUT_S = 120.0
MISSING = object()  # "delete this key"
#: config.json keys a checkpoint may leave out (docs/checkpoints.md)
OPTIONAL_KEYS = {"source", "operating_point"}


@dataclass
class Case:
    family: str
    name: str
    kind: str  # "cli" | "state"
    args: list[str] = field(default_factory=list)
    key: str | None = None  # the key the error must name
    must_fail: bool = True  # False: a valid value, acceptance is right
    outputs: list[str] = field(default_factory=list)  # must not exist after a refusal
    folder: str | None = None  # must hold no temporaries after the command
    check_export: str | None = None  # an accepted export to load and plan with
    check_log: str | None = None  # an accepted recovery: the log must hold messages
    state: Any = None
    noise_shape: list[int] | None = None


@dataclass
class Result:
    family: str
    name: str
    verdict: str
    code: int | None
    stderr: str
    seconds: float


# ------------------------------------------------------------------------------------------
# Cases
# ------------------------------------------------------------------------------------------


def _leaves(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        path = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and v:
            out.append((path, v))
            out += _leaves(v, path)
        else:
            out.append((path, v))
    return out


def _mutations(value: Any) -> list[tuple[str, Any, bool]]:
    """(label, new value, must fail) for a field holding ``value``."""
    if isinstance(value, bool):
        more = [("null", None, True), ("int", 0, True), ("str", "yes", True)]
    elif isinstance(value, int | float):
        more = [
            ("null", None, True), ("str", "abc", True), ("bool", True, True),
            ("zero", 0, False), ("negative", -1, False), ("nan", math.nan, True),
            ("inf", math.inf, True), ("-inf", -math.inf, True), ("huge", 1e308, False),
            ("big-int", 10**15, False), ("list", [1], True),
        ]  # fmt: skip
    elif isinstance(value, str):
        more = [("null", None, False), ("int", 7, False), ("empty", "", False),
                ("other", "nonsense", False), ("list", ["x"], True)]  # fmt: skip
    elif isinstance(value, list):
        more = [("null", None, False), ("empty", [], False), ("str", "x", True),
                ("nested", [[1]], True)]  # fmt: skip
    elif isinstance(value, dict):
        more = [("null", None, True), ("list", [], True), ("int", 3, True), ("empty", {}, True)]
    else:
        more = [("int", 3, False), ("str", "x", False)]
    return [("deleted", MISSING, True), *more]


def _set(d: dict[str, Any], path: str, value: Any) -> None:
    *parents, last = path.split(".")
    for p in parents:
        d = d[p]
    if value is MISSING:
        del d[last]
    else:
        d[last] = value


def _checkpoint_folder(root: Path, name: str, meta: dict[str, Any]) -> Path:
    folder = root / name
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(meta, indent=1))  # NaN tokens allowed
    try:
        os.link(SHIPPED / "model.safetensors", folder / "model.safetensors")
    except OSError:
        shutil.copy(SHIPPED / "model.safetensors", folder / "model.safetensors")
    return folder


def checkpoint_cases(root: Path, commands: list[str]) -> list[Case]:
    """Every field of the shipped config.json deleted, mistyped and out of range."""
    base = json.loads((SHIPPED / "config.json").read_text())
    cases: list[Case] = []
    extra = {
        "norm_stats.state_mean": [("short", [0.0] * 5, True)],
        "norm_stats.action_min": [("short", [-1.0] * 2, True)],
    }
    for path, value in _leaves(base):
        if path == "format":
            continue
        for label, new, must_fail in _mutations(value) + extra.get(path, []):
            if label == "deleted" and path in OPTIONAL_KEYS:
                must_fail = False
            meta = copy.deepcopy(base)
            _set(meta, path, new)
            name = f"{path}={label}"
            folder = _checkpoint_folder(root, name.replace("/", "_"), meta)
            leaf = path.rsplit(".", 1)[-1]
            for cmd in commands:
                out_dir = root / f"{folder.name}.{cmd}"  # one folder per case: its leftovers
                out_dir.mkdir()
                out = out_dir / "out"
                if cmd == "export":
                    args = ["export", str(folder), "--out", str(out), "--format", "torchscript"]
                else:
                    args = ["eval", "--model", str(folder), "--tasks", "reach-v3",
                            "--episodes", "1", "--workers", "0", "--json", str(out)]  # fmt: skip
                cases.append(Case(
                    "checkpoint", f"{cmd} {name}", "cli", args, key=leaf,
                    must_fail=must_fail, outputs=[str(out)], folder=str(out_dir),
                    check_export=str(out) if cmd == "export" else None,
                ))  # fmt: skip
    return cases


def legacy_cases(root: Path) -> list[Case]:
    """Legacy v1 files (legal weights_only pickles) of every shape."""
    import torch

    from elasticflow.modeling.checkpoint import LEGACY_FORMAT, load_checkpoint

    ck = load_checkpoint(SHIPPED)
    good: dict[str, Any] = {k: v for k, v in ck.items() if k not in ("format",)}
    good["format"] = LEGACY_FORMAT
    good["norm_stats"] = {k: torch.tensor(v) for k, v in ck["norm_stats"].items()}
    first = next(iter(good["ema"]))
    variants: list[tuple[str, Any, bool]] = [("valid", good, False)]
    # optional keys, and replacements that are legal values of their field
    optional = {"source", "operating_point", "model", "weights"}  # weights: "ema" by default
    legal = {("step", "int"), ("commit", "none"), ("commit", "str"), ("source", "str"),
             ("source", "none"), ("train_seconds", "int"), ("control_hz", "int")}  # fmt: skip
    for key in list(good):
        variants.append((f"{key} deleted", {k: v for k, v in good.items() if k != key},
                         key not in optional))  # fmt: skip
        for label, new in (("list", [1, 2]), ("str", "x"), ("none", None), ("int", 3)):
            variants.append((f"{key}={label}", {**good, key: new}, (key, label) not in legal))
    variants += [
        ("ema tensor is a string", {**good, "ema": {**good["ema"], first: "x"}}, True),
        ("ema nan", {**good, "ema": {**good["ema"], first: good["ema"][first] * math.nan}}, True),
        ("norm_stats key missing", {**good, "norm_stats": {"action_min": torch.zeros(4)}}, True),
        ("norm_stats list", {**good, "norm_stats": [1, 2]}, True),
        ("top-level list", [good], True),
        ("plain tensor", torch.zeros(3), True),
    ]
    cases = []
    for i, (label, obj, must_fail) in enumerate(variants):
        src = root / f"legacy_{i}.pt"
        torch.save(obj, src)
        out_dir = root / f"legacy_{i}"
        out_dir.mkdir()
        out = out_dir / "out"
        args = ["convert", str(src), str(out)]
        cases.append(Case("legacy", label, "cli", args, must_fail=must_fail,
                          outputs=[str(out)], folder=str(out_dir)))  # fmt: skip
    return cases


def _small_log(root: Path) -> bytes:
    from elasticflow.cli import main

    log = root / "small.mcap"
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        # 1.2 s: two 0.5 s flushes and the close, so the log holds three chunks (a cut keeps
        # the chunks before it)
        code = main(["loop-demo", "--seconds", "1.2", "--log", str(log)])
    if code != 0:
        raise RuntimeError(f"loop-demo --log exited {code}")
    return log.read_bytes()


def log_cases(root: Path, stride: int) -> list[Case]:
    """A real log with one byte flipped at every ``stride``-th offset, truncated at every
    ``stride``-th offset, and a few hand-made files."""
    raw = _small_log(root)
    variants: list[tuple[str, bytes]] = []
    for off in range(0, len(raw), stride):
        b = bytearray(raw)
        b[off] ^= 0xFF
        variants.append((f"flip@{off}", bytes(b)))
        variants.append((f"truncate@{off}", raw[:off]))
    magic = raw[:8]
    variants += [
        ("magic only", magic),
        ("magic + random", magic + os.urandom(256)),
        ("huge record length", magic + b"\x03" + (2**62).to_bytes(8, "little") + b"x" * 32),
        ("empty", b""),
    ]
    cases = []
    for i, (label, data) in enumerate(variants):
        folder = root / f"log_{i}"
        folder.mkdir()
        src = folder / "in.mcap"
        src.write_bytes(data)
        out = folder / "out.mcap"
        cases.append(Case("log", label, "cli", ["recover-log", str(src), str(out)],
                          must_fail=False, folder=str(folder), check_log=str(out)))  # fmt: skip
    return cases


def state_cases() -> list[Case]:
    """States and noise a faulty sensor or caller could hand ``ExportedPolicy.plan``."""
    import numpy as np

    good = [0.0] * 39
    bad: list[tuple[str, Any]] = [
        ("nan@3", [*good[:3], math.nan, *good[4:]]), ("inf@0", [math.inf, *good[1:]]),
        ("1e30@38", [*good[:38], 1e+30]), ("short", good[:5]), ("long", [*good, 0.0]),
        ("2-d", [good, good]), ("complex", np.zeros(39, np.complex64)),
        ("object", np.array([None] * 39, dtype=object)), ("string", "0" * 39), ("empty", []),
    ]  # fmt: skip
    cases = [Case("state", label, "state", state=s) for label, s in bad]
    for shape in ([1, 16, 3], [2, 16, 4], [64], [1, 15, 4]):
        cases.append(Case("state", f"noise{shape}", "state", state=good, noise_shape=shape))
    return cases


# ------------------------------------------------------------------------------------------
# Running
# ------------------------------------------------------------------------------------------


def _temporaries(folder: str | None, before: set[str]) -> list[str]:
    if folder is None:
        return []
    now = {p.name for p in Path(folder).iterdir()}
    new = now - before - {n for n in now if n.startswith(".elasticflow-probe-")}  # other workers'
    return sorted(n for n in new if n.startswith(".") or n.endswith((".tmp", ".partial")))


def _load_export(path: str) -> str | None:
    import numpy as np

    from elasticflow.deploy.exported import ExportedPolicy

    try:
        policy = ExportedPolicy(path)
        plan = policy.plan(np.zeros(policy.state_dim, np.float32), "reach the goal")
        if not np.isfinite(plan.knots).all():
            return "export plans non-finite knots"
    except Exception as e:
        return f"{type(e).__name__}: {e}"
    return None


def _check_log(path: str) -> str | None:
    from elasticflow.deploy.logger import read_log

    try:
        n = len(read_log(path).messages)
    except Exception as e:
        return f"the recovered log does not read: {type(e).__name__}: {e}"
    return None if n > 0 else "exit 0 with a recovered log of 0 messages"


def _run_cli(case: Case) -> tuple[str, int | None, str]:
    from elasticflow.cli import main

    before = {p.name for p in Path(case.folder).iterdir()} if case.folder else set()
    err, out = io.StringIO(), io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = int(main(case.args))
    except SystemExit as e:
        code = int(e.code or 0) if not isinstance(e.code, str) else 2
    except BaseException:
        return "traceback", None, traceback.format_exc(limit=3)
    text = err.getvalue()
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith(" ")]
    left = _temporaries(case.folder, before)
    if "Traceback" in text:
        return "traceback", code, text
    if code == 0:
        if left:
            return "written", code, f"temporaries left: {left}"
        if case.must_fail:
            return "accepted", code, text
        if case.check_export:
            why = _load_export(case.check_export)
            if why:
                return "unloadable", code, why
        if case.check_log:
            why = _check_log(case.check_log)
            if why:
                return "accepted", code, why
        return "ok", code, text
    errors = [ln for ln in lines if "error" in ln.lower() or ln.startswith("elasticflow")]
    if len(errors) > 1 and code != 1:
        return "multiline", code, text
    if any(Path(o).exists() for o in case.outputs) or left:
        return "written", code, f"{text} / left: {left}"
    if case.key and case.key not in text:
        return "unnamed", code, text
    return "ok", code, text


def _run_state(case: Case) -> tuple[str, int | None, str]:
    import numpy as np
    import torch

    from elasticflow.deploy.exported import ExportedPolicy

    policy = ExportedPolicy(str(SHIPPED_EXPORT))
    noise = None if case.noise_shape is None else torch.zeros(*case.noise_shape)
    try:
        plan = policy.plan(case.state, "reach the goal", noise=noise)
    except ValueError as e:
        msg = str(e)
        return ("ok" if "\n" not in msg.strip() else "multiline"), 2, msg
    except Exception:
        return "traceback", None, traceback.format_exc(limit=3)
    finite = bool(np.isfinite(plan.knots).all())
    return "garbage", 0, f"returned a plan (finite={finite})"


def _worker(tasks: Any, results: Any) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    while True:
        item = tasks.get()
        if item is None:
            return
        index, case = item
        t0 = time.perf_counter()
        runner = _run_cli if case.kind == "cli" else _run_state
        try:
            verdict, code, text = runner(case)
        except BaseException:
            verdict, code, text = "traceback", None, traceback.format_exc(limit=3)
        results.put((index, verdict, code, text[-2000:], time.perf_counter() - t0))


def run_cases(cases: list[Case], workers: int) -> list[Result]:
    """Runs ``cases`` in ``workers`` processes; a process that dies or hangs on a case is
    recorded as ``crash`` / ``hang`` for it and replaced."""
    ctx = mp.get_context("spawn")
    results: dict[int, Result] = {}
    pending = list(enumerate(cases))
    while pending:
        tasks, out = ctx.Queue(), ctx.Queue()
        for item in pending:
            tasks.put(item)
        procs = [ctx.Process(target=_worker, args=(tasks, out)) for _ in range(workers)]
        for p in procs:
            tasks.put(None)
            p.start()
        done_here: set[int] = set()
        while len(done_here) < len(pending):
            try:
                index, verdict, code, text, sec = out.get(timeout=CASE_TIMEOUT_S)
            except Exception:  # queue.Empty: every worker silent for the case limit
                break
            c = cases[index]
            results[index] = Result(c.family, c.name, verdict, code, text, sec)
            done_here.add(index)
            if verdict != "ok":
                print(f"[{verdict}] {c.family}: {c.name}: {text.strip().splitlines()[-1:]}")
        remaining = [(i, c) for i, c in pending if i not in done_here]
        dead = [p for p in procs if p.exitcode not in (None, 0)]
        for p in procs:
            p.kill()
        if remaining:  # the first unfinished case is the one that crashed or hung
            i, c = remaining[0]
            verdict = "crash" if dead else "hang"
            results[i] = Result(c.family, c.name, verdict, None, "", CASE_TIMEOUT_S)
            print(f"[{verdict}] {c.family}: {c.name}")
            remaining = remaining[1:]
        pending = remaining
    return [results[i] for i in range(len(cases))]


def main(argv: list[str] | None = None) -> int:
    """Builds the cases, runs them and writes the JSON; exit 1 when any defect is found."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="JSON report")
    ap.add_argument("--only", default="checkpoint,legacy,log,state")
    ap.add_argument("--commands", default="export,eval", help="checkpoint family commands")
    ap.add_argument("--log-stride", type=int, default=7, help="offsets between damaged bytes")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    families = args.only.split(",")
    root = Path(tempfile.mkdtemp(prefix="elasticflow-sweep-", dir=REPO / "out"))
    t0 = time.perf_counter()
    cases: list[Case] = []
    if "checkpoint" in families:
        cases += checkpoint_cases(root, args.commands.split(","))
    if "legacy" in families:
        cases += legacy_cases(root)
    if "log" in families:
        cases += log_cases(root, args.log_stride)
    if "state" in families:
        cases += state_cases()
    print(f"{len(cases)} cases in {root}", flush=True)
    results = run_cases(cases, args.workers)
    counts = Counter((r.family, r.verdict) for r in results)
    for (fam, verdict), n in sorted(counts.items()):
        print(f"{fam:12s} {verdict:12s} {n}")
    report = {
        "command": "python experiments/input_sweep.py " + " ".join(argv or sys.argv[1:]),
        "cases": len(results),
        "seconds": round(time.perf_counter() - t0, 1),
        "counts": {f"{f}/{v}": n for (f, v), n in sorted(counts.items())},
        "results": [asdict(r) for r in results],
    }
    Path(args.out).write_text(json.dumps(report, indent=1))
    shutil.rmtree(root, ignore_errors=True)
    return 0 if all(r.verdict == "ok" for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
