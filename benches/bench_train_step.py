"""MeanFlow training-step time against flow matching (and diffusion) on the same network.

The MeanFlow step computes ``u`` and ``du/dt`` in one forward-mode JVP (``torch.func.jvp``)
before the backward pass; flow matching needs a plain forward. This prints the time of one
full optimiser step (loss, backward, AdamW) per objective and the ratio meanflow / cfm (the JVP
overhead), measured side by side in one run, for a few model sizes.

    .venv/bin/python benches/bench_train_step.py [--quick] [--device cpu|cuda] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from elasticflow.config import ModelConfig, ObjectiveConfig
from elasticflow.objectives import Objective
from elasticflow.policy import ElasticFlowPolicy

SIZES = {
    "tiny": dict(hidden=32, depth=2, heads=2),
    "small": dict(hidden=128, depth=4, heads=4),
    "base": dict(hidden=256, depth=6, heads=8),
}


def step_time(
    size: str, kind: str, batch: int, repeats: int, device: torch.device
) -> dict[str, Any]:
    """Median seconds of one optimiser step of ``kind`` on the ``size`` network."""
    torch.manual_seed(0)
    cfg = ModelConfig(action_dim=4, state_dim=39, num_knots=16, **SIZES[size])  # type: ignore[arg-type]
    model = ElasticFlowPolicy(cfg, lang_dim=384).to(device)
    obj = Objective(ObjectiveConfig(kind=kind))  # type: ignore[arg-type]
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    state = torch.randn(batch, 39, device=device)
    lang = torch.randn(batch, 12, 384, device=device)
    mask = torch.ones(batch, 12, dtype=torch.bool, device=device)
    x = torch.rand(batch, 16, 4, device=device) * 2 - 1
    h = torch.full((batch,), 0.5, device=device)

    def one() -> None:
        ctx = model.encode_context(state, lang, mask)
        loss, _ = obj.loss(model, x, h, ctx)
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(3):
        one()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        one()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "parameters": model.num_parameters()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny and small only, fewer repeats")
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    device = torch.device(args.device)
    sizes = ["tiny", "small"] if args.quick else list(SIZES)
    repeats = 5 if args.quick else 15
    print(f"device={device} threads={torch.get_num_threads()} torch={torch.__version__} "
          f"batch={args.batch} platform={platform.platform()}")  # fmt: skip
    print(f"{'size':6s} {'params':>9s} {'meanflow ms':>12s} {'cfm ms':>9s} {'diffusion ms':>13s} "
          f"{'meanflow/cfm':>13s}")  # fmt: skip
    out: dict[str, Any] = {}
    for size in sizes:
        row = {
            k: step_time(size, k, args.batch, repeats, device)
            for k in ("meanflow", "cfm", "diffusion")
        }
        ratio = row["meanflow"]["median_s"] / row["cfm"]["median_s"]
        out[size] = {k: v["median_s"] for k, v in row.items()} | {
            "parameters": row["cfm"]["parameters"],
            "jvp_overhead_ratio": ratio,
        }
        print(f"{size:6s} {row['cfm']['parameters']:9d} {row['meanflow']['median_s'] * 1e3:12.1f} "
              f"{row['cfm']['median_s'] * 1e3:9.1f} {row['diffusion']['median_s'] * 1e3:13.1f} "
              f"{ratio:12.2f}x")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
