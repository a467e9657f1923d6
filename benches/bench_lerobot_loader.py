"""The data side of one training batch, LeRobot's loader against ElasticFlow's, on one dataset.

LeRobot (``lerobot-train``, also with ``--policy.type=elasticflow``): ``batch`` calls of
``LeRobotDataset.__getitem__``, each gathering the state and the next ``window`` actions
(``delta_timestamps``). ElasticFlow (``elasticflow train``): the same batch from arrays built
once, the windows gathered by index and resampled to knots (``ChunkSampler.knots_batch``) with
their elastic labels looked up. Both on one thread, side by side in one run; the ratio is the
figure to trust. Needs the LeRobot environment::

    HF_HUB_OFFLINE=1 .venv-lerobot/bin/python benches/bench_lerobot_loader.py \\
        --root data/lerobot/metaworld_mt50 [--batches 10] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", required=True, help="a LeRobotDataset v3.0 folder")
    ap.add_argument("--state-key", default="observation.environment_state")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batches", type=int, default=10)
    ap.add_argument("--window", type=int, default=81, help="actions per sample (1 s at 80 Hz)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from elasticflow.modeling.normalization import NormStats
    from elasticflow.training.chunks import ChunkSampler
    from elasticflow.training.demo_file import DemoDataset

    torch.set_num_threads(1)
    window = {"action": [i / 80 for i in range(args.window)]}
    lr = LeRobotDataset("local/bench", root=args.root, delta_timestamps=window)
    ds = DemoDataset(args.root, state_keys=[args.state_key])
    sampler = ChunkSampler(ds, NormStats.from_dataset(ds), num_knots=16, horizon="label",
                           t_min=0.2, t_max=(args.window - 1) / ds.control_hz)  # fmt: skip
    labels, states = sampler.horizon_labels(), sampler.states()
    rng = np.random.default_rng(0)
    ours, theirs = [], []
    for _ in range(args.batches):
        idx = rng.integers(0, len(lr), args.batch)
        t0 = time.perf_counter()
        items = [lr[int(i)] for i in idx]
        torch.stack([x["action"] for x in items])
        theirs.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        sampler.knots_batch(idx, labels[idx])
        states[idx]
        ours.append(time.perf_counter() - t0)
    a, b = float(np.median(theirs)) * 1e3, float(np.median(ours)) * 1e3
    out = {"batch": args.batch, "window": args.window, "batches": args.batches,
           "lerobot_ms_per_batch": a, "lerobot_ms_per_sample": a / args.batch,
           "elasticflow_ms_per_batch": b, "ratio_lerobot_over_elasticflow": a / b}  # fmt: skip
    print(f"LeRobotDataset.__getitem__ x {args.batch} ({args.window}-action windows): {a:.1f} ms "
          f"per batch ({a / args.batch:.3f} ms per sample)")  # fmt: skip
    print(f"ElasticFlow's precomputed arrays, knots and labels:      {b:.1f} ms per batch")
    print(f"lerobot / elasticflow: {a / b:.0f}x")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
