"""mAP and per-class AP per ego-distance interval for several inputs, through the metric's own code path.

Each input is scored by `polarbevdet.eval.evaluate.evaluate_results(..., distance_bins=edges)` — the very
function behind `polarbev eval --distance-bins` — and its `distance_rows` are copied unchanged into one long
table: name, lo, hi, class, ap, n_gt. The metric's per-bin mean row (`class = "mAP"`) is named `all` here.
Definitions (filters first, bins as independent evaluations, NaN without GT): docs/metric.md. `--eval-fov`
(`eval.fov`) restricts every input to one field of view, the same for all of them (`breakdown_fov`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Sequence

from polarbevdet.analysis.sources import ResultsSource
from polarbevdet.eval.config import DetectionConfig

COLUMNS = ("name", "lo", "hi", "class", "ap", "n_gt")
ALL = "all"  # the class label of the per-bin mAP rows


@dataclass
class Breakdown:
    table: Any  # pandas DataFrame with COLUMNS, inputs in the given order, bins ascending
    overall_map: dict[str, float]  # input name -> the standard (all-distance) mAP
    n_samples: int = 0
    warnings: list[str] = field(default_factory=list)
    fov: dict[str, Any] | None = None  # --eval-fov: the first input's meta.eval_fov (what, and what it dropped)


def check_grid_fov(checkpoints: Sequence[Any]) -> tuple[Any, bool]:
    """`--eval-fov grid`: the one polar grid (and camera-centre pole) the checkpoint inputs share -> (grid, camera
    centre); a one-line error without checkpoints or when their grids differ (each input must be scored alike)."""
    from polarbevdet.errors import UserError
    from polarbevdet.eval.fov import grid_fov

    if not checkpoints:
        raise UserError("--eval-fov grid needs a --checkpoint input (a results file has no grid); give the field of "
                        "view as AZ0,AZ1,RMAX (degrees, degrees, metres)")
    seen = {}
    for c in checkpoints:
        key = (c.model_config.grid.build(), bool(c.model_config.data.align_camera_center))
        grid_fov(key[0], source=f"the grid of --checkpoint {c.name}")  # polar, or one line
        seen.setdefault(key, c.name)
    if len(seen) > 1:
        names = ", ".join(seen.values())
        raise UserError(f"--eval-fov grid: the checkpoints {names} have different grids (or BEV origins); every "
                        "input is scored in one field of view: give it as AZ0,AZ1,RMAX")
    return next(iter(seen))


def breakdown_fov(spec, *, checkpoints: Sequence[Any], info_file=None):
    """`--eval-fov` as parsed (`eval.fov.parse_eval_fov`) -> the FieldOfView every input is scored in (GRID: the
    checkpoints' shared grid, its pole the camera centre of each sample of `info_file`), or None."""
    from polarbevdet.eval.fov import GRID, resolve_eval_fov

    if spec != GRID:
        return spec
    grid, camera_centre = check_grid_fov(checkpoints)
    records = None
    if camera_centre:
        from polarbevdet.data.infofiles.infos import load_infos

        records = load_infos(info_file)
    return resolve_eval_fov(spec, grid=grid, camera_centre=camera_centre, records=records,
                            source="the grid of the --checkpoint inputs")


def distance_breakdown_table(*, sources: Sequence[ResultsSource], dataroot: str | os.PathLike, version: str,
                             split: str, split_file: str | os.PathLike | None = None,
                             edges: Sequence[float], cfg: DetectionConfig | None = None, fov=None) -> Breakdown:
    """Evaluate every source on the split with `distance_bins=edges` and gather the breakdown rows (only inside
    the field of view `fov`, an `eval.fov.FieldOfView`, when given)."""
    import pandas as pd

    from polarbevdet.eval.evaluate import evaluate_results

    rows, overall, warnings, n, fov_meta = [], {}, [], 0, None
    for src in sources:
        result = evaluate_results(src.results, dataroot=dataroot, version=version, split=split,
                                  split_file=split_file, cfg=cfg, distance_bins=list(edges), fov=fov)
        fov_meta = fov_meta or result.fov
        warnings += [f"{src.name}: {w}" for w in result.warnings]
        overall[src.name] = float(result.summary["mean_ap"])
        n = len(result.split.sample_tokens) if result.split is not None else 0
        for r in result.distance_rows or []:
            rows.append({"name": src.name, "lo": float(r["lo"]), "hi": float(r["hi"]),
                         "class": ALL if r["class"] == "mAP" else r["class"], "ap": float(r["ap"]),
                         "n_gt": int(r["n_gt"])})
    return Breakdown(table=pd.DataFrame(rows, columns=list(COLUMNS)), overall_map=overall, n_samples=n,
                     warnings=warnings, fov=fov_meta)
