"""Run by tests/training/test_train.py under ``torchrun --nproc_per_node 2`` (gloo, CPU).

Each rank trains the tiny MeanFlow policy with :func:`elasticflow.training.train.train` (JVP
path, its own shard of the data) and writes its final parameter vector to ``OUT/rank<r>.pt``.
Usage: ddp_worker.py DATA.hdf5 OUT SYNC(0|1)
"""

import os
import sys
from pathlib import Path

import torch

from elasticflow.config import load_config
from elasticflow.training.train import train


def main() -> None:
    data, out, sync = sys.argv[1], Path(sys.argv[2]), sys.argv[3] == "1"
    rank = int(os.environ["RANK"])
    out.mkdir(parents=True, exist_ok=True)
    cfg = load_config(
        "tiny",
        [
            "model.action_dim=3",
            "model.state_dim=5",
            f"train.data=[{data}]",
            f"train.out_dir={out / 'run'}",
            "train.steps=6",
            "train.log_every=3",
            "train.ckpt_every=6",
        ],
    )
    result = train(cfg, progress=False, sync=sync)
    flat = torch.cat([p.detach().flatten() for p in result.model.parameters()])
    torch.save(flat, out / f"rank{rank}.pt")
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


if __name__ == "__main__":
    main()
