"""A pixel policy's batch-1 call with its camera frame, beside the shipped state policy's, in
one run (docs/runtime.md, "From pixels").

Rows, measured in interleaved rounds (``--rounds`` x ``--calls`` calls after warm-up, so machine
noise hits them alike), p50 / p99 in ms and ``this / state`` of the p50s:

- ``pixels torchscript``, ``pixels aoti``: :meth:`ExportedPolicy.plan` of the pixel policy
  (``--model``, a checkpoint, exported here in both formats) on a rendered 64 x 64 frame of
  its camera and the proprioceptive state: uint8 frame in, normalisation, the CNN, the
  network and the denormalised chunk out;
- ``state aoti``: the shipped state policy's call (``elasticflow-mt50.pt2``), for scale;
- ``render``: one frame of the camera (copy, kinematics, render; what the camera thread
  spends per frame, off the control tick).

Every row runs at ``--threads`` intra-op threads (1: the runner's inference thread). The pixel
exports' chunks are checked against the eager policy on the same inputs.

    .venv/bin/python benches/bench_vision_call.py --model models/elasticflow-mt10-vision \\
        [--threads 1] [--json OUT]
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

from elasticflow.benchmark.metaworld import MetaWorldTask, proprio
from elasticflow.config import Camera
from elasticflow.deploy.export import export_model
from elasticflow.deploy.exported import ExportedPolicy
from elasticflow.modeling.inference import ChunkPolicy
from elasticflow.shipped import DEFAULT_EXPORTED

TASK, TEXT = "pick-place-v3", "pick up the puck and place it at the goal"


def _timed(fn: Callable[[], object], calls: int) -> list[float]:
    out = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="the pixel policy's checkpoint folder")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--calls", type=int, default=100)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json")
    args = p.parse_args(argv)
    if args.json is not None and args.json.exists() and not args.overwrite:
        p.error(f"--json: {args.json} exists (pass --overwrite to replace it)")
    torch.set_num_threads(args.threads)
    eager = ChunkPolicy(args.model)
    if eager.camera is None:
        print(f"{args.model}: not a pixel policy (no camera record)")
        return 2
    env = MetaWorldTask(TASK, camera=Camera.from_dict(eager.camera, "camera"))
    state = env.reset(1).state
    frame = env.render()
    s = proprio(state)
    rows: dict[str, Callable[[], object]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, name in (("torchscript", "m.pt"), ("aoti", "m.pt2")):
            path = export_model(args.model, Path(tmp) / name, fmt=fmt)
            policy = ExportedPolicy(path, threads=args.threads)
            z = policy.noise()
            want = eager(s[None], [TEXT], noise=z, images=frame[None, None]).knots[0]
            got = policy.plan(s, TEXT, noise=z, images=frame[None]).knots
            print(f"pixels {fmt}: max |exported - eager| = {np.abs(got - want).max():.2e}")
            policy.warmup(TEXT)
            rows[f"pixels {fmt}"] = lambda q=policy: q.plan(s, TEXT, images=frame[None])
        state_policy = ExportedPolicy(DEFAULT_EXPORTED, threads=args.threads)
        state_policy.warmup(TEXT)
        rows["state aoti"] = lambda: state_policy.plan(state.astype(np.float32), TEXT)
        rows["render"] = env.render
        samples: dict[str, list[float]] = {k: [] for k in rows}
        for _ in range(args.rounds):
            for k, fn in rows.items():
                samples[k] += _timed(fn, args.calls)
    env.close()
    base = float(np.percentile(samples["state aoti"], 50))
    result: dict[str, Any] = {"threads": args.threads, "machine": platform.machine(),
                              "processor": platform.processor(), "rows": {}}  # fmt: skip
    print(f"{'row':20s} {'p50 ms':>8s} {'p99 ms':>8s} {'/ state':>8s}")
    for k, ms in samples.items():
        p50, p99 = float(np.percentile(ms, 50)), float(np.percentile(ms, 99))
        result["rows"][k] = {"p50_ms": p50, "p99_ms": p99, "calls": len(ms)}
        print(f"{k:20s} {p50:8.2f} {p99:8.2f} {p50 / base:8.2f}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
