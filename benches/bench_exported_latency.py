"""Exported-model latency against eager PyTorch, and ElasticFlow 1-NFE against flow matching at
10 NFE on the same network, side by side in one run.

One call = one batch-1 Meta-World observation and instruction in, the chunk resampled to 80 Hz
control steps out (docs/design.md section 7; the instruction embedding is cached, as in the runner).
Every (method, format) pair is measured in interleaved rounds (round-robin, ``--rounds`` x
``--calls`` calls each after warm-up), so machine noise hits them alike.

- methods: ElasticFlow 1-NFE without guidance (the shipped ``models/elasticflow-mt50``) and
  with guidance ``w = 2``; flow matching 10-NFE ``w = 2`` on the same network. Flow matching uses
  ``--cfm CHECKPOINT`` when given (e.g. ``runs/mt50-cfm/last`` from docs/results.md), else the
  shipped network's own weights driven by the flow-matching sampler: same architecture, same
  number of network calls, so the same latency (its actions are meaningless; only time counts).
- formats: eager (:class:`elasticflow.modeling.inference.ChunkPolicy`), TorchScript,
  ``torch.export`` (pt2) and AOTInductor (aoti, compiled at the start: about a minute per
  method) files written by :func:`elasticflow.deploy.export.export_model` (:class:`ExportedPolicy`).

    .venv/bin/python benches/bench_exported_latency.py [--threads 1] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from elasticflow._core import resample_chunk
from elasticflow.benchmark.instructions import canonical
from elasticflow.benchmark.metaworld import MetaWorldTask
from elasticflow.deploy.export import export_model
from elasticflow.deploy.exported import ExportedPolicy
from elasticflow.modeling.checkpoint import load_checkpoint, save_checkpoint
from elasticflow.modeling.inference import ChunkPolicy
from elasticflow.modeling.loading import DEFAULT_MODEL

HZ = 80.0
FORMATS = ("torchscript", "pt2", "aoti")


def cfm_checkpoint(src: Path | None, tmp: Path) -> tuple[Path, str]:
    """A flow-matching checkpoint with the shipped network's size: ``src`` or a re-labelled copy
    of the shipped weights (timing only)."""
    if src is not None:
        return src, f"trained ({src})"
    ck = load_checkpoint(DEFAULT_MODEL)
    ck.pop("format")
    ck["config"]["objective"]["kind"] = "cfm"
    ck["config"]["objective"]["nfe"] = 10
    out = tmp / "cfm_same_network"
    save_checkpoint(out, ck)
    return out, "the shipped network's weights under the flow-matching sampler (timing only)"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--calls", type=int, default=60, help="calls per pair per round")
    p.add_argument("--cfm", type=Path, default=None, help="trained flow-matching checkpoint")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    env = MetaWorldTask("pick-place-v3")
    state = env.reset(0).state.astype(np.float32)
    text = canonical("pick-place-v3")
    tmp = Path(tempfile.mkdtemp(prefix="ef-latency-"))
    cfm, cfm_note = cfm_checkpoint(args.cfm, tmp)
    methods = {  # label -> (checkpoint, nfe, w)
        "ElasticFlow 1-NFE, no guidance": (DEFAULT_MODEL, 1, 1.0),
        "ElasticFlow 1-NFE, w=2": (DEFAULT_MODEL, 1, 2.0),
        "Flow matching 10-NFE, w=2": (cfm, 10, 2.0),
    }
    calls: dict[tuple[str, str], Callable[[], object]] = {}
    sizes: dict[str, int] = {}
    for label, (ck, nfe, w) in methods.items():
        eager = ChunkPolicy(ck, nfe=nfe, guidance_scale=w)
        sizes[label] = eager.num_parameters

        def eager_call(e: ChunkPolicy = eager) -> object:
            c = e(state[None], [text])
            return resample_chunk(c.knots[0], float(c.horizon_s[0]), HZ)

        calls[(label, "eager")] = eager_call
        for fmt in FORMATS:
            name = f"{label[:6]}-{nfe}-{w}.{fmt}" + (".pt2" if fmt == "aoti" else "")
            path = export_model(ck, tmp / name, fmt=fmt, guidance_scale=w,
                                nfe=nfe)  # fmt: skip
            model = ExportedPolicy(path, guidance_scale=w)

            def exported_call(m: ExportedPolicy = model) -> object:
                plan = m.plan(state, text)
                return resample_chunk(plan.knots, plan.horizon_s, HZ)

            calls[(label, fmt)] = exported_call
    for fn in calls.values():  # warm-up (TorchScript optimises its graph on the first calls)
        for _ in range(20):
            fn()
    times: dict[tuple[str, str], list[float]] = {k: [] for k in calls}
    for _ in range(args.rounds):
        for key, fn in calls.items():
            for _ in range(args.calls):
                t0 = time.perf_counter()
                fn()
                times[key].append((time.perf_counter() - t0) * 1e3)
    p50 = {k: float(np.percentile(v, 50)) for k, v in times.items()}
    rows: list[dict[str, Any]] = []
    print(f"{'method':32s} {'format':12s} {'p50 ms':>8s} {'p99 ms':>8s} {'eager/this':>11s}")
    for (label, fmt), ms in times.items():
        a = np.asarray(ms)
        row = {"method": label, "format": fmt, "p50_ms": p50[(label, fmt)],
               "p99_ms": float(np.percentile(a, 99)), "calls": int(a.size),
               "speedup_vs_eager": p50[(label, "eager")] / p50[(label, fmt)],
               "parameters": sizes[label]}  # fmt: skip
        rows.append(row)
        print(f"{label:32s} {fmt:12s} {row['p50_ms']:8.2f} {row['p99_ms']:8.2f}"
              f" {row['speedup_vs_eager']:10.2f}x")  # fmt: skip
    ratios = {
        fmt: p50[("Flow matching 10-NFE, w=2", fmt)] / p50[("ElasticFlow 1-NFE, w=2", fmt)]
        for fmt in ("eager", *FORMATS)
    }
    for fmt, r in ratios.items():
        print(f"flow matching 10-NFE / ElasticFlow 1-NFE (both w=2), {fmt:11s}: {r:5.2f}x")
    info = {"threads": args.threads, "batch": 1, "device": "cpu", "torch": torch.__version__,
            "machine": platform.processor() or platform.machine(), "cfm": cfm_note,
            "rounds": args.rounds, "calls_per_round": args.calls}  # fmt: skip
    print(info)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"rows": rows, "cfm_over_ef": ratios,
                                               "info": info}, indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
