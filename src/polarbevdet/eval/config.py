"""Detection-metric configuration: the devkit's `DetectionConfig`, as a typed dataclass.

Default: `detection_cvpr_2019` (package data `resources/detection_cvpr_2019.json`, spec
`nuscenes_detection_eval.md` §0). A devkit-style JSON file (the same 8 keys) loads with `DetectionConfig.load`.
Values keep the type they were given in (an int stays an int) because `metrics_summary.json` echoes them under
`cfg`, and the per-threshold keys of `label_aps` are the thresholds as JSON writes them (`"0.5"`, `"1.0"`). That
is why the checks live here: `utils.typed_config`, the parser of the model and synthetic configs, turns
command-line text into the annotated type (a float field makes 2 -> 2.0, the text "500" -> 500), which a JSON
detection config must not do. The file itself is read by the strict reader (`utils.strict_json`).
The class order of `class_range` is the order of every per-class output, as in the devkit.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Any

from polarbevdet.data.classes import DETECTION_CLASSES
from polarbevdet.errors import UserError

TP_METRICS: tuple[str, ...] = ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")
TP_METRIC_LABELS: dict[str, str] = {
    "trans_err": "mATE", "scale_err": "mASE", "orient_err": "mAOE", "vel_err": "mAVE", "attr_err": "mAAE",
}
# Per-class TP metrics the devkit sets to NaN regardless of the data (spec §8).
NAN_TP_METRICS: dict[str, tuple[str, ...]] = {
    "traffic_cone": ("attr_err", "vel_err", "orient_err"),
    "barrier": ("attr_err", "vel_err"),
}
RECALL_POINTS = 101  # devkit DetectionMetricData.nelem
_KEYS = ("class_range", "dist_fcn", "dist_ths", "dist_th_tp", "min_recall", "min_precision",
         "max_boxes_per_sample", "mean_ap_weight")


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class DetectionConfig:
    """The constants of the nuScenes detection metric (devkit `DetectionConfig`)."""

    class_range: dict[str, int | float] = field(default_factory=dict)  # class -> max BEV distance (m)
    dist_fcn: str = "center_distance"
    dist_ths: tuple[int | float, ...] = (0.5, 1.0, 2.0, 4.0)  # matching thresholds (m)
    dist_th_tp: int | float = 2.0  # threshold whose matches give the TP errors
    min_recall: int | float = 0.1
    min_precision: int | float = 0.1
    max_boxes_per_sample: int = 500
    mean_ap_weight: int | float = 5

    def __post_init__(self) -> None:
        where = "detection config"
        if not isinstance(self.class_range, dict) or set(self.class_range) != set(DETECTION_CLASSES) \
                or len(self.class_range) != len(DETECTION_CLASSES):
            raise UserError(f"{where}: class_range must map exactly the 10 detection classes "
                            f"({', '.join(DETECTION_CLASSES)}) to a distance")
        for name, r in self.class_range.items():
            if not _number(r) or r <= 0:
                raise UserError(f"{where}: class_range[{name!r}] = {r!r}: expected a positive number of metres")
        if self.dist_fcn != "center_distance":
            raise UserError(f"{where}: dist_fcn {self.dist_fcn!r}: only 'center_distance' is defined")
        ths = tuple(self.dist_ths)
        if not ths or not all(_number(t) and t > 0 for t in ths):
            raise UserError(f"{where}: dist_ths {list(ths)!r}: expected a non-empty list of positive numbers")
        if len({float(t) for t in ths}) != len(ths):
            raise UserError(f"{where}: dist_ths {list(ths)!r} holds a threshold twice")
        object.__setattr__(self, "dist_ths", ths)
        if not _number(self.dist_th_tp) or self.dist_th_tp not in ths:
            raise UserError(f"{where}: dist_th_tp = {self.dist_th_tp!r} must be one of dist_ths {list(ths)}")
        if not _number(self.min_recall) or not 0 <= self.min_recall <= 1:
            raise UserError(f"{where}: min_recall = {self.min_recall!r}: expected a number in [0, 1]")
        if not _number(self.min_precision) or not 0 <= self.min_precision < 1:
            raise UserError(f"{where}: min_precision = {self.min_precision!r}: expected a number in [0, 1)")
        if not isinstance(self.max_boxes_per_sample, int) or isinstance(self.max_boxes_per_sample, bool) \
                or self.max_boxes_per_sample < 1:
            raise UserError(f"{where}: max_boxes_per_sample = {self.max_boxes_per_sample!r}: expected a positive integer")
        if not _number(self.mean_ap_weight) or self.mean_ap_weight < 0:
            raise UserError(f"{where}: mean_ap_weight = {self.mean_ap_weight!r}: expected a number >= 0")

    # -- derived -----------------------------------------------------------------------------------------
    @property
    def class_names(self) -> tuple[str, ...]:
        """Classes in `class_range` order (the devkit's `cfg.class_names`)."""
        return tuple(self.class_range)

    @property
    def first_recall_index(self) -> int:
        """First of the 101 recall points used by AP and the TP errors: round(100 min_recall) + 1."""
        return round(100 * self.min_recall) + 1

    @staticmethod
    def threshold_key(th: int | float) -> str:
        """The JSON key the devkit writes for a threshold (`json.dumps` of a float/int dict key)."""
        return next(iter(json.loads(json.dumps({th: 0}))))

    # -- (de)serialisation -------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The devkit's `DetectionConfig.serialize()` (the `cfg` entry of metrics_summary.json)."""
        return {
            "class_range": dict(self.class_range),
            "dist_fcn": self.dist_fcn,
            "dist_ths": list(self.dist_ths),
            "dist_th_tp": self.dist_th_tp,
            "min_recall": self.min_recall,
            "min_precision": self.min_precision,
            "max_boxes_per_sample": self.max_boxes_per_sample,
            "mean_ap_weight": self.mean_ap_weight,
        }

    @classmethod
    def from_dict(cls, content: Any, *, where: str = "detection config") -> "DetectionConfig":
        if not isinstance(content, dict):
            raise UserError(f"{where}: expected a JSON object with keys {', '.join(_KEYS)}")
        missing = [k for k in _KEYS if k not in content]
        if missing:
            raise UserError(f"{where}: missing key(s) {', '.join(missing)}")
        extra = [k for k in content if k not in _KEYS]
        if extra:
            raise UserError(f"{where}: unknown key(s) {', '.join(map(str, extra))} (expected {', '.join(_KEYS)})")
        if not isinstance(content["dist_ths"], list):
            raise UserError(f"{where}: dist_ths must be a list of numbers")
        try:
            kwargs = {k: content[k] for k in _KEYS}
            if isinstance(kwargs["class_range"], dict):
                kwargs["class_range"] = dict(kwargs["class_range"])  # never share the cached resource dict
            return cls(**kwargs)
        except UserError as exc:
            raise UserError(str(exc).replace("detection config", where, 1)) from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> "DetectionConfig":
        """A devkit-style config JSON (e.g. a copy of `detection_cvpr_2019.json`)."""
        from polarbevdet.data.nuscenes.tables import read_json_file

        return cls.from_dict(read_json_file(path, "detection config file"), where=str(path))

    @classmethod
    def default(cls) -> "DetectionConfig":
        """`detection_cvpr_2019`, the configuration of every published nuScenes detection result."""
        from polarbevdet.resources import load_resource_json

        return cls.from_dict(load_resource_json("detection_cvpr_2019.json"), where="detection_cvpr_2019.json")
