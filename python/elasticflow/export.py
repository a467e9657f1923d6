"""``elasticflow export``: package a trained policy for deployment.

``--format checkpoint`` (for now the only format) writes a slim checkpoint: the EMA weights (or the
raw ones), the config, the normalisation statistics, the control rate, the language encoder's name,
the training instructions, step, time and commit; no optimiser state. It loads with
:class:`elasticflow.inference.ChunkPolicy` (and ``elasticflow eval --model PATH``), and is how the
default policy in ``models/`` is made.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from elasticflow.train import load_checkpoint, save_checkpoint

__all__ = ["main", "slim_checkpoint"]

_DROP = ("optimizer", "rng")


def slim_checkpoint(
    src: str | Path, dst: str | Path, weights: str = "ema", cfg_scale: float | None = None
) -> Path:
    """Writes the slim checkpoint of ``src`` to ``dst`` (atomically); returns ``dst``.

    ``cfg_scale``: the guidance scale the exported model uses by default (None: keep the
    training config's ``objective.cfg_scale``).
    """
    ck = load_checkpoint(src)
    if weights not in ("ema", "raw"):
        raise ValueError(f"weights: must be 'ema' or 'raw', got {weights!r}")
    if cfg_scale is not None:
        if not cfg_scale > 0:
            raise ValueError(f"cfg_scale: must be > 0, got {cfg_scale}")
        ck["config"]["objective"]["cfg_scale"] = float(cfg_scale)
    chosen = ck["ema"] if weights == "ema" else ck["model"]
    out: dict[str, Any] = {k: v for k, v in ck.items() if k not in _DROP}
    out["model"] = chosen
    out["ema"] = chosen  # the same tensors: stored once
    out["weights"] = weights
    out["source"] = str(src)
    p = Path(dst)
    p.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(p, out)
    return p


def main(argv: list[str] | None = None) -> int:
    """``elasticflow export CHECKPOINT --out FILE [--weights ema|raw]``."""
    ap = argparse.ArgumentParser(prog="elasticflow export", description=__doc__)
    ap.add_argument("checkpoint", help="training checkpoint (runs/NAME/last.pt)")
    ap.add_argument("--out", required=True, help="output file (e.g. models/NAME.pt)")
    ap.add_argument("--format", default="checkpoint", choices=["checkpoint"])
    ap.add_argument("--weights", default="ema", choices=["ema", "raw"])
    ap.add_argument("--cfg-scale", type=float, default=None, help="default guidance scale")
    args = ap.parse_args(argv)
    try:
        p = slim_checkpoint(args.checkpoint, args.out, args.weights, args.cfg_scale)
    except (ValueError, FileNotFoundError) as e:
        print(f"elasticflow export: {e}", file=sys.stderr)
        return 2
    mb = p.stat().st_size / 1e6
    print(f"wrote {p} ({mb:.1f} MB, {args.weights} weights)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
