"""Load and validate a nuScenes detection results file (spec `nuscenes_detection_eval.md` §3).

    {"meta": {...}, "results": {"<sample_token>": [<box>, ...], ...}}

Every rule is checked before any work, and each violation is reported as one line naming the sample token,
the box index and the field (`ResultsValidationError.violations`). The rules are the devkit's, made explicit:

| field | rule |
|---|---|
| `sample_token` | string, equal to the key it is listed under (the devkit matches by the field but measures the ego distance by the key) |
| `translation`, `size`, `rotation` | 3 / 3 / 4 finite numbers; sizes > 0; rotation not all zero |
| `velocity` | 2 numbers, each finite or NaN (NaN: that match's velocity error is ignored) |
| `detection_name` | one of the 10 detection classes |
| `attribute_name` | one of the 8 attribute names, or '' (not checked against the class, as the devkit) |
| `detection_score` | a finite number >= 0 (the devkit's default -1 for a missing score breaks its ordering assertion) |
| `num_pts` | optional integer (0 removes the box, as in the devkit's point filter) |
| `ego_translation` | optional, 3 finite numbers; ignored (recomputed) |

Per sample at most `max_boxes_per_sample` boxes. Sample tokens: a split sample missing from `results` and a
token the dataset does not know are errors; a known sample outside the split is ignored with one warning.
An empty submission (no boxes at all) is valid.

The fast path checks the whole file with a few C-level passes per field (`map(itemgetter)`,
`set(map(type, ...))`, `np.fromiter`); only when it finds a problem does the slow per-box pass run, to name
every violation.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from itertools import chain, repeat
from operator import itemgetter
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from polarbevdet.data.classes import ATTRIBUTES, CLASS_INDEX, DETECTION_CLASSES
from polarbevdet.errors import UserError
from polarbevdet.eval.boxes import NO_ATTRIBUTE, BoxArrays

try:
    import orjson as _orjson
except ImportError:  # pragma: no cover - depends on the environment
    _orjson = None

MAX_VIOLATIONS_LISTED = 50
_ATTR_INDEX = {name: i for i, name in enumerate(ATTRIBUTES)}
_ATTR_INDEX[""] = NO_ATTRIBUTE
_NUMBER_TYPES = {float, int}
_REQUIRED = ("sample_token", "translation", "size", "rotation", "velocity", "detection_name", "attribute_name",
             "detection_score")


class ResultsValidationError(UserError):
    """The results file breaks one or more rules; `violations` holds one line per violation."""

    def __init__(self, path: str, violations: list[str], total: int | None = None) -> None:
        self.path = path
        self.violations = list(violations)
        self.total = total if total is not None else len(violations)
        more = f" (and {self.total - 1} more)" if self.total > 1 else ""
        super().__init__(f"{violations[0]}{more}")

    def lines(self) -> list[str]:
        out = list(self.violations)
        if self.total > len(out):
            out.append(f"{self.path}: ... {self.total - len(out)} more violation(s) not listed")
        return out


@dataclass
class Predictions:
    boxes: BoxArrays  # all boxes of the evaluated samples, flattened in tie order (spec §1c)
    sample_tokens: tuple[str, ...]  # the evaluated samples in tie order; boxes.sample indexes this
    meta: Any  # the file's `meta`, copied into metrics_summary.json
    warnings: list[str] = field(default_factory=list)


def parse_results_json(path: str | os.PathLike) -> Any:
    """Parse with orjson when available; files with NaN/Infinity literals (which orjson rejects, and which
    Python's json writes for NaN velocities) go through the standard library."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"results file {p}: not found")
    data = p.read_bytes()
    if _orjson is not None:
        try:
            return _orjson.loads(data)
        except _orjson.JSONDecodeError:
            pass
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError) as exc:
        raise UserError(f"results file {p}: not valid JSON ({exc})") from None


# -- the per-box rules (slow path: names every violation) ---------------------------------------------------
def _is_number(v: Any) -> bool:
    return type(v) in _NUMBER_TYPES


def _finite(x: Any) -> bool:
    try:
        return math.isfinite(x)
    except OverflowError:  # an integer beyond float range
        return False


def _numbers(v: Any, n: int) -> bool:
    return type(v) is list and len(v) == n and all(_is_number(x) for x in v)


def _short(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def box_violations(token: str, i: int, box: Any) -> list[str]:
    """Every rule that box `i` of sample `token` breaks, one line each."""
    where = f"sample {token} box {i}"
    if type(box) is not dict:
        return [f"{where}: expected a JSON object, got {type(box).__name__}"]
    out = [f"{where}: field '{k}' missing" for k in _REQUIRED if k not in box]

    def bad(fieldname: str, expected: str) -> None:
        out.append(f"{where}: field '{fieldname}' = {_short(box[fieldname])}: expected {expected}")

    if "sample_token" in box and box["sample_token"] != token:
        bad("sample_token", f"the sample token it is listed under ({token})")
    for name, n in (("translation", 3), ("size", 3), ("rotation", 4)):
        if name in box:
            v = box[name]
            if not _numbers(v, n) or not all(_finite(x) for x in v):
                bad(name, f"a list of {n} finite numbers")
            elif name == "size" and not all(x > 0 for x in v):
                bad(name, "sizes (w, l, h) > 0")
            elif name == "rotation" and not any(x != 0 for x in v):
                bad(name, "a non-zero quaternion (w, x, y, z)")
    if "velocity" in box:
        v = box["velocity"]
        if not _numbers(v, 2) or not all(_finite(x) or x != x for x in v):  # x != x: NaN
            bad("velocity", "a list of 2 numbers (vx, vy), each finite or NaN")
    if "detection_name" in box and not (type(box["detection_name"]) is str and box["detection_name"] in CLASS_INDEX):
        bad("detection_name", f"one of {', '.join(DETECTION_CLASSES)}")
    if "attribute_name" in box and not (type(box["attribute_name"]) is str and box["attribute_name"] in _ATTR_INDEX):
        bad("attribute_name", f"'' or one of {', '.join(ATTRIBUTES)}")
    if "detection_score" in box:
        s = box["detection_score"]
        if not _is_number(s) or not _finite(s) or s < 0:
            bad("detection_score", "a finite number >= 0")
    if "num_pts" in box:
        v = box["num_pts"]
        if not (type(v) in _NUMBER_TYPES and _finite(v) and v == int(v) and abs(v) < 2 ** 53):
            bad("num_pts", "an integer")
    if "ego_translation" in box:
        v = box["ego_translation"]
        if not _numbers(v, 3) or not all(_finite(x) for x in v):
            bad("ego_translation", "a list of 3 finite numbers (or leave it out)")
    return out


def _all_violations(path: str, tokens: Sequence[str], lists: Sequence[Any], max_boxes: int) -> ResultsValidationError:
    violations: list[str] = []
    total = 0
    for tok, boxes in zip(tokens, lists):
        if type(boxes) is not list:
            found = [f"sample {tok}: expected a list of boxes, got {type(boxes).__name__}"]
        else:
            found = []
            if len(boxes) > max_boxes:
                found.append(f"sample {tok}: {len(boxes)} boxes; at most {max_boxes} per sample are allowed")
            for i, b in enumerate(boxes):
                found.extend(box_violations(tok, i, b))
        total += len(found)
        room = MAX_VIOLATIONS_LISTED - len(violations)
        violations.extend(found[:max(room, 0)])
    if not violations:  # pragma: no cover - the fast path only fails on a rule the slow path names
        violations = [f"{path}: malformed results"]
        total = 1
    return ResultsValidationError(path, violations, total)


# -- fast path ----------------------------------------------------------------------------------------------
def _rows(values: list[Any], n: int) -> np.ndarray | None:
    """`values` as an (N, n) float64 array if every entry is a list of n JSON numbers, else None."""
    if set(map(type, values)) != {list} or set(map(len, values)) != {n}:
        return None
    if not set(map(type, chain.from_iterable(values))) <= _NUMBER_TYPES:  # no str / bool / None / list
        return None
    try:
        return np.fromiter(chain.from_iterable(values), dtype=np.float64, count=n * len(values)).reshape(-1, n)
    except OverflowError:  # an integer beyond float range
        return None


def _boxes_fast(tokens: Sequence[str], lists: list[Any], max_boxes: int) -> BoxArrays | None:
    """All boxes as arrays, or None if any rule is broken (the caller then names the violations)."""
    if set(map(type, lists)) - {list}:
        return None
    counts = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
    if counts.size and counts.max() > max_boxes:
        return None
    flat = list(chain.from_iterable(lists))
    n = len(flat)
    if n == 0:
        return BoxArrays.empty()
    if set(map(type, flat)) != {dict}:
        return None
    try:  # one C-level pass per field
        stoks, trans, size, rot, vel, names, attrs, scores = (list(map(itemgetter(k), flat)) for k in _REQUIRED)
    except KeyError:
        return None
    n_keys = sum(map(len, flat))
    trans, size, rot, vel = _rows(trans, 3), _rows(size, 3), _rows(rot, 4), _rows(vel, 2)
    if trans is None or size is None or rot is None or vel is None:
        return None
    if stoks != list(chain.from_iterable(map(repeat, tokens, counts.tolist()))):
        return None
    if not (np.isfinite(trans).all() and np.isfinite(size).all() and np.isfinite(rot).all()):
        return None
    if not (size > 0).all() or not (rot != 0).any(axis=1).all() or np.isinf(vel).any():
        return None
    if set(map(type, names)) != {str} or not set(names) <= CLASS_INDEX.keys():
        return None
    if set(map(type, attrs)) != {str} or not set(attrs) <= _ATTR_INDEX.keys():
        return None
    if not set(map(type, scores)) <= _NUMBER_TYPES:
        return None
    try:
        score = np.fromiter(scores, dtype=np.float64, count=n)
    except OverflowError:
        return None
    if not np.isfinite(score).all() or not (score >= 0).all():
        return None
    num_pts = np.full(n, -1, dtype=np.int64)
    # every box has the 8 required keys; only when some have more can num_pts / ego_translation be present
    has_optional = n_keys != len(_REQUIRED) * n and any(map(_has_optional, flat))
    if has_optional:
        given = [(i, b["num_pts"]) for i, b in enumerate(flat) if "num_pts" in b]
        if given:
            idx, vals = zip(*given)
            if not set(map(type, vals)) <= _NUMBER_TYPES:
                return None
            try:
                v = np.array(vals, dtype=np.float64)
            except OverflowError:
                return None
            if not np.isfinite(v).all() or not (v == np.trunc(v)).all() or not (np.abs(v) < 2 ** 53).all():
                return None
            num_pts[list(idx)] = v.astype(np.int64)
        egos = [b["ego_translation"] for b in flat if "ego_translation" in b]
        if egos:
            e = _rows(egos, 3)
            if e is None or not np.isfinite(e).all():
                return None
    return BoxArrays(
        sample=np.repeat(np.arange(len(lists), dtype=np.int64), counts),
        label=np.fromiter(map(CLASS_INDEX.__getitem__, names), dtype=np.int64, count=n),
        translation=trans, size=size, rotation=rot, velocity=vel,
        attribute=np.fromiter(map(_ATTR_INDEX.__getitem__, attrs), dtype=np.int64, count=n),
        score=score, num_pts=num_pts,
    )


def _has_optional(box: dict) -> bool:
    return "num_pts" in box or "ego_translation" in box


def load_results(
    path: str | os.PathLike,
    split_tokens: Sequence[str],
    known_tokens: set[str] | dict[str, Any],
    predefined: bool,
    max_boxes_per_sample: int = 500,
    split_name: str = "",
) -> Predictions:
    """Validate `path` against the evaluated samples and return its boxes in the devkit's tie order.

    `split_tokens`: the evaluated samples (sample-table order). `known_tokens`: every sample token of the
    dataset. `predefined`: the devkit's predefined-split path (boxes follow the file's key order; otherwise
    the sample-table order).
    """
    path = str(path)
    data = parse_results_json(path)
    if type(data) is not dict:
        raise UserError(f"results file {path}: expected a JSON object with 'meta' and 'results', "
                        f"got {type(data).__name__}")
    for key in ("results", "meta"):
        if key not in data:
            raise UserError(f"results file {path}: no field '{key}' (the nuScenes submission format is "
                            "{\"meta\": {...}, \"results\": {sample_token: [boxes]}})")
    results = data["results"]
    if type(results) is not dict:
        raise UserError(f"results file {path}: field 'results' must be an object {{sample_token: [boxes]}}, "
                        f"got {type(results).__name__}")
    in_split = set(split_tokens)
    violations: list[str] = []
    unknown = [t for t in results if t not in known_tokens]
    violations += [f"results file {path}: sample {t!r} is not in the sample table of the dataset" for t in unknown]
    missing = [t for t in split_tokens if t not in results]
    label = f"split {split_name!r}" if split_name else "the split"
    violations += [f"results file {path}: sample {t} of {label} has no entry in 'results' "
                   "(give it an empty list if there are no detections)" for t in missing]
    if violations:
        raise ResultsValidationError(path, violations[:MAX_VIOLATIONS_LISTED], len(violations))
    outside = [t for t in results if t not in in_split]
    warnings = []
    if outside:
        warnings.append(f"results file {path}: {len(outside)} sample(s) outside {label} ignored "
                        f"(e.g. {', '.join(outside[:2])})")
    tokens = tuple(t for t in results if t in in_split) if predefined else tuple(split_tokens)
    lists = [results[t] for t in tokens]
    boxes = _boxes_fast(tokens, lists, max_boxes_per_sample)
    if boxes is None:
        raise _all_violations(path, tokens, lists, max_boxes_per_sample)
    return Predictions(boxes=boxes, sample_tokens=tokens, meta=data["meta"], warnings=warnings)
