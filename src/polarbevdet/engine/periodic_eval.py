"""Evaluation during training: `polarbev train --eval-infos DIR --eval-split S [--eval-every N]`.

At every checkpoint step that is a multiple of `every` (and at the run's last step) rank 0 scores the checkpoint
it has just written exactly as `polarbev eval --checkpoint` would (EMA weights; temporal models scene by scene
with the memory carried; the devkit-identical metric) and
- appends one record {"step", "eval/NDS", "eval/mAP", "eval/mATE", ..., "eval/AP/<class>"} to metrics.jsonl
  (curves.png draws them in its evaluation panel; TensorBoard gets the same scalars);
- keeps RUN_DIR/eval/step_<N>/metrics_summary.json and per_class.csv (the results file is not kept: on nuScenes
  val it is hundreds of MB);
- copies the checkpoint to RUN_DIR/best.pt when its NDS is the best so far (atomically), with best.json.

Training is unaffected bit for bit: the evaluation builds its own model from the checkpoint file, and every RNG
state (torch, numpy, Python, CUDA) is restored afterwards (its DataLoader draws a seed from the global
generator), so a run with evaluations ends with the weights of one without them and `--resume` stays bitwise
exact. The settings are part of the run (config.json "eval"); on `--resume` the best NDS so far is read back
from metrics.jsonl.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from polarbevdet.errors import UserError

BEST_NAME, BEST_INFO = "best.pt", "best.json"
TP_KEYS = {"trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE"}


@dataclass(frozen=True)
class EvalSpec:
    """What to score during training (stored in config.json under "eval")."""

    infos: str  # prepare-data folder (or an info file) of the evaluation split
    split: str
    dataroot: str
    version: str
    every: int  # optimiser steps between evaluations (at checkpoint steps only; the last step always)
    split_file: str | None = None
    batch_size: int = 4

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(doc: dict[str, Any]) -> "EvalSpec":
        return EvalSpec(**doc)


def build_eval_spec(*, infos: Path | None, split: str | None, dataroot: Path | None, split_file: Path | None,
                    every: int | None, checkpoint_every: int, train_dataroot: Path) -> EvalSpec | None:
    """The checked spec of `--eval-infos/--eval-split/--eval-dataroot/--eval-split-file/--eval-every` (None: off).
    Every input is checked here, before training starts: the split's info file and its dataroot."""
    if infos is None:
        for flag, value in (("--eval-split", split), ("--eval-every", every), ("--eval-dataroot", dataroot),
                            ("--eval-split-file", split_file)):
            if value is not None:
                raise UserError(f"{flag} needs --eval-infos (the prepare-data folder of the split to score)")
        return None
    if split is None:
        raise UserError("--eval-infos needs --eval-split: the split to score (e.g. val, or synth_val on synthetic sets)")
    step = checkpoint_every if every is None else int(every)
    if step <= 0:
        raise UserError(f"--eval-every {every}: expected a positive number of steps")
    if step % checkpoint_every:
        raise UserError(f"--eval-every {step}: evaluations score checkpoints, so it must be a multiple of "
                        f"train.checkpoint_every={checkpoint_every}")
    from polarbevdet.data.nuscenes.dataroot import resolve_dataroot
    from polarbevdet.data.infofiles.locate import locate_info_file

    root, version = resolve_dataroot(str(dataroot if dataroot is not None else train_dataroot), None)
    if split_file is not None and not Path(split_file).is_file():
        raise UserError(f"--eval-split-file {split_file}: file not found")
    locate_info_file(infos, split, dataroot=root, version=version, split_file=split_file)
    return EvalSpec(infos=str(Path(infos).resolve()), split=split, dataroot=str(Path(root).resolve()), version=version,
                    every=step, split_file=None if split_file is None else str(Path(split_file).resolve()))


def eval_record(step: int, summary: dict[str, Any]) -> dict[str, Any]:
    """One metrics.jsonl record of an evaluation (keys under eval/)."""
    rec: dict[str, Any] = {"step": step, "eval/NDS": summary["nd_score"], "eval/mAP": summary["mean_ap"]}
    for key, name in TP_KEYS.items():
        rec[f"eval/{name}"] = summary["tp_errors"][key]
    for cls, ap in summary["mean_dist_aps"].items():
        rec[f"eval/AP/{cls}"] = ap
    return rec


def best_nds_so_far(records: list[dict[str, Any]]) -> float:
    return max((float(r["eval/NDS"]) for r in records if "eval/NDS" in r and math.isfinite(r["eval/NDS"])),
               default=-math.inf)


class PeriodicEvaluator:
    """Scores checkpoints of one run (rank 0 only); see the module docstring."""

    def __init__(self, spec: EvalSpec, run_dir: Path, *, device: str | None, best: float = -math.inf) -> None:
        self.spec, self.run_dir, self.device, self.best = spec, Path(run_dir), device, best

    def due(self, step: int, *, final: bool) -> bool:
        return final or step % self.spec.every == 0

    def score(self, checkpoint: Path, step: int) -> dict[str, Any]:
        """Evaluate `checkpoint` (RNG states kept); the metrics.jsonl record; best.pt updated when it is the best."""
        import torch

        from polarbevdet.checkpoint import capture_rng, restore_rng
        from polarbevdet.eval.report import write_report
        from polarbevdet.inference.evaluate_checkpoint import evaluate_checkpoint

        out = self.run_dir / "eval" / f"step_{step:07d}"
        out.mkdir(parents=True, exist_ok=True)
        rng, threads = capture_rng(), torch.get_num_threads()
        try:
            ev = evaluate_checkpoint(checkpoint=checkpoint, infos=self.spec.infos, dataroot=self.spec.dataroot,
                                     version=self.spec.version, split=self.spec.split, out_dir=out,
                                     split_file=self.spec.split_file, batch_size=self.spec.batch_size,
                                     device=self.device, workers=1, progress=False)
        finally:
            restore_rng(rng)
            torch.set_num_threads(threads)
        write_report(ev.result, out)
        (out / "results_nusc.json").unlink(missing_ok=True)
        rec = eval_record(step, ev.result.summary)
        if rec["eval/NDS"] > self.best:
            self.best = rec["eval/NDS"]
            self._keep_best(checkpoint, rec)
        return rec

    def _keep_best(self, checkpoint: Path, rec: dict[str, Any]) -> None:
        from polarbevdet.utils.atomic import atomic_path, write_text_atomic

        with atomic_path(self.run_dir / BEST_NAME) as tmp:
            shutil.copyfile(checkpoint, tmp)
        write_text_atomic(self.run_dir / BEST_INFO, json.dumps(
            {"step": rec["step"], "checkpoint": os.fspath(checkpoint), "NDS": rec["eval/NDS"], "mAP": rec["eval/mAP"],
             "split": self.spec.split, "infos": self.spec.infos}, indent=2) + "\n")
