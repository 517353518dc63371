"""Checkpoints: written atomically, loaded with `torch.load(weights_only=True)`, validated with one-line errors.

A checkpoint is one `torch.save` file of plain containers and tensors (nothing that needs unpickling of
arbitrary classes):
    format "polarbevdet-checkpoint", schema, preset, model_config (JSON text), train_config (JSON text),
    step (optimiser steps done), epoch, micro_batches (data position), elapsed_s,
    model (state dict), ema (state dict or None), optimizer, scaler (or None), memory (temporal, or None),
    rng {torch, cuda, numpy, python}; a training run's payload is built by `engine.train_state`.
Files are `run_dir/checkpoints/step_<000123>.pt`; `.tmp` files of an interrupted write are ignored.
`resolve_checkpoint(path)` accepts a checkpoint file or a run directory (its newest valid checkpoint).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from polarbevdet.errors import UserError
from polarbevdet.utils.atomic import atomic_path

CHECKPOINT_FORMAT = "polarbevdet-checkpoint"
CHECKPOINT_SCHEMA = 1
_NAME = re.compile(r"^step_(\d+)\.pt$")
REQUIRED = ("format", "schema", "preset", "model_config", "step", "model")


@dataclass
class Checkpoint:
    path: Path
    payload: dict[str, Any]
    skipped: list[str] = field(default_factory=list)  # newer files of its folder that did not load, and why

    def has_ema(self) -> bool:
        return self.payload.get("ema") is not None

    def source(self, *, ema: bool = True) -> dict[str, Any]:
        """What a report records of the weights it scored: file, preset, step, EMA or raw."""
        return {"path": str(self.path), "preset": self.preset, "step": self.step,
                "weights": "ema" if ema and self.has_ema() else "raw"}

    def skipped_note(self) -> str | None:
        """One line saying which newer checkpoints were skipped and which one is used instead (None: none)."""
        if not self.skipped:
            return None
        return f"skipped {'; '.join(self.skipped)}: using {self.path.name} (step {self.step}) instead"

    @property
    def step(self) -> int:
        return int(self.payload["step"])

    @property
    def preset(self) -> str:
        return str(self.payload["preset"])

    def model_config(self):
        from polarbevdet.model.config import config_from_json

        try:
            return config_from_json(self.payload["model_config"])
        except UserError as exc:
            raise UserError(f"{self.path}: its model config does not load in this polarbevdet ({exc})") from None

    def weights(self, *, ema: bool = True) -> dict[str, torch.Tensor]:
        """The model weights to evaluate: the EMA average when present and `ema`, else the raw weights."""
        if ema and self.payload.get("ema") is not None:
            return self.payload["ema"]
        return self.payload["model"]


def checkpoint_name(step: int) -> str:
    return f"step_{int(step):07d}.pt"


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write atomically (temporary file, fsync, rename): a kill at any moment leaves the old file set intact."""
    path = Path(path)
    payload = {"format": CHECKPOINT_FORMAT, "schema": CHECKPOINT_SCHEMA, **payload}
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
    return path


def load_checkpoint(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> Checkpoint:
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder; expected a checkpoint file (or pass the run directory to "
                        "resolve_checkpoint)")
    if not path.is_file():
        raise UserError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure to read is a bad file
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"{path}: not a readable polarbevdet checkpoint ({type(exc).__name__}: {first[:160]})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{path}: not a polarbevdet checkpoint (no '{CHECKPOINT_FORMAT}' format key)")
    missing = [k for k in REQUIRED if k not in payload]
    if missing:
        raise UserError(f"{path}: checkpoint is missing {', '.join(missing)}")
    schema = payload.get("schema")
    if not isinstance(schema, int) or schema > CHECKPOINT_SCHEMA:
        raise UserError(f"{path}: checkpoint schema {schema!r} is newer than this polarbevdet's "
                        f"({CHECKPOINT_SCHEMA}); upgrade polarbevdet")
    return Checkpoint(path=path, payload=payload)


def list_checkpoints(folder: str | os.PathLike) -> list[tuple[int, Path]]:
    """(step, path) of the checkpoint files in `folder`, oldest first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = _NAME.match(p.name)
        if m and p.is_file():
            found.append((int(m.group(1)), p))
    return sorted(found)


def newest_valid_checkpoint(folder: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> Checkpoint | None:
    """The newest checkpoint in `folder` that loads; newer torn or corrupt ones are listed in its `skipped` (the
    caller says so in one line: `Checkpoint.skipped_note`)."""
    skipped: list[str] = []
    for _, path in reversed(list_checkpoints(folder)):
        try:
            ckpt = load_checkpoint(path, map_location=map_location)
        except UserError as exc:
            reason = str(exc)
            prefix = f"{path}: "
            skipped.append(f"{path.name} ({reason[len(prefix):] if reason.startswith(prefix) else reason})")
            continue
        ckpt.skipped = skipped
        return ckpt
    return None


def resolve_checkpoint(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> Checkpoint:
    """A checkpoint file, or a run directory meaning its newest valid checkpoint."""
    path = Path(path)
    if path.is_dir():
        folder = path / "checkpoints" if (path / "checkpoints").is_dir() else path
        ckpt = newest_valid_checkpoint(folder, map_location=map_location)
        if ckpt is None:
            found = len(list_checkpoints(folder))
            raise UserError(f"{path}: no valid checkpoint (step_*.pt) in {folder}"
                            + (f" ({found} file(s) there, none loads)" if found else ""))
        return ckpt
    return load_checkpoint(path, map_location=map_location)


def prune_checkpoints(folder: str | os.PathLike, *, keep: int) -> None:
    """Delete all but the newest `keep` checkpoints."""
    files = list_checkpoints(folder)
    for _, path in files[:-keep] if keep > 0 else files:
        path.unlink(missing_ok=True)


# ----------------------------------------------------------------------------------------- RNG states
def capture_rng() -> dict[str, Any]:
    """Every RNG a training step could touch, as tensors and plain values (weights_only-loadable)."""
    import random

    import numpy as np

    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype("int64")), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached": float(cached)},
        "python": random.getstate(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }
    return state


def restore_rng(state: dict[str, Any]) -> None:
    import random

    import numpy as np

    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype("uint32"), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
