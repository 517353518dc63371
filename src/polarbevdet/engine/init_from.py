"""`polarbev train --init-from C`: a new run that starts from another checkpoint's weights (fine-tuning).

The weights are the checkpoint's EMA average when it has one (what `eval --checkpoint` scores), else its raw
weights; the optimiser, the EMA (a copy of the loaded weights), the lr schedule, the data position and the RNG
states start fresh, as in any new run. The models must match key for key and shape for shape (a one-line error
names the first mismatches). config.json records the source under "init_from".
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from torch import nn


def init_weights_from(model: nn.Module, path: str | os.PathLike) -> dict[str, Any]:
    """Load the weights of checkpoint `path` (a file or a run directory) into `model`; the record for config.json."""
    from polarbevdet.checkpoint import resolve_checkpoint
    from polarbevdet.model.weights import load_weights

    ckpt = resolve_checkpoint(path, map_location="cpu")
    use_ema = ckpt.payload.get("ema") is not None
    load_weights(model, ckpt.weights(ema=use_ema), source=f"--init-from {ckpt.path}")
    return {"path": str(Path(ckpt.path).resolve()), "preset": ckpt.preset, "step": ckpt.step,
            "weights": "ema" if use_ema else "raw"}
