"""Toy 2-D benchmark of the training objectives: MeanFlow vs flow matching vs diffusion.

Run from the repository root::

    .venv/bin/python benches/toy_2d.py [--quick] --json OUT [--plot OUT.png]

The three objectives of :mod:`elasticflow.modeling.objectives` (``meanflow``, ``cfm``,
``diffusion``) train the same small network (:class:`ToyNet`: ``concat(z, Emb(r, t))`` ->
SiLU MLP -> ``D``, with the library's
:class:`~elasticflow.modeling.time_embedding.FlowTimeEmbedding`) with the same optimiser, steps,
batch size, learning-rate schedule, EMA and seed on a multimodal 2-D distribution (default: 8
Gaussians on a circle of radius 0.75, std 0.06, inside [-1, 1]). Points are chunks
``[B, K=1, D=2]`` so the library's ``Objective.loss`` / ``Objective.sample`` are used as is; the
network ignores the horizon and the (dummy) context.

Each trained model (EMA weights) draws as many samples as the held-out set from the same fixed
noise, with 1 and 10 function evaluations (NFE): MeanFlow one step ``x = z - u(z, 0, 1)`` and a
10-step grid, flow matching Euler, diffusion DDIM. The score is the sliced Wasserstein distance
(SWD, see :func:`sliced_wasserstein`) to held-out samples; the SWD between two independent
held-out sets of the same size is reported as the noise floor (``reference_swd``).

JSON: ``{"<objective>": {"<nfe>": {"swd": float}}, ...}`` plus the top-level keys ``swd_kind``,
``reference_swd``, ``config`` and ``timing_s``.

Settings (shared by all objectives unless named): AdamW lr 1e-3 (100 warmup steps, cosine decay
to 5%), batch 256, gradient clipping 1.0, EMA 0.999, 6000 steps with ``--quick`` (about 2 min on
2 cores) and 25000 otherwise. Flow times: meanflow ``(r, t)`` and cfm ``t`` are drawn from
logit-normal(mean -0.8, std 2.0) instead of the library default (-0.4, 1.0): the default almost
never draws ``t`` near 1 with ``r`` near 0, so MeanFlow's one-step map ``u(z, 0, 1)`` is an
extrapolation there and came out unstable across learning rates (SWD 0.11 to 0.56 at 3000
steps), while the wider draw was at least as good as the default for cfm in the runs tried.
``r_neq_t_fraction`` 0.5 and ``adaptive_p`` 1 are the ObjectiveConfig defaults (``r_neq_t_fraction``
0.25 and 0.75 were not better). ``--adaptive-p 0.5`` is better here: with ``p = 1`` the weight
``1 / (err + eps)`` makes the regression robust rather than mean-seeking, the samples shrink
towards the mode centres, and the full (25000-step) run got worse than the quick one (1-NFE SWD
0.051 after 6000 steps, 0.106 after 25000), while ``p = 0.5`` gave 0.036 and about 0.018 (the
latter from a meanflow-only run with another evaluation draw). Diffusion uses its own discrete
cosine schedule (100 steps).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from elasticflow.config import ObjectiveConfig
from elasticflow.modeling.base import Context
from elasticflow.modeling.objectives import Objective
from elasticflow.modeling.time_embedding import FlowTimeEmbedding

OBJECTIVES = ("meanflow", "cfm", "diffusion")
NFES = (1, 10)
DATASETS = ("8gaussians", "checkerboard", "moons")


# ---------------------------------------------------------------------------------------------
# Data
# ---------------------------------------------------------------------------------------------
def sample_data(name: str, n: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` points ``[n, 2]`` of a multimodal 2-D distribution scaled to about [-1, 1]."""
    if name == "8gaussians":
        k = torch.randint(0, 8, (n,), generator=generator)
        ang = k.float() * (2 * math.pi / 8)
        centres = 0.75 * torch.stack([torch.cos(ang), torch.sin(ang)], dim=-1)
        return centres + 0.06 * torch.randn(n, 2, generator=generator)
    if name == "checkerboard":
        # 4 x 4 board on [-0.9, 0.9]^2, the 8 cells with an even index sum.
        cell = 0.45
        i = torch.randint(0, 4, (n,), generator=generator)
        j = 2 * torch.randint(0, 2, (n,), generator=generator) + (i % 2)
        u = torch.rand(n, 2, generator=generator)
        return torch.stack([i + u[:, 0], j + u[:, 1]], dim=-1) * cell - 0.9
    if name == "moons":
        upper = torch.rand(n, generator=generator) < 0.5
        a = torch.rand(n, generator=generator) * math.pi
        x = torch.where(upper, torch.cos(a), 1 - torch.cos(a))
        y = torch.where(upper, torch.sin(a), 0.5 - torch.sin(a))
        pts = torch.stack([x, y], dim=-1) + 0.06 * torch.randn(n, 2, generator=generator)
        return (pts - torch.tensor([0.5, 0.25])) * 0.6
    raise ValueError(f"dataset: one of {DATASETS}, got {name!r}")


def dummy_context(batch: int) -> Context:
    """A one-token all-zero context (the toy network ignores it)."""
    return Context(
        tokens=torch.zeros(batch, 1, 1),
        mask=torch.ones(batch, 1, dtype=torch.bool),
        pooled=torch.zeros(batch, 1),
    )


# ---------------------------------------------------------------------------------------------
# Network
# ---------------------------------------------------------------------------------------------
class ToyNet(nn.Module):
    """``model(z [B, K, D], r [B], t [B], horizon_s [B], ctx) -> [B, K, D]``: an MLP on
    ``concat(z flattened, Emb(r, t))``; the same architecture serves every objective.

    The first layer is a linear map of the concatenation, stored as two blocks (``in_z`` for
    ``z``, ``in_t`` for the embedding) so that each block gets PyTorch's default init for its own
    fan-in: with one ``Linear(2 + emb_dim)`` the two ``z`` columns start ``sqrt(1 + emb_dim / 2)``
    times smaller and every objective learns the spatial structure far more slowly.
    """

    def __init__(
        self,
        k: int = 1,
        d: int = 2,
        width: int = 256,
        depth: int = 4,
        emb_dim: int = 64,
        num_freqs: int = 32,
        sigma: float = 2.0,
    ) -> None:
        super().__init__()
        self.k, self.d = k, d
        self.emb = FlowTimeEmbedding(emb_dim, num_freqs=num_freqs, sigma=sigma)
        self.in_z = nn.Linear(k * d, width)
        self.in_t = nn.Linear(emb_dim, width, bias=False)
        layers: list[nn.Module] = [nn.SiLU()]
        for _ in range(depth - 1):
            layers += [nn.Linear(width, width), nn.SiLU()]
        layers.append(nn.Linear(width, k * d))
        self.mlp = nn.Sequential(*layers)

    def forward(
        self,
        z: torch.Tensor,
        r: torch.Tensor,
        t: torch.Tensor,
        horizon_s: torch.Tensor,
        ctx: Context,
    ) -> torch.Tensor:
        del horizon_s, ctx  # unconditional toy
        h = self.in_z(z.flatten(1)) + self.in_t(self.emb(r, t))
        out: torch.Tensor = self.mlp(h)
        return out.view(-1, self.k, self.d)


# ---------------------------------------------------------------------------------------------
# Metric
# ---------------------------------------------------------------------------------------------
def sliced_wasserstein(
    a: torch.Tensor, b: torch.Tensor, n_dirs: int = 256, seed: int = 1234
) -> float:
    """Sliced Wasserstein-1 distance between equal-size point sets ``a``, ``b`` ``[N, 2]``.

    The mean over ``n_dirs`` random unit directions (fixed by ``seed``, the same for every
    call) of the exact 1-D Wasserstein-1 distance of the projections: the mean absolute
    difference of the sorted projected samples.
    """
    if a.shape != b.shape:
        raise ValueError(f"sliced_wasserstein: equal shapes needed, got {a.shape} and {b.shape}")
    g = torch.Generator().manual_seed(seed)
    dirs = torch.randn(a.shape[1], n_dirs, generator=g, dtype=torch.float64)
    dirs = dirs / dirs.norm(dim=0, keepdim=True)
    pa = torch.sort(a.double() @ dirs, dim=0).values
    pb = torch.sort(b.double() @ dirs, dim=0).values
    return float((pa - pb).abs().mean())


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------
@dataclass
class BenchConfig:
    dataset: str = "8gaussians"
    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    warmup_steps: int = 100
    min_lr_frac: float = 0.05  # cosine decay down to lr * min_lr_frac
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    width: int = 256
    depth: int = 4
    emb_dim: int = 64
    n_eval: int = 5000
    n_dirs: int = 256
    seed: int = 0
    threads: int = 2
    # Flow-time sampling (meanflow r, t; cfm t); other ObjectiveConfig fields: defaults.
    r_neq_t_fraction: float = 0.5
    adaptive_p: float = 1.0
    logit_normal_mean: float = -0.8  # also the t distribution of cfm
    logit_normal_std: float = 2.0


def lr_at(step: int, cfg: BenchConfig) -> float:
    """Linear warmup then cosine decay to ``lr * min_lr_frac``."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    frac = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    cos = 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))
    return cfg.lr * (cfg.min_lr_frac + (1 - cfg.min_lr_frac) * cos)


def make_objective(kind: str, cfg: BenchConfig) -> Objective:
    return Objective(
        ObjectiveConfig(
            kind=kind,  # type: ignore[arg-type]
            guidance_scale=1.0,
            p_drop=0.0,
            r_neq_t_fraction=cfg.r_neq_t_fraction,
            adaptive_p=cfg.adaptive_p,
            logit_normal_mean=cfg.logit_normal_mean,
            logit_normal_std=cfg.logit_normal_std,
        )
    )


def train(kind: str, cfg: BenchConfig) -> tuple[nn.Module, dict[str, float]]:
    """Trains one objective; returns the EMA model and timing / final-loss info."""
    torch.manual_seed(cfg.seed)
    model = ToyNet(width=cfg.width, depth=cfg.depth, emb_dim=cfg.emb_dim)
    ema = ToyNet(width=cfg.width, depth=cfg.depth, emb_dim=cfg.emb_dim)
    ema.load_state_dict(model.state_dict())
    ema.requires_grad_(False)
    obj = make_objective(kind, cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    g_data = torch.Generator().manual_seed(cfg.seed + 1)
    g_loss = torch.Generator().manual_seed(cfg.seed + 2)
    b = cfg.batch_size
    ctx = dummy_context(b)
    horizon = torch.ones(b)
    ema_params: list[torch.Tensor] = list(ema.parameters())
    params: list[torch.Tensor] = list(model.parameters())
    t0 = time.perf_counter()
    mse_tail: list[float] = []
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = lr_at(step, cfg)
        x = sample_data(cfg.dataset, b, g_data)[:, None, :]
        loss, metrics = obj.loss(model, x, horizon, ctx, generator=g_loss)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        decay = min(cfg.ema_decay, (1 + step) / (10 + step))
        with torch.no_grad():
            torch._foreach_lerp_(ema_params, [p.detach() for p in params], 1 - decay)
        if step >= cfg.steps - 100:
            mse_tail.append(metrics["mse"])
    train_s = time.perf_counter() - t0
    ema.eval()
    return ema, {"train_s": train_s, "final_mse": sum(mse_tail) / max(1, len(mse_tail))}


@torch.no_grad()
def generate(
    kind: str, model: nn.Module, noise: torch.Tensor, nfe: int, cfg: BenchConfig
) -> torch.Tensor:
    obj = make_objective(kind, cfg)
    n = noise.shape[0]
    out = obj.sample(
        model,
        torch.ones(n),
        dummy_context(n),
        null_ctx=None,
        nfe=nfe,
        guidance_scale=1.0,
        noise=noise,
    )
    return out[:, 0, :]


# ---------------------------------------------------------------------------------------------
# Plot
# ---------------------------------------------------------------------------------------------
def check_matplotlib() -> None:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        sys.exit(
            "toy_2d.py: --plot needs matplotlib, which is not installed; "
            "run `.venv/bin/pip install matplotlib` (or `pip install matplotlib`), "
            "or leave out --plot"
        )


def plot(
    path: Path,
    held_out: torch.Tensor,
    samples: dict[str, dict[int, torch.Tensor]],
    swd: dict[str, dict[int, float]],
    reference: float,
    title: str,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncols = len(NFES) + 1
    fig = plt.figure(figsize=(4 * ncols, 3.6 * len(OBJECTIVES)))
    grid = fig.add_gridspec(len(OBJECTIVES), ncols)
    lim = 1.4
    style: dict[str, Any] = {"s": 1.5, "alpha": 0.35, "linewidths": 0}
    for i, kind in enumerate(OBJECTIVES):
        for j, nfe in enumerate(NFES):
            ax = fig.add_subplot(grid[i, j])
            pts = samples[kind][nfe].numpy()
            ax.scatter(pts[:, 0], pts[:, 1], color=f"C{i}", **style)
            ax.set_title(f"{kind}, {nfe} NFE (SWD {swd[kind][nfe]:.4f})", fontsize=10)
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_aspect("equal")
    ax = fig.add_subplot(grid[0, ncols - 1])
    ho = held_out.numpy()
    ax.scatter(ho[:, 0], ho[:, 1], color="k", **style)
    ax.set_title("held-out data", fontsize=10)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")

    ax = fig.add_subplot(grid[1:, ncols - 1])
    width = 0.8 / len(NFES)
    xs = range(len(OBJECTIVES))
    for j, nfe in enumerate(NFES):
        vals = [swd[kind][nfe] for kind in OBJECTIVES]
        ax.bar([x + (j - (len(NFES) - 1) / 2) * width for x in xs], vals, width, label=f"{nfe} NFE")
    ax.axhline(reference, color="k", ls="--", lw=1, label="noise floor")
    ax.set_xticks(list(xs), list(OBJECTIVES))
    ax.set_ylabel("sliced W1 to held-out")
    ax.legend(fontsize=9)
    ax.set_title("SWD (lower is better)", fontsize=10)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
# Main
# ---------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--quick", action="store_true", help="short run (under 3 min on 2 cores)")
    ap.add_argument("--json", type=Path, required=True, help="write the results here")
    ap.add_argument("--plot", type=Path, default=None, help="write a figure here (matplotlib)")
    ap.add_argument("--dataset", choices=DATASETS, default="8gaussians")
    ap.add_argument("--steps", type=int, default=None, help="override the training steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument(
        "--r-neq-t-fraction", type=float, default=0.5, help="MeanFlow fraction with r != t"
    )
    ap.add_argument(
        "--adaptive-p", type=float, default=1.0, help="MeanFlow adaptive loss weight power"
    )
    ap.add_argument("--logit-normal-mean", type=float, default=-0.8, help="flow-time draw mean")
    ap.add_argument("--logit-normal-std", type=float, default=2.0, help="flow-time draw std")
    args = ap.parse_args(argv)
    if args.plot is not None:
        check_matplotlib()

    cfg = BenchConfig(
        dataset=args.dataset,
        seed=args.seed,
        threads=args.threads,
        r_neq_t_fraction=args.r_neq_t_fraction,
        adaptive_p=args.adaptive_p,
        logit_normal_mean=args.logit_normal_mean,
        logit_normal_std=args.logit_normal_std,
    )
    cfg.steps = 6000 if args.quick else 25000
    if args.steps is not None:
        cfg.steps = args.steps
    torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()

    g_eval = torch.Generator().manual_seed(10_000 + cfg.seed)
    held_out = sample_data(cfg.dataset, cfg.n_eval, g_eval)
    held_out_2 = sample_data(cfg.dataset, cfg.n_eval, g_eval)
    reference = sliced_wasserstein(held_out, held_out_2, cfg.n_dirs)
    noise = torch.randn(cfg.n_eval, 1, 2, generator=g_eval)  # the same z_1 for every objective

    print(
        f"toy_2d: dataset={cfg.dataset} steps={cfg.steps} batch={cfg.batch_size} lr={cfg.lr} "
        f"net={cfg.depth}x{cfg.width} threads={cfg.threads} "
        f"r_neq_t_fraction={cfg.r_neq_t_fraction} adaptive_p={cfg.adaptive_p} "
        f"logit_normal=({cfg.logit_normal_mean}, {cfg.logit_normal_std})",
        flush=True,
    )
    results: dict[str, Any] = {}
    swd: dict[str, dict[int, float]] = {}
    samples: dict[str, dict[int, torch.Tensor]] = {}
    timing: dict[str, dict[str, float]] = {}
    for kind in OBJECTIVES:
        model, info = train(kind, cfg)
        swd[kind], samples[kind] = {}, {}
        for nfe in NFES:
            t0 = time.perf_counter()
            pts = generate(kind, model, noise, nfe, cfg)
            info[f"sample_s_nfe{nfe}"] = time.perf_counter() - t0
            samples[kind][nfe] = pts
            swd[kind][nfe] = sliced_wasserstein(pts, held_out, cfg.n_dirs)
        timing[kind] = info
        results[kind] = {str(nfe): {"swd": swd[kind][nfe]} for nfe in NFES}
        print(
            f"  {kind:<10} train {info['train_s']:6.1f} s  final mse {info['final_mse']:.4f}  "
            + "  ".join(f"SWD@{nfe} {swd[kind][nfe]:.4f}" for nfe in NFES),
            flush=True,
        )
    total_s = time.perf_counter() - t_start

    header = f"{'objective':<10} " + " ".join(f"{f'{nfe} NFE':>9}" for nfe in NFES) + "  train s"
    print()
    print("Sliced Wasserstein-1 to held-out samples (lower is better)")
    print(header)
    print("-" * len(header))
    for kind in OBJECTIVES:
        cells = " ".join(f"{swd[kind][nfe]:9.4f}" for nfe in NFES)
        print(f"{kind:<10} {cells}  {timing[kind]['train_s']:7.1f}")
    print(f"{'noise floor (held-out vs held-out)':<36} {reference:.4f}")
    print(f"total {total_s:.1f} s")

    results["swd_kind"] = (
        f"sliced Wasserstein-1, mean over {cfg.n_dirs} random unit directions of the exact 1-D W1 "
        f"between {cfg.n_eval} generated and {cfg.n_eval} held-out samples"
    )
    results["reference_swd"] = reference
    results["config"] = {**asdict(cfg), "quick": bool(args.quick)}
    results["timing_s"] = {"total": total_s, **timing}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.json}")
    if args.plot is not None:
        title = (
            f"toy_2d ({cfg.dataset}, {cfg.steps} steps, same {cfg.depth}x{cfg.width} MLP; "
            f"noise floor SWD {reference:.4f})"
        )
        plot(args.plot, held_out, samples, swd, reference, title)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
