"""TensorBoard event files of a run (RUN_DIR/tensorboard/), with every scalar of metrics.jsonl at its step.

On when the optional extra is installed (`pip install -e ".[tensorboard]"`: `torch.utils.tensorboard` needs the
`tensorboard` package) and `train.tensorboard` is true (default); `train.tensorboard=false` turns it off. A resumed
run purges the events after the step it continues from, as metrics.jsonl is cut back (rank 0 only).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Iterable

SKIP = ("step", "epoch", "phase")


def tensorboard_available() -> bool:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


class TensorBoardLog:
    def __init__(self, run_dir: Path, *, enabled: bool, purge_step: int | None = None) -> None:
        self.writer = None
        if enabled and tensorboard_available():
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(log_dir=str(Path(run_dir) / "tensorboard"), purge_step=purge_step)

    @property
    def active(self) -> bool:
        return self.writer is not None

    def log(self, records: Iterable[dict[str, Any]]) -> None:
        if self.writer is None:
            return
        for rec in records:
            step = int(rec["step"])
            for key, value in rec.items():
                if key in SKIP or not isinstance(value, (int, float)) or isinstance(value, bool):
                    continue
                if math.isfinite(float(value)):
                    self.writer.add_scalar(key if "/" in key else f"train/{key}", float(value), step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
