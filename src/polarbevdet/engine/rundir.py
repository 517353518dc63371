"""The run directory of `polarbev train`: what a run writes, and the rules for reusing one.

    run_dir/config.json          resolved model + train config, data, command, versions (written at start)
    run_dir/metrics.jsonl        one JSON object per logging step (losses, lr, grad norm, samples/s, data wait)
    run_dir/curves.png           loss terms and lr over steps (matplotlib), refreshed at each checkpoint
    run_dir/checkpoints/step_<N>.pt   atomic checkpoints, the newest `keep_checkpoints` kept
    run_dir/summary.json         written when the run ends (steps, time, why it stopped, final checkpoint)
    run_dir/dry_run.json         `train --dry-run`: the resolved run (batch, lr, lengths, EMA, phases, precision)

A new run needs a run directory that does not exist, is empty, or holds a run that never reached step 1 (only
config.json and an empty checkpoints/: a start that was killed before its first step is not a run, and a fresh
start replaces it). `--resume` needs one with a config.json; without a checkpoint yet it starts from step 0
with the stored config and says so. A path that is a file, or under a file, is a one-line error before anything
else happens. Nothing is written before every input has been checked and the model built; a session that
created the run directory and fails before its first step removes it again (`remove_unstarted`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterable

from polarbevdet.errors import UserError
from polarbevdet.utils.atomic import atomic_path, write_text_atomic

DRY_RUN_NAME = "dry_run.json"  # what `train --dry-run` writes; a folder holding only it is still a new run's


class RunDir:
    def __init__(self, path: str | os.PathLike) -> None:
        if str(path).strip() == "":
            raise UserError("--run-dir: empty path; give a folder for the run")
        self.path = Path(path).expanduser()
        p = self.path
        if p.exists() and not p.is_dir():
            raise UserError(f"--run-dir {p}: is a file; expected a folder")
        for parent in p.parents:
            if parent.exists():
                if not parent.is_dir():
                    raise UserError(f"--run-dir {p}: {parent} is a file, not a folder")
                if not os.access(parent, os.W_OK | os.X_OK) and not p.exists():
                    raise UserError(f"--run-dir {p}: cannot create it, {parent} is not writable")
                break

    # ----------------------------------------------------------------------------------------- paths
    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def metrics_path(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def curves_path(self) -> Path:
        return self.path / "curves.png"

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def summary_path(self) -> Path:
        return self.path / "summary.json"

    # --------------------------------------------------------------------------------------- checks
    def check_new(self) -> None:
        if self.path.is_dir() and any(p.name != DRY_RUN_NAME for p in self.path.iterdir()) and not self.never_started():
            raise UserError(f"--run-dir {self.path}: exists and is not empty; pass --resume to continue that "
                            "run, or choose a new folder")

    def never_started(self) -> bool:
        """A run folder of polarbev train whose run never finished a logged step or a checkpoint."""
        names = {p.name for p in self.path.iterdir()} if self.path.is_dir() else set()
        if "config.json" not in names or not names <= {"config.json", "checkpoints", "metrics.jsonl", DRY_RUN_NAME}:
            return False
        if self.checkpoints.is_dir() and any(self.checkpoints.iterdir()):
            return False
        return not self.read_metrics()

    def remove_unstarted(self, *, existed_before: bool) -> None:
        """Undo `create` + `write_config` of a session that failed before its first step (nothing else is there)."""
        import shutil

        for name in ("checkpoints", "config.json", "metrics.jsonl", "curves.png", "summary.json"):
            p = self.path / name
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            elif p.exists():
                p.unlink(missing_ok=True)
        if not existed_before:
            try:
                self.path.rmdir()
            except OSError:  # something else appeared there: leave it
                pass

    def check_resumable(self) -> None:
        if not self.config_path.is_file():
            raise UserError(f"--run-dir {self.path}: no config.json there, so there is no run to --resume")

    def create(self) -> None:
        try:
            self.checkpoints.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise UserError(f"--run-dir {self.path}: cannot create it ({exc.strerror})") from None

    # ---------------------------------------------------------------------------------------- files
    def write_config(self, doc: dict[str, Any]) -> None:
        write_text_atomic(self.config_path, json.dumps(doc, indent=2) + "\n")

    def record_session(self, doc: dict[str, Any], session: dict[str, Any]) -> dict[str, Any]:
        """config.json with one more entry in its "sessions" list (a resume: when, from which step, what changed,
        the command) and, where a resume changed them on purpose, the new train config and data."""
        doc = dict(doc)
        doc["sessions"] = [*doc.get("sessions", []), session]
        self.write_config(doc)
        return doc

    def read_config(self) -> dict[str, Any]:
        from polarbevdet.utils.strict_json import load

        doc = load(self.config_path, what="run config")
        if not isinstance(doc, dict) or "model" not in doc or "train" not in doc:
            raise UserError(f"{self.config_path}: not a polarbev run config (needs 'model' and 'train')")
        return doc

    def append_metrics(self, records: Iterable[dict[str, Any]]) -> None:
        with open(self.metrics_path, "a", encoding="utf-8") as f:
            for r in records:
                f.write(json.dumps(r, allow_nan=True) + "\n")
            f.flush()

    def read_metrics(self) -> list[dict[str, Any]]:
        if not self.metrics_path.is_file():
            return []
        out = []
        for line in self.metrics_path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:  # a line cut by a kill: ignore it
                continue
        return out

    def truncate_metrics(self, *, after_step: int) -> None:
        """Keep the lines up to `after_step` (the checkpoint a resumed run continues from)."""
        kept = [r for r in self.read_metrics() if int(r.get("step", 0)) <= after_step]
        with atomic_path(self.metrics_path) as tmp:
            tmp.write_text("".join(json.dumps(r, allow_nan=True) + "\n" for r in kept), encoding="utf-8")

    def write_summary(self, doc: dict[str, Any]) -> None:
        write_text_atomic(self.summary_path, json.dumps(doc, indent=2) + "\n")

    def write_curves(self) -> None:
        from polarbevdet.engine.curves import plot_curves

        records = self.read_metrics()
        if records:
            plot_curves(records, self.curves_path)
