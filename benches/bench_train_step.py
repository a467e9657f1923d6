"""Training throughput: steps/s of each backbone x objective, eager and ``torch.compile``.

One full optimiser step (context encoding, loss with its JVP where the objective has one,
backward, AdamW) on the Meta-World sizes (docs/design.md section 8: 16 knots x 4-D actions, 39-D
state, 384-D MiniLM tokens), measured side by side in one run, so the ratios (the JVP overhead
of MeanFlow over flow matching, compiled over eager) are the figures to trust on a noisy
machine. The backbones are those of ``experiments/recipe_ablations.py``: the DiT of the old recipe
(hidden 96, depth 3) and the recipe's MLP (hidden 256, depth 3, mlp_ratio 2).

    .venv/bin/python benches/bench_train_step.py [--quick] [--batch 256] [--threads N]
        [--no-compile | --compile mlp/meanflow,...|all] [--backbones dit,mlp] [--json OUT]

``torch.compile`` is tried on the network (``mode="default"``); where a combination fails to
compile, or compiles to something that does not run under ``torch.func.jvp``, the row says so
and the error, instead of a time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from elasticflow.config import ModelConfig, ObjectiveConfig
from elasticflow.modeling.dit import DiTPolicy
from elasticflow.modeling.mlp import MLPPolicy
from elasticflow.modeling.objectives import GuidanceContext, Objective

BACKBONES: dict[str, dict[str, Any]] = {
    "dit": dict(backbone="dit", hidden=96, depth=3, heads=4, fourier_freqs=32),
    "mlp": dict(backbone="mlp", hidden=256, depth=3, mlp_ratio=2.0, fourier_freqs=32),
}
OBJECTIVES = ("regression", "cfm", "diffusion", "meanflow", "imf")


def step_time(
    backbone: str, kind: str, batch: int, repeats: int, device: torch.device, compile_: bool
) -> dict[str, Any]:
    """Median seconds of one optimiser step of ``kind`` on ``backbone``."""
    torch.manual_seed(0)
    cfg = ModelConfig(
        action_dim=4, state_dim=39, num_knots=16, guidance_input=kind == "imf",
        **BACKBONES[backbone],
    )  # fmt: skip
    cls = MLPPolicy if backbone == "mlp" else DiTPolicy
    model = cls(cfg, lang_dim=384).to(device)
    pred = "x" if kind in ("meanflow", "imf", "cfm") else "u"
    obj = Objective(ObjectiveConfig(kind=kind, prediction=pred, adaptive_p=0.0))  # type: ignore[arg-type]
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    net: Any = torch.compile(model) if compile_ else model
    state = torch.randn(batch, 39, device=device)
    lang = torch.randn(batch, 12, 384, device=device)
    mask = torch.ones(batch, 12, dtype=torch.bool, device=device)
    x = torch.rand(batch, 16, 4, device=device) * 2 - 1
    h = torch.full((batch,), 0.5, device=device)
    drop = torch.rand(batch, device=device) < 0.1

    def one() -> None:
        ctx = model.encode_context(state, lang, mask, drop_language=drop)
        g = None
        if kind == "imf":
            null = model.encode_context(state, lang, mask, drop_language=torch.ones_like(drop))
            g = GuidanceContext(cond=ctx, null=null, dropped=drop)
        loss, _ = obj.loss(net, x, h, ctx, g)
        opt.zero_grad()
        loss.backward()
        opt.step()

    try:
        for _ in range(3):
            one()
    except Exception as e:  # compile / functorch limitation: reported, not timed
        return {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:160]}"}
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        one()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"median_s": med, "steps_per_s": 1.0 / med, "parameters": model.num_parameters()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer repeats")
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: every core)")
    p.add_argument("--no-compile", action="store_true", help="eager only")
    p.add_argument(
        "--compile",
        default="mlp/regression,mlp/cfm,mlp/meanflow",
        help="backbone/objective pairs also timed under torch.compile (compiling costs minutes "
        "on 2 cores, so not every pair by default); 'all' for every pair",
    )
    p.add_argument("--backbones", default=",".join(BACKBONES), help="comma-separated subset")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads or max(1, os.cpu_count() or 1))
    device = torch.device(args.device)
    repeats = 5 if args.quick else 15
    print(f"device={device} threads={torch.get_num_threads()} torch={torch.__version__} "
          f"batch={args.batch} platform={platform.platform()}")  # fmt: skip
    print(f"{'backbone':8s} {'objective':10s} {'params':>9s} {'eager steps/s':>14s} "
          f"{'compiled steps/s':>17s} {'compiled/eager':>15s}")  # fmt: skip
    out: dict[str, Any] = {"threads": torch.get_num_threads(), "batch": args.batch, "rows": {}}
    chosen = [b for b in args.backbones.split(",") if b]
    unknown = sorted(set(chosen) - set(BACKBONES))
    if unknown:
        p.error(f"--backbones: unknown {unknown}; known: {sorted(BACKBONES)}")
    for backbone in chosen:
        for kind in OBJECTIVES:
            eager = step_time(backbone, kind, args.batch, repeats, device, False)
            pair = f"{backbone}/{kind}"
            skip = args.no_compile or (
                args.compile != "all" and pair not in args.compile.split(",")
            )
            comp = (
                {"error": "not run"}
                if skip
                else step_time(backbone, kind, args.batch, repeats, device, True)
            )
            row = {"eager": eager, "compiled": comp}
            if "median_s" in eager and "median_s" in comp:
                row["compiled_over_eager"] = eager["median_s"] / comp["median_s"]
            out["rows"][f"{backbone}/{kind}"] = row
            es = f"{eager['steps_per_s']:14.2f}" if "median_s" in eager else f"{'failed':>14s}"
            cs = f"{comp['steps_per_s']:17.2f}" if "median_s" in comp else f"{'failed':>17s}"
            if skip:
                cs = f"{'-':>17s}"
            ratio = row.get("compiled_over_eager")
            rs = f"{ratio:14.2f}x" if ratio else f"{'-':>15s}"
            print(f"{backbone:8s} {kind:10s} {eager.get('parameters', 0):9d} {es} {cs} {rs}")
            if "error" in comp and not skip:
                print(f"    compile: {comp['error']}")
        base = out["rows"][f"{backbone}/cfm"]["eager"]
        for kind in ("meanflow", "imf"):
            e = out["rows"][f"{backbone}/{kind}"]["eager"]
            if "median_s" in e and "median_s" in base:
                print(
                    f"    {backbone}: {kind} / cfm step time "
                    f"{e['median_s'] / base['median_s']:.2f}x"
                )
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
