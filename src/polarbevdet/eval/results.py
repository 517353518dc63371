"""Load and validate a nuScenes detection results file (spec `nuscenes_detection_eval.md` §3).

    {"meta": {...}, "results": {"<sample_token>": [<box>, ...], ...}}

The file is read strictly (`polarbevdet.utils.strict_json`: no repeated key anywhere, bounded nesting) and every
rule (`results_rules`: the type and value of every field at every level, `meta` an object whose submission
flags are booleans) is checked before any work; each violation is one line naming its place
(`results['<token>'][3]['size'][1]: expected a number, got "x"`), see `ResultsValidationError.violations`.

Per sample at most `max_boxes_per_sample` boxes. Sample tokens: a split sample missing from `results` and a
token the dataset does not know are errors; a known sample outside the split is ignored with one warning.
An empty submission (no boxes at all) is valid.

Speed (`results_fast`): msgspec decodes a well-formed file into typed structs and numpy checks the values;
anything else is parsed into dicts and checked with set-of-types passes; only a file that breaks a rule goes
through the slow per-box pass that names every violation.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Sequence

from polarbevdet.errors import UserError
from polarbevdet.eval import results_fast
from polarbevdet.eval.boxes import BoxArrays
from polarbevdet.eval.results_rules import MAX_VIOLATIONS_LISTED, all_violations, box_violations, meta_violations
from polarbevdet.utils import strict_json

__all__ = ["MAX_VIOLATIONS_LISTED", "Predictions", "ResultsValidationError", "box_violations", "load_results",
           "parse_results_json"]
_FORMAT = '{"meta": {...}, "results": {sample_token: [boxes]}}'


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


_BINARY_SIGNATURES = ((b"PK\x03\x04", "a PyTorch checkpoint or another zip file; a polarbev checkpoint is scored with "
                                      "--checkpoint"),
                      (b"\x80", "a pickle (an mmcv / PyTorch checkpoint); polarbev checkpoints are scored with "
                               "--checkpoint, the authors' .pth files after polarbev convert-official"),
                      (b"\x93NUMPY", "a numpy array file"))


def check_results_file_kind(path: str | os.PathLike, *, option: str = "--results") -> None:
    """A one-line error when `path` is plainly not a JSON text (a checkpoint, a pickle, an npz/npy file)."""
    with open(path, "rb") as f:
        head = f.read(8)
    for signature, what in _BINARY_SIGNATURES:
        if head.startswith(signature):
            raise UserError(f"{option} {path}: not a results JSON file (looks like {what})")


def parse_results_json(path: str | os.PathLike) -> Any:
    """The parsed document of a results file, read strictly (repeated keys, nesting); values not validated."""
    return strict_json.load(path, what="results file")


def _document(data: bytes, source: str) -> tuple[Any, dict[str, Any]]:
    """(meta, results) of the file parsed as dicts, with the file-level rules and the repeated-key check."""
    doc = strict_json.parse(data, source=source)
    if type(doc) is not dict:
        raise UserError(f"{source}: expected a JSON object {_FORMAT}, got {strict_json.describe(doc)}")
    for key in ("results", "meta"):
        if key not in doc:
            raise UserError(f"{source}: no field '{key}' (the nuScenes submission format is {_FORMAT})")
    results = doc["results"]
    if type(results) is not dict:
        raise UserError(f"{source}: field 'results' must be an object {{sample_token: [boxes]}}, "
                        f"got {strict_json.describe(results)}")
    extra = {k: v for k, v in doc.items() if k != "results"}
    top_pairs, top_colons = strict_json.measure(extra, source=source)
    box_pairs, box_colons = results_fast.dict_pairs(results, source=source)
    strict_json.check_unique_keys(data, pairs=1 + top_pairs + box_pairs, source=source,
                                  inner_colons=lambda: top_colons + box_colons + results_fast.dict_colons(results))
    return doc["meta"], results


def load_results(
    path: str | os.PathLike,
    *,
    split_tokens: Sequence[str],
    known_tokens: set[str] | dict[str, Any],
    predefined: bool,
    max_boxes_per_sample: int = 500,
    split_name: str = "",
    scope: str | None = None,
    foreign_hint: str | None = None,
) -> Predictions:
    """Validate `path` against the evaluated samples and return its boxes in the devkit's tie order.

    `split_tokens`: the evaluated samples (sample-table order). `known_tokens`: every sample token of the
    dataset. `predefined`: the devkit's predefined-split path (boxes follow the file's key order; otherwise
    the sample-table order). `scope`: what messages call the evaluated samples (default "split 'NAME'").
    `foreign_hint`: the dataroot was not given (e.g. "the default dataroot D (V)"): when no sample token of the file
    is a sample of it, one line says so and names --dataroot, instead of a violation per token.
    """
    path = str(path)
    source = f"results file {path}"
    data = strict_json.read_bytes(path, what="results file")
    typed = results_fast.decode_typed(data)
    if typed is not None:  # well-formed: the key count must match the text (no repeated key, no unknown field)
        meta, results = typed.meta, typed.results
        meta_pairs, _ = strict_json.measure(meta, source=source, root=("meta",), depth0=1)
        if strict_json.count_colons(data) != 2 + meta_pairs + results_fast.typed_pairs(results):
            typed = None
    if typed is None:
        meta, results = _document(data, source)
    problems = meta_violations(meta)
    if problems:
        raise ResultsValidationError(path, problems)

    in_split = set(split_tokens)
    violations: list[str] = []
    unknown = [t for t in results if t not in known_tokens]
    if foreign_hint and unknown and len(unknown) == len(results):
        raise UserError(f"--results {path}: its sample tokens (e.g. {unknown[0]!r}) are not samples of {foreign_hint}; "
                        "pass the dataroot the results were made on with --dataroot")
    violations += [f"{source}: sample {t!r} is not in the sample table of the dataset" for t in unknown]
    missing = [t for t in split_tokens if t not in results]
    label = scope or (f"split {split_name!r}" if split_name else "the split")
    violations += [f"{source}: sample {t} of {label} has no entry in 'results' "
                   "(give it an empty list if there are no detections)" for t in missing]
    if violations:
        raise ResultsValidationError(path, violations[:MAX_VIOLATIONS_LISTED], len(violations))
    outside = [t for t in results if t not in in_split]
    warnings = []
    if outside:
        warnings.append(f"{source}: {len(outside)} sample(s) outside {label} ignored "
                        f"(e.g. {', '.join(outside[:2])})")
    tokens = tuple(t for t in results if t in in_split) if predefined else tuple(split_tokens)
    lists = [results[t] for t in tokens]
    columns = results_fast.typed_columns(lists) if typed is not None else results_fast.dict_columns(lists)
    boxes = results_fast.box_arrays(tokens, columns, max_boxes_per_sample) if columns is not None else None
    if boxes is None:
        if typed is not None:  # the slow path names violations on the plain parse
            _, results = _document(data, source)
            lists = [results[t] for t in tokens]
        suspects = [k for k, (t, b) in enumerate(zip(tokens, lists))  # cheap per-sample checks first
                    if not results_fast.sample_ok(t, b, max_boxes_per_sample)]
        listed, total = all_violations([tokens[k] for k in suspects], [lists[k] for k in suspects],
                                       max_boxes_per_sample)
        if not listed:  # pragma: no cover - the fast path only fails on a rule the slow path names
            listed, total = [f"{source}: malformed results"], 1
        raise ResultsValidationError(path, listed, total)
    return Predictions(boxes=boxes, sample_tokens=tokens, meta=meta, warnings=warnings)
