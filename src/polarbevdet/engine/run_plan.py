"""What a `polarbev train` session will do, decided before anything is written: the configs of a new run or of the
run being resumed, what a resume changes on purpose, and whether its data is the run's.

Rules of `--resume` (README "Resume and interrupts"):
- the model config and the train config are the run's (config.json); only the run's length (`--epochs`,
  `--max-steps`), the machine (workers, threads) and the logging / checkpoint intervals may change, and a changed
  length is said in one line (the lr schedule is a function of (step, length), so the steps after the resume
  follow the new length's schedule);
- the data must be the run's: the same split and the same samples (a fingerprint of the info file's sample
  tokens; the folder may have moved). Another split or other samples is a one-line error naming what differs;
- `--max-minutes` counts the training time of every session of the run (config.json "sessions", summary.json
  "elapsed_s"); a budget the run has already used is a one-line error.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from polarbevdet.engine.config import TrainConfig, train_config_from_dict
from polarbevdet.engine.rundir import RunDir
from polarbevdet.engine.setup import config_difference
from polarbevdet.errors import UserError

# fields of the train config a resume may change (everything else would change the run it continues)
RESUMABLE_CHANGES = ("workers", "threads", "epochs", "max_steps", "log_every", "checkpoint_every",
                     "keep_checkpoints", "prefetch_factor")


@dataclass
class RunPlan:
    preset: str
    model_cfg: Any  # ModelConfig
    train_cfg: TrainConfig
    stored: dict[str, Any] | None = None  # config.json of the run being resumed (None: a new run)
    stored_train: TrainConfig | None = None
    notes: list[str] = field(default_factory=list)  # what the session says before it trains


def data_identity(infos: Path, records, dataroot: Path) -> dict[str, Any]:
    """What config.json records of a run's data: the info file, its split, the dataroot, the sample count and a
    fingerprint of the sample tokens in file order (sha256)."""
    tokens = records.tokens if hasattr(records, "tokens") else [r.token for r in records]  # InfoSet or records
    digest = hashlib.sha256("\n".join(tokens).encode()).hexdigest()
    meta = getattr(records, "meta", {}) or {}
    return {"infos": str(Path(infos).resolve()), "split": meta.get("split"), "dataroot": str(Path(dataroot).resolve()),
            "samples": len(records), "tokens_sha256": digest}


def data_difference(stored: dict[str, Any], current: dict[str, Any]) -> str | None:
    """Why `current` is not the data of the run described by `stored` (config.json "data"), or None."""
    if stored.get("split") is not None and current.get("split") is not None and stored["split"] != current["split"]:
        return f"the run trained on split '{stored['split']}' ({stored.get('infos')}), this is split '{current['split']}'"
    if "samples" in stored and int(stored["samples"]) != int(current["samples"]):
        return (f"the run trained on {stored['samples']} samples ({stored.get('infos')}), {current['infos']} holds "
                f"{current['samples']}")
    if stored.get("tokens_sha256") and stored["tokens_sha256"] != current["tokens_sha256"]:
        return f"{current['infos']} holds other samples than the run's {stored.get('infos')} (sample tokens differ)"
    return None


def resolve_plan(*, run: RunDir, resume: bool, preset: str | None, model_cfg, train_cfg: TrainConfig | None) -> RunPlan:
    """The configs this session trains with (see the module docstring for what a resume may change)."""
    from polarbevdet.model.config import config_from_dict

    if not resume:
        if preset is None or model_cfg is None or train_cfg is None:
            raise UserError("--preset: name the model preset to train (e.g. tiny-polar)")
        run.check_new()
        return RunPlan(preset=preset, model_cfg=model_cfg, train_cfg=train_cfg)
    run.check_resumable()
    doc = run.read_config()
    stored_model = config_from_dict(doc["model"])
    stored_train = train_config_from_dict(doc["train"])
    if preset is not None and preset != doc.get("preset"):
        raise UserError(f"--resume: {run.config_path} is a run of preset '{doc.get('preset')}', not '{preset}'")
    if model_cfg is not None:
        diff = config_difference(stored_model, model_cfg)
        if diff:
            raise UserError(f"--resume: the model config differs from the run's at {diff}; resume without "
                            "--set, or start a new run")
    chosen = stored_train
    if train_cfg is not None:
        diff = config_difference(stored_train, train_cfg, ignore=RESUMABLE_CHANGES)
        if diff:
            raise UserError(f"--resume: the train config differs from the run's at train.{diff}; only the run's "
                            "length (--epochs, --max-steps), workers, threads and logging/checkpoint intervals may "
                            "change on resume")
        chosen = train_cfg
    return RunPlan(preset=str(doc["preset"]), model_cfg=stored_model, train_cfg=chosen, stored=doc,
                   stored_train=stored_train)


def check_resumed_data(plan: RunPlan, current: dict[str, Any]) -> None:
    """A resume's data must be the run's (see the module docstring)."""
    if plan.stored is None or "data" not in plan.stored:
        return
    diff = data_difference(plan.stored["data"], current)
    if diff:
        raise UserError(f"--resume: the data differs from the run's: {diff}; resume with the run's --infos and "
                        "--split, or start a new run")
    if Path(plan.stored["data"].get("dataroot", current["dataroot"])) != Path(current["dataroot"]):
        plan.notes.append(f"the dataroot is {current['dataroot']} (the run started with "
                          f"{plan.stored['data']['dataroot']}); the samples are the same")


def length_change_note(*, step: int, old_steps: int, new_steps: int, lr_before: float, lr_after: float) -> str:
    return (f"--resume: the run's length changes from {old_steps} to {new_steps} optimiser steps at step {step}; "
            f"the lr schedule now spans {new_steps} steps (lr of the next step {lr_before:.3g} -> {lr_after:.3g})")
