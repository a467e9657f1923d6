"""One batch-1 policy call (``ExportedPolicy.plan``, the instruction cached, ``w = 1``: the
unguided single row) in every export format, side by side in one run, against today's format
(TorchScript, the shipped file's before issue 21).

Rows (each measured in interleaved rounds, ``--rounds`` x ``--calls`` calls after warm-up, so
machine noise hits them alike; p50 / p99 in ms and ``today / this`` of the p50s):

- ``plan``: the whole call through :class:`~elasticflow.deploy.exported.ExportedPolicy` for
  ``torchscript`` (today's), ``pt2``, ``aoti`` with MKL's matrix products (Inductor's default
  settings; not with ``--quick``) and ``aoti`` (with Inductor's C++ GEMM kernels, the
  fastest, and the default format of an MLP policy), at ``--threads`` intra-op threads and, for
  TorchScript and it, at 2 threads.
- ``graph``: the exported graph alone (no state check, no cache look-up, no conversions):
  TorchScript under ``no_grad`` (today's ``plan``) and under ``inference_mode``, TorchScript
  frozen and ``optimize_for_inference``-d, the AOTInductor package through
  ``aoti_load_package``'s wrapper and through its loader's ``boxed_run`` (what ``plan`` uses);
- ``parts``: the 21 matrix-vector products of the network alone through ``F.linear`` (MKL),
  through ``addmm`` on pre-transposed weights, and through numpy (OpenBLAS): the memory-bound
  floor of 8.1 MB of float32 weights per call.

Every format's actions are checked against today's on states near the data (max difference and
the states beyond 1e-5, same noise), and every format's, today's included, against a float64
evaluation of the same network on those and on states far outside the data, where float32
round-off alone moves the actions by up to ~1e-3 in any format (``--states`` states in all).

``--profile`` adds where today's call spends its time, op by op (``torch.profiler``).

    .venv/bin/python benches/bench_policy_call.py [--quick] [--profile] [--threads 1] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from elasticflow.deploy.export import export_model
from elasticflow.deploy.exported import ExportedPolicy
from elasticflow.modeling.loading import DEFAULT_MODEL, load_policy

TEXT = "pick up the puck and place it at the goal"
Call = Callable[[], object]


def export_all(src: Path, tmp: Path, quick: bool) -> dict[str, Path]:
    """The exports to compare: today's TorchScript, the new default, and the tried ones."""
    out = {"torchscript": export_model(src, tmp / "m.pt", fmt="torchscript")}
    out["aoti"] = export_model(src, tmp / "m_aoti.pt2", fmt="aoti")  # C++ GEMM kernels
    if not quick:
        out["pt2"] = export_model(src, tmp / "m.pt2", fmt="pt2")
        import elasticflow.deploy.export as ex

        configs = ex.AOTI_CONFIGS
        ex.AOTI_CONFIGS = {}  # Inductor's defaults: extern MKL matrix products
        try:
            out["aoti, MKL"] = export_model(src, tmp / "m_aoti_mkl.pt2", fmt="aoti")
        finally:
            ex.AOTI_CONFIGS = configs
    return out


def plan_calls(paths: dict[str, Path], state: np.ndarray, threads: int) -> dict[str, Call]:
    """``plan()`` of each export at ``threads`` threads, and today's and the default's at 2."""
    calls: dict[str, Call] = {}
    for name, path in paths.items():
        for t in sorted({threads, 2} if name in ("torchscript", "aoti") else {threads}):
            m = ExportedPolicy(path, threads=t)
            m.warmup(TEXT, 20)
            label = f"plan  {'aoti (C++ GEMM)' if name == 'aoti' else name}, {t} thr"
            calls[label] = lambda m=m: m.plan(state, TEXT)
    return calls


def graph_calls(paths: dict[str, Path], state: np.ndarray) -> dict[str, Call]:
    """The exported graphs alone, with the inputs ``plan`` would pass."""
    ts = ExportedPolicy(paths["torchscript"], threads=1)
    tokens, mask = ts.embed(TEXT)
    args = (torch.from_numpy(state)[None], tokens, mask, ts.noise(), ts._horizon_in, ts._w)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=FutureWarning)
        frozen = torch.jit.optimize_for_inference(  # type: ignore[no-untyped-call]
            torch.jit.freeze(ts._module.eval(), preserved_attrs=["forward_unguided"]),  # type: ignore[no-untyped-call]
            other_methods=["forward_unguided"],
        )
    from torch._inductor import aoti_load_package

    wrapped = aoti_load_package(str(paths["aoti"]))
    boxed = ExportedPolicy(paths["aoti"])._unguided_fn

    def no_grad() -> object:
        with torch.no_grad():
            return ts._unguided_fn(*args)

    def inference(fn: Callable[..., object]) -> Call:
        def call() -> object:
            with torch.inference_mode():
                return fn(*args)

        return call

    return {
        "graph torchscript, no_grad (today's plan)": no_grad,
        "graph torchscript, inference_mode": inference(ts._unguided_fn),
        "graph torchscript frozen + optimize_for_inference": inference(frozen.forward_unguided),
        "graph aoti, aoti_load_package wrapper": inference(wrapped),
        "graph aoti, loader.boxed_run (plan's)": inference(boxed),
    }


def part_calls() -> dict[str, Call]:
    """The network's 21 matrix-vector products alone (its weights, batch 1)."""
    net = load_policy(DEFAULT_MODEL).network
    lins = [m for m in net.modules() if isinstance(m, torch.nn.Linear)]
    ws = [(m.weight.detach(), m.bias.detach(), torch.randn(1, m.in_features)) for m in lins]
    wt = [(w.t().contiguous(), b, x) for w, b, x in ws]
    wn = [(w.numpy(), b.numpy(), x.numpy()[0]) for w, b, x in ws]

    def mkl() -> None:
        with torch.inference_mode():
            for w, b, x in ws:
                torch.nn.functional.linear(x, w, b)

    def transposed() -> None:
        with torch.inference_mode():
            for w, b, x in wt:
                torch.addmm(b, x, w)

    def numpy() -> None:
        for w, b, x in wn:
            w @ x + b

    n = len(ws)
    return {f"parts {n} linears, F.linear (MKL)": mkl,
            f"parts {n} linears, addmm on W^T (MKL)": transposed,
            f"parts {n} linears, numpy (OpenBLAS)": numpy}  # fmt: skip


def profile_torchscript(path: Path, state: np.ndarray, calls: int = 200) -> dict[str, Any]:
    """Where the time of today's call goes: ``torch.profiler`` over ``calls`` TorchScript
    graph calls (the profiler's own overhead inflates the absolute times, not the shares):
    per op, calls per policy call, self time per policy call (us) and share."""
    from torch.profiler import ProfilerActivity, profile

    ts = ExportedPolicy(path, threads=1)
    tokens, mask = ts.embed(TEXT)
    args = (torch.from_numpy(state)[None], tokens, mask, ts.noise(), ts._horizon_in, ts._w)
    with torch.inference_mode():
        for _ in range(50):
            ts._unguided_fn(*args)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(calls):
                ts._unguided_fn(*args)
    events = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events)
    ops = [{"op": e.key, "calls": e.count / calls, "self_us": e.self_cpu_time_total / calls,
            "share": e.self_cpu_time_total / total} for e in events]  # fmt: skip
    return {"ops": ops, "op_calls": sum(e.count for e in events) / calls,
            "self_us": total / calls}  # fmt: skip


def measure(calls: dict[str, Call], rounds: int, n: int, threads: int) -> dict[str, np.ndarray]:
    """Interleaved rounds: ``n`` timed calls of each entry per round (ms)."""
    times: dict[str, list[float]] = {k: [] for k in calls}
    for _ in range(rounds):
        for key, fn in calls.items():
            torch.set_num_threads(threads)  # plan() sets its own; graph and parts rows use this
            for _ in range(20):
                fn()
            for _ in range(n):
                t0 = time.perf_counter()
                fn()
                times[key].append((time.perf_counter() - t0) * 1e3)
    return {k: np.asarray(v) for k, v in times.items()}


def _states(today: ExportedPolicy, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n // 2`` states near the data (mean +- 0.3 std) and ``n - n // 2`` uniform in robot
    units (+-0.5 x a random scale up to 2; on dimensions whose data barely vary these lie
    hundreds of thousands of standard deviations out), float32."""
    stats = today.metadata["norm_stats"]
    mean, std = np.asarray(stats["state_mean"]), np.asarray(stats["state_std"])
    rng = np.random.default_rng(0)
    near = mean + 0.3 * std * rng.normal(size=(n - n // 2, mean.size))
    wide = rng.uniform(-0.5, 0.5, (n // 2, mean.size)) * rng.uniform(0.05, 2.0, (n // 2, 1))
    return near.astype(np.float32), wide.astype(np.float32)


def _float64_knots(states: np.ndarray, noise: torch.Tensor, today: ExportedPolicy) -> np.ndarray:
    """The same call evaluated in float64 (the eager network of the shipped checkpoint, its
    weights widened): the reference both formats' float32 round-off is measured against."""
    from elasticflow.deploy.export import build_deploy_policy

    deploy = build_deploy_policy(load_policy(DEFAULT_MODEL)).double()
    tokens, mask = today.embed(TEXT)
    out = []
    with torch.inference_mode():
        for i, s in enumerate(states):
            knots, _ = deploy.forward_unguided(
                torch.from_numpy(s)[None].double(), tokens.double(), mask,
                noise[i : i + 1].double(), torch.tensor([-1.0], dtype=torch.float64),
                torch.tensor(1.0, dtype=torch.float64),
            )  # fmt: skip
            out.append(knots[0].numpy())
    return np.stack(out)


def max_differences(paths: dict[str, Path], n: int) -> dict[str, dict[str, float]]:
    """Per export, over ``n`` states (:func:`_states`), same noise: on the states near the
    data, the largest |knots - today's knots| and how many states differ by more than 1e-5;
    on all states, the largest error against the float64 evaluation (``vs_float64``, where
    today's format is as far off as any, from the same round-off)."""
    today = ExportedPolicy(paths["torchscript"])
    near, wide = _states(today, n)
    states = np.concatenate([near, wide])
    noise = torch.randn(
        n, today.num_knots, today.action_dim, generator=torch.Generator().manual_seed(1)
    )
    exact = _float64_knots(states, noise, today)
    ref = np.stack([today.plan(s, TEXT, noise[i : i + 1]).knots for i, s in enumerate(states)])
    out = {}
    for name, path in paths.items():
        m = ExportedPolicy(path)
        got = np.stack([m.plan(s, TEXT, noise[i : i + 1]).knots for i, s in enumerate(states)])
        err = np.abs(got - ref).reshape(n, -1).max(axis=1)[: len(near)]
        f64 = np.abs(got - exact).reshape(n, -1).max(axis=1)
        k = len(near)
        out[name] = {
            "near_max": float(err.max()),
            "near_states_over_1e-5": int((err > 1e-5).sum()),
            "near_states": k,
            "vs_float64_near_max": float(f64[:k].max()),
            "vs_float64_wide_max": float(f64[k:].max()),
            "wide_states_over_1e-5_vs_float64": int((f64[k:] > 1e-5).sum()),
        }
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="default", help="checkpoint to export (default: shipped)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--calls", type=int, default=250, help="calls per row per round")
    p.add_argument("--quick", action="store_true", help="2 rounds x 100 calls, no pt2/MKL aoti")
    p.add_argument("--states", type=int, default=300, help="states of the equality check")
    p.add_argument("--profile", action="store_true", help="also profile today's call op by op")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    if args.quick:
        args.rounds, args.calls = 2, 100
    torch.set_num_threads(args.threads)
    src = DEFAULT_MODEL if args.model == "default" else Path(args.model)
    tmp = Path(tempfile.mkdtemp(prefix="ef-call-"))
    t0 = time.perf_counter()
    paths = export_all(src, tmp, args.quick)
    export_s = time.perf_counter() - t0
    state = np.linspace(-0.2, 0.2, ExportedPolicy(paths["torchscript"]).state_dim, dtype=np.float32)
    calls = {**plan_calls(paths, state, args.threads), **graph_calls(paths, state), **part_calls()}
    times = measure(calls, args.rounds, args.calls, args.threads)
    today = float(np.percentile(times[f"plan  torchscript, {args.threads} thr"], 50))
    rows: list[dict[str, Any]] = []
    print(f"{'call (batch 1, w = 1)':52s} {'p50 ms':>8s} {'p99 ms':>8s} {'today/this':>11s}")
    for key, ms in times.items():
        p50, p99 = float(np.percentile(ms, 50)), float(np.percentile(ms, 99))
        rows.append({"call": key, "p50_ms": p50, "p99_ms": p99, "calls": int(ms.size),
                     "today_over_this": today / p50})  # fmt: skip
        print(f"{key:52s} {p50:8.3f} {p99:8.3f} {today / p50:10.2f}x")
    diffs = max_differences(paths, args.states)
    near = args.states - args.states // 2
    print(f"equality over {args.states} states, same noise ({near} near the data: max |knots -"
          " today's| (states > 1e-5); all: max error vs float64)")  # fmt: skip
    for k, v in diffs.items():
        print(f"  {k:12s} near {v['near_max']:.1e} ({v['near_states_over_1e-5']})"
              f"  vs float64: near {v['vs_float64_near_max']:.1e},"
              f" wide {v['vs_float64_wide_max']:.1e} ({v['wide_states_over_1e-5_vs_float64']}"
              " states > 1e-5)")  # fmt: skip
    prof = profile_torchscript(paths["torchscript"], state) if args.profile else None
    if prof is not None:
        print(f"today's call op by op (torch.profiler, {prof['op_calls']:.0f} op calls per"
              f" policy call, {prof['self_us']:.0f} us under the profiler):")  # fmt: skip
        for op in prof["ops"][:8]:
            print(f"  {op['op']:32s} {op['calls']:5.1f} calls {op['self_us']:7.1f} us"
                  f" {100 * op['share']:5.1f} %")  # fmt: skip
    info = {"threads": args.threads, "torch": torch.__version__, "export_s": round(export_s, 1),
            "machine": platform.processor() or platform.machine(), "rounds": args.rounds,
            "calls_per_round": args.calls, "quick": args.quick}  # fmt: skip
    print(info)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        out = {"rows": rows, "max_diff": diffs, "profile": prof, "info": info}
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
