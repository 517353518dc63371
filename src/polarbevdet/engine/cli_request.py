"""Turn `polarbev train` options into a validated `TrainRequest` (everything checked before slow work)."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from polarbevdet.data.infofiles.locate import locate_info_file
from polarbevdet.engine.config import apply_train_overrides, default_recipe, get_recipe, split_overrides
from polarbevdet.engine.loop import TrainRequest
from polarbevdet.engine.rundir import RunDir
from polarbevdet.engine.setup import check_pretrained
from polarbevdet.errors import UserError


def _explicit_none(overrides: Sequence[str]) -> bool:
    for item in overrides:
        key, _, value = item.partition("=")
        if key.strip() == "image_encoder.pretrained" and value.strip().lower() in ("none", "null"):
            return True
    return False


def build_train_request(*, preset: str | None, overrides: Sequence[str], recipe: str | None, infos: Path | None,
                        dataroot: Path | None, split: str | None, run_dir: Path, epochs: int | None,
                        max_steps: int | None, max_minutes: float | None, batch_size: int | None, workers: int | None,
                        device: str | None, resume: bool, command: list[str],
                        init_from: Path | None = None, eval_options: dict | None = None) -> TrainRequest:
    from polarbevdet.data.nuscenes.dataroot import default_dataroot
    from polarbevdet.utils.device import resolve_device
    from polarbevdet.model.config import apply_overrides
    from polarbevdet.model.presets import get_preset

    run = RunDir(run_dir)  # a file / under a file / unwritable: error before anything else
    if not resume:
        run.check_new()
    else:
        run.check_resumable()
    from polarbevdet.utils.checks import positive_int

    for name, value in (("--epochs", epochs), ("--max-steps", max_steps), ("--batch-size", batch_size)):
        positive_int(name, value)
    if workers is not None and workers < 0:
        raise UserError(f"--workers {workers}: expected 0 or more")
    if max_minutes is not None and not max_minutes > 0:
        raise UserError(f"--max-minutes {max_minutes}: expected a positive number of minutes")
    resolve_device(device)
    if init_from is not None:
        if resume:
            raise UserError("--init-from starts a new run from other weights; --resume continues a run (its config.json "
                            "names the weights it started from): give one of them")
        from polarbevdet.checkpoint import resolve_checkpoint

        resolve_checkpoint(init_from)  # a missing or torn checkpoint: one line before anything else
    stored = run.read_config() if resume else None
    if infos is None:
        if stored is None or not stored.get("data", {}).get("infos"):
            raise UserError("--infos: give prepare-data's folder (or one infos_<split>.npz file) to train on")
        infos = Path(stored["data"]["infos"])  # --resume: the run's own info file
    if split is None and stored is not None and stored.get("data", {}).get("split"):
        split = str(stored["data"]["split"])  # --resume --infos DIR: the run's split
    model_over, train_over = split_overrides(overrides)
    model_cfg = None
    if preset is not None:
        model_cfg = apply_overrides(get_preset(preset), model_over)
        check_pretrained(preset, model_cfg, explicit_none=_explicit_none(model_over))
    elif not resume:
        raise UserError("--preset: name the model preset to train (e.g. tiny-polar)")
    elif model_over:
        raise UserError("--set of model fields needs --preset (on --resume the run's own config is used)")
    if resume and recipe is None:
        from polarbevdet.engine.config import train_config_from_dict

        base = train_config_from_dict(run.read_config()["train"])
    else:
        base = get_recipe(recipe or default_recipe(preset or _stored_preset(run)))
    extra = list(train_over)
    for key, value in (("epochs", epochs), ("batch_size", batch_size), ("workers", workers),
                       ("max_steps", max_steps)):
        if value is not None:
            extra.append(f"{key}={value}")
    if epochs is not None and max_steps is None:  # --epochs N sets the length in epochs (a stored max_steps goes)
        extra.append("max_steps=none")
    keys = {item.split("=", 1)[0].strip() for item in train_over}
    if (batch_size is not None or "batch_size" in keys) and "total_batch" not in keys:
        extra.append("total_batch=none")  # an explicit batch per process: the total follows it (linear lr rule)
    train_cfg = apply_train_overrides(base, extra)
    if dataroot is not None:
        root = Path(dataroot)
    elif stored is not None and stored.get("data", {}).get("dataroot"):
        root = Path(stored["data"]["dataroot"])  # --resume: the run's own dataroot
    else:
        root = default_dataroot()
    from polarbevdet.engine.periodic_eval import build_eval_spec

    eval_spec = build_eval_spec(**(eval_options or {}), checkpoint_every=train_cfg.checkpoint_every,
                                train_dataroot=root) if eval_options else None
    return TrainRequest(preset=preset, model_cfg=model_cfg, train_cfg=train_cfg, infos=locate_info_file(infos, split, dataroot=root, default_split="train"),
                        dataroot=root, run_dir=run.path, max_minutes=max_minutes, device=device, resume=resume,
                        command=command, init_from=Path(init_from) if init_from is not None else None,
                        eval_spec=eval_spec)


def _stored_preset(run: RunDir) -> str:
    return str(run.read_config().get("preset", ""))
