"""`polarbev convert-official`: the authors' checkpoint file <-> a polarbev checkpoint file.

    their .pth ─► utils.safe_pickle.load_torch_file (weights_only, else the restricted unpickler: nothing runs)
      ─► model.official_checkpoint: unnest (meta / state_dict / module.), select_weights (ema_* buffers),
         from_official (renaming with shapes, the bias fold, the fixed tensors checked) against the preset's model
      ─► load_weights into that model (strict) ─► checkpoint.save_checkpoint (atomic): a polarbev checkpoint whose
         config is the preset's and whose weights are the authors' (`eval --checkpoint`, `revolve-test`,
         `distance-breakdown`, `visualize --checkpoint`, `export`, `train --init-from` read it)

`--to-official` is the reverse: a polarbev checkpoint (its EMA weights when it has them) -> `{meta, state_dict}` in
the authors' layout (`model.official_checkpoint.to_official`), a torch file of tensors and plain data.

The converted checkpoint's payload: preset, model_config (the preset with the overrides, `image_encoder.pretrained`
none: the weights are the file's), step (the file's `meta.iter` when it has one, else 0), epoch, model (the
converted weights), ema None, optimizer and rng absent, and `converted_from` {path, notes} (plain data).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import torch

from polarbevdet.errors import UserError

DEFAULT_PRESET = "paper-r50-polar-official"


@dataclass
class ConversionReport:
    out: Path
    preset: str
    keys: int  # our keys written
    folded: list[str] = field(default_factory=list)
    checked: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    restricted: bool = False  # the file needed the restricted unpickler
    inert: list[str] = field(default_factory=list)  # globals of the file kept as inert data
    step: int = 0


def check_output_file(out: str | os.PathLike, *, inputs: Sequence[str | os.PathLike]) -> Path:
    """`--out FILE` before anything slow: a file path (not a folder, not under a file, not an input), its folder
    writable; a one-line UserError naming it otherwise."""
    if not str(out).strip():
        raise UserError("--out: expected a file path, got an empty string")
    path = Path(os.path.expanduser(str(out)))
    if path.is_dir():
        raise UserError(f"--out {out}: is a folder; expected the checkpoint file to write")
    parent = next((p for p in [path.parent, *path.parent.parents] if p.exists()), Path("."))
    if not parent.is_dir():
        raise UserError(f"--out {out}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK):
        raise UserError(f"--out {out}: cannot write in {parent} (permission denied)")
    for given in inputs:
        if Path(given).exists() and path.exists() and path.resolve() == Path(given).resolve():
            raise UserError(f"--out {out}: is the input checkpoint; write the conversion to another file")
    return path


def _config(preset: str, overrides: Sequence[str]):
    from polarbevdet.model.config import apply_overrides
    from polarbevdet.model.presets import get_preset

    cfg = apply_overrides(get_preset(preset), list(overrides))
    return dataclasses.replace(cfg, image_encoder=dataclasses.replace(cfg.image_encoder, pretrained=None))


def _meta_step(obj: Any) -> int:
    meta = obj.get("meta") if isinstance(obj, dict) else None
    value = meta.get("iter") if isinstance(meta, dict) else None
    return int(value) if isinstance(value, int) and not isinstance(value, bool) and value >= 0 else 0


def convert_official(checkpoint: str | os.PathLike, *, out: str | os.PathLike, preset: str = DEFAULT_PRESET,
                     overrides: Sequence[str] = (), ema_buffers: bool = False) -> ConversionReport:
    """The authors' checkpoint -> a polarbev checkpoint at `out` (module docstring); nothing is written on error."""
    from polarbevdet.checkpoint import save_checkpoint
    from polarbevdet.model.config import config_to_json
    from polarbevdet.model.detector import build_model
    from polarbevdet.model.official_checkpoint import FIXED_TENSORS, FOLDS, from_official, select_weights, unnest
    from polarbevdet.model.official_keys import official_key
    from polarbevdet.model.weights import load_weights
    from polarbevdet.utils.safe_pickle import load_torch_file

    source = str(checkpoint)
    check_output_file(out, inputs=[checkpoint])
    cfg = _config(preset, overrides)  # a bad preset or override fails before the file is read
    loaded = load_torch_file(checkpoint)
    state = unnest(loaded.obj, source=source)
    model = build_model(cfg)
    template = model.state_dict()
    expected = [t for t in (official_key(k, num_convs=cfg.head.num_convs) for k in template) if t is not None]
    weights, notes = select_weights(state, [*expected, *FOLDS, *FIXED_TENSORS], ema_buffers=ema_buffers)
    conv = from_official(weights, template, cfg, source=source, preset=preset)
    load_weights(model, conv.state, source=source)  # strict: every key and shape (from_official checked them)
    if loaded.restricted:
        notes.insert(0, f"read with the restricted unpickler; kept as inert data: {', '.join(loaded.inert) or 'none'}")
    step = _meta_step(loaded.obj)
    save_checkpoint(out, {
        "preset": preset, "model_config": config_to_json(cfg), "train_config": None, "step": step, "epoch": 0,
        "model": model.state_dict(), "ema": None,
        "converted_from": {"path": str(Path(checkpoint).resolve()), "notes": list(conv.notes + notes),
                           "folded": list(conv.folded), "checked": list(conv.checked)},
    })
    return ConversionReport(out=Path(out), preset=preset, keys=len(conv.state), folded=conv.folded,
                            checked=conv.checked, notes=conv.notes + notes, restricted=loaded.restricted,
                            inert=loaded.inert, step=step)


def write_official(checkpoint: str | os.PathLike, *, out: str | os.PathLike, use_ema: bool = True) -> ConversionReport:
    """A polarbev checkpoint (file or run directory) -> `{meta, state_dict}` in the authors' layout at `out`."""
    from polarbevdet.checkpoint import resolve_checkpoint
    from polarbevdet.model.official_checkpoint import to_official
    from polarbevdet.utils.atomic import atomic_path

    check_output_file(out, inputs=[checkpoint])
    ckpt = resolve_checkpoint(checkpoint, map_location="cpu")
    cfg = ckpt.model_config()
    weights = ckpt.weights(ema=use_ema)
    state = to_official(weights, cfg)
    ema = use_ema and ckpt.has_ema()
    meta = {"polarbevdet": {"preset": ckpt.preset, "step": ckpt.step, "weights": "ema" if ema else "raw",
                            "source": str(Path(ckpt.path).resolve())}}
    with atomic_path(out) as tmp:
        with open(tmp, "wb") as f:
            torch.save({"meta": meta, "state_dict": state}, f)
            f.flush()
            os.fsync(f.fileno())
    notes = [f"{'EMA' if ema else 'raw'} weights of step {ckpt.step}; the temporal 1x1 conv biases written as 0"]
    return ConversionReport(out=Path(out), preset=ckpt.preset, keys=len(state), notes=notes, step=ckpt.step)


__all__ = ["ConversionReport", "DEFAULT_PRESET", "check_output_file", "convert_official", "write_official"]
