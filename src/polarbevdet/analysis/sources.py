"""Inputs of the comparison commands: `NAME=PATH` options resolved to one results file per named input.

Two kinds of input, checked in two phases so that bad input fails before any slow work:
- `--results NAME=R.json`: a nuScenes results file given by the user;
- `--checkpoint NAME=C`: a `polarbev train` checkpoint (a file or a run directory, loaded with
  `weights_only=True`), run on the split (`polarbevdet.inference.evaluate_checkpoint`, format only) into
  `work_dir/<NAME>/results_nusc.json`, i.e. a sub-folder of the command's output.

`plan_sources` validates every spec (NAME=PATH syntax, names unique over both kinds, files present,
checkpoints readable with a model config that loads); `SourcePlan.resolve` runs the inference and returns one
`ResultsSource` per input, results first, then checkpoints, each in the given order. `resolve_sources` does
both in one call.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from polarbevdet.errors import UserError

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


@dataclass(frozen=True)
class ResultsSource:
    name: str  # label of the input in tables, CSVs and plots
    results: Path  # the nuScenes results JSON to evaluate
    kind: str = "results"  # "results" (a file given by the user) or "checkpoint" (inference written by us)
    checkpoint: Path | None = None  # kind "checkpoint": the checkpoint file that made `results`


@dataclass
class CheckpointInput:
    """A validated `--checkpoint NAME=C`: the loaded checkpoint and its model config."""

    name: str
    path: Path  # as given (a file or a run directory)
    checkpoint: Any = None  # polarbevdet.checkpoint.Checkpoint (None until loaded)
    model_config: Any = None  # its polarbevdet.model.config.ModelConfig

    @property
    def representation(self) -> str:
        """The BEV grid of the model: "polar" or "cartesian" (model config `grid.kind`)."""
        return str(self.model_config.grid.kind)


@dataclass(frozen=True)
class SplitRun:
    """Where and how checkpoints run: the prepare-data folder, the dataroot and split, batch, device."""

    infos: Path
    dataroot: Path
    version: str
    split: str
    split_file: Path | None = None
    batch_size: int = 4
    device: str | None = None
    use_ema: bool = True

    def check(self) -> Path:
        """Validate before any slow work; returns the info file of the split."""
        from polarbevdet.data.infofiles.locate import locate_info_file
        from polarbevdet.utils.checks import positive_int
        from polarbevdet.utils.device import resolve_device

        positive_int("--batch-size", self.batch_size)
        resolve_device(self.device)
        return locate_info_file(self.infos, self.split, dataroot=self.dataroot, version=self.version,
                                   split_file=self.split_file)


def parse_named_path(text: str, *, option: str) -> tuple[str, Path]:
    """'NAME=PATH' -> (NAME, PATH); NAME is letters, digits and _.+- (it labels CSV rows and plot legends)."""
    name, sep, path = text.partition("=")
    name, path = name.strip(), path.strip()
    if not sep or not path or not _NAME.fullmatch(name):
        raise UserError(f"{option} {text!r}: expected NAME=PATH with NAME of letters, digits and _.+- "
                        f"(e.g. {option} polar=results_polar.json)")
    return name, Path(path)


def checkpoint_input(spec: str, *, option: str = "--checkpoint", load: bool = True) -> CheckpointInput:
    """'NAME=C' -> the checkpoint (file or run directory), loaded with its model config unless `load` is
    False (then only its presence is checked); one-line errors."""
    name, path = parse_named_path(spec, option=option)
    if not path.exists():
        raise UserError(f"{option} {spec!r}: checkpoint {path} not found")
    c = CheckpointInput(name=name, path=path)
    return load_checkpoint_input(c, option=option) if load else c


def load_checkpoint_input(c: CheckpointInput, *, option: str = "--checkpoint") -> CheckpointInput:
    """Load `c.path` (`weights_only=True`) and its model config into `c`."""
    from polarbevdet.checkpoint import resolve_checkpoint

    try:
        c.checkpoint = resolve_checkpoint(c.path)
        c.model_config = c.checkpoint.model_config()
    except UserError as exc:
        raise UserError(f"{option} {c.name}={c.path}: {exc}") from None
    if c.checkpoint.skipped_note():  # a torn newest checkpoint of a run directory: said, not hidden
        import sys

        print(f"warning: {option} {c.name}={c.path}: {c.checkpoint.skipped_note()}", file=sys.stderr)
    return c


@dataclass
class SourcePlan:
    results: list[ResultsSource] = field(default_factory=list)
    checkpoints: list[CheckpointInput] = field(default_factory=list)

    def load_checkpoints(self) -> "SourcePlan":
        """Load every checkpoint not loaded yet (after --out is validated: loading can be slow)."""
        for c in self.checkpoints:
            if c.checkpoint is None:
                load_checkpoint_input(c)
        return self

    @property
    def input_paths(self) -> list[Path]:
        """Every input file or folder (an output folder must not hold one)."""
        return [s.results for s in self.results] + [c.path for c in self.checkpoints]

    def resolve(self, *, run: SplitRun | None = None, work_dir: str | os.PathLike | None = None
                ) -> list[ResultsSource]:
        """Run every checkpoint on `run`'s split into work_dir/<NAME>/results_nusc.json; all inputs as sources."""
        sources = list(self.results)
        if self.checkpoints and (run is None or work_dir is None):
            raise UserError("--checkpoint needs --infos: the prepare-data folder of the split to run on")
        self.load_checkpoints()
        for c in self.checkpoints:
            out = Path(work_dir) / c.name
            out.mkdir(parents=True, exist_ok=True)
            ev = run_checkpoint(c, run=run, out_dir=out)
            sources.append(ResultsSource(name=c.name, results=ev.prediction.results_path, kind="checkpoint",
                                         checkpoint=ev.checkpoint_path))
        return sources


def run_checkpoint(c: CheckpointInput, *, run: SplitRun, out_dir: str | os.PathLike, evaluate: bool = False,
                   revolve_step: int = 0, revolve_mode: str = "rig", detection_cfg=None):
    """Inference of one checkpoint on the split into out_dir/results_nusc.json (+ the metric with `evaluate`);
    returns `inference.evaluate_checkpoint.CheckpointEval`."""
    from polarbevdet.inference.evaluate_checkpoint import evaluate_checkpoint

    return evaluate_checkpoint(checkpoint=c.checkpoint, infos=run.infos, dataroot=run.dataroot, version=run.version,
                               split=run.split, split_file=run.split_file, out_dir=out_dir,
                               batch_size=run.batch_size, device=run.device, use_ema=run.use_ema,
                               format_only=not evaluate, detection_cfg=detection_cfg, revolve_step=revolve_step,
                               revolve_mode=revolve_mode)


def plan_sources(*, results: Sequence[str] = (), checkpoints: Sequence[str] = (), load: bool = True) -> SourcePlan:
    """Validate `--results NAME=R.json ...` and `--checkpoint NAME=C ...`: names unique, files present, and
    (with `load`) every checkpoint readable with a model config that loads."""
    plan, seen = SourcePlan(), set()

    def unique(name: str) -> None:
        if name in seen:
            raise UserError(f"input name {name!r} given twice; name each input once")
        seen.add(name)

    for spec in results:
        name, path = parse_named_path(spec, option="--results")
        unique(name)
        if path.is_dir():
            raise UserError(f"--results {spec!r}: {path} is a folder, expected a results file")
        if not path.is_file():
            raise UserError(f"--results {spec!r}: results file {path} not found")
        plan.results.append(ResultsSource(name=name, results=path, kind="results"))
    for spec in checkpoints:
        unique(parse_named_path(spec, option="--checkpoint")[0])
    plan.checkpoints = [checkpoint_input(spec, load=load) for spec in checkpoints]
    if not plan.results and not plan.checkpoints:
        raise UserError("--results / --checkpoint: give at least one input as NAME=R.json (a nuScenes results "
                        "file) or NAME=C (a checkpoint)")
    return plan


def resolve_sources(*, results: Sequence[str] = (), checkpoints: Sequence[str] = (), run: SplitRun | None = None,
                    work_dir: str | os.PathLike | None = None) -> list[ResultsSource]:
    """`plan_sources` then `SourcePlan.resolve`: results files as given, checkpoints run into work_dir."""
    return plan_sources(results=results, checkpoints=checkpoints).resolve(run=run, work_dir=work_dir)

