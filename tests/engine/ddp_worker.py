"""Run by ``torch.distributed.run`` in ``test_app_ddp.py``: train the tiny configuration, save each rank's weights.

Usage: ``python -m torch.distributed.run --nproc-per-node 2 ddp_worker.py CONFIG OUT``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from fuseseg.config import load_config
from fuseseg.engine import distributed
from fuseseg.engine.trainer import Trainer, _unwrap


def main(config: str, out: str) -> None:
    cfg = load_config(config)
    world = distributed.init("cpu")
    try:
        trainer = Trainer(cfg, world)
        trainer.fit()
        state = _unwrap(trainer.model).state_dict()
        torch.save({"rank": world.rank, "world_size": world.world_size, "step": trainer.step, "model": state},
                   Path(out) / f"rank{world.rank}.pt")  # fmt: skip
    finally:
        distributed.shutdown()


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
