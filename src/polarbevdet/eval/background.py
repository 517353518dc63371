"""Load the results file in a forked child process while the parent loads the ground truth.

Parsing a val submission (hundreds of MB of JSON, tens of millions of Python objects) is the largest cost of
an evaluation and is independent of the GT: a child parses and validates it (`results.load_results`) and
sends back only the numpy arrays, while the parent reads the tables. The child then exits with `os._exit`,
so the millions of parsed objects are never freed one by one. Without `os.fork` (Windows), with
`POLARBEV_EVAL_FORK=0`, or in a process that has imported torch, everything runs in-process; the result is
identical.

Wire format on the pipe: an 8-byte length, a JSON header (status, meta, tokens, warnings, array dtypes and
shapes, or the error), then the raw array bytes. No pickle.
"""

from __future__ import annotations

import json
import os
import struct
import traceback
from typing import Any, Callable, Sequence

import numpy as np

from polarbevdet.errors import UserError
from polarbevdet.eval.boxes import BoxArrays
from polarbevdet.utils.forked import fork_allowed, kill_child, read_exact, spawn
from polarbevdet.eval.results import Predictions, ResultsValidationError, load_results

_FIELDS = ("sample", "label", "translation", "size", "rotation", "velocity", "attribute", "score", "num_pts")


def fork_enabled() -> bool:
    """Fork by default, except without `os.fork`, with POLARBEV_EVAL_FORK=0, or once torch is imported."""
    return fork_allowed("POLARBEV_EVAL_FORK")


def _encode(pred: Predictions | None, error: dict | None) -> tuple[bytes, list[np.ndarray]]:
    if error is not None:
        return json.dumps({"error": error}).encode(), []
    arrays = [np.ascontiguousarray(getattr(pred.boxes, f)) for f in _FIELDS]
    header = {"meta": pred.meta, "sample_tokens": list(pred.sample_tokens), "warnings": pred.warnings,
              "arrays": [[a.dtype.str, list(a.shape)] for a in arrays]}
    return json.dumps(header, allow_nan=True).encode(), arrays


def _child(w: int, load: Callable[[], Predictions]) -> None:
    try:
        try:
            pred, error = load(), None
        except ResultsValidationError as exc:
            pred, error = None, {"kind": "validation", "path": exc.path, "violations": exc.violations,
                                 "total": exc.total}
        except UserError as exc:
            pred, error = None, {"kind": "user", "message": str(exc)}
        except BaseException:  # a bug: hand the traceback to the parent
            pred, error = None, {"kind": "internal", "traceback": traceback.format_exc()}
        header, arrays = _encode(pred, error)
        with os.fdopen(w, "wb") as f:
            f.write(struct.pack("<Q", len(header)))
            f.write(header)
            for a in arrays:
                f.write(memoryview(a).cast("B") if a.size else b"")
    finally:
        os._exit(0)


def _read_exact(f, n: int) -> bytearray:
    return read_exact(f, n, "results loader")


def _decode(f) -> Predictions:
    (n,) = struct.unpack("<Q", _read_exact(f, 8))
    header = json.loads(bytes(_read_exact(f, n)))
    if "error" in header:
        err = header["error"]
        if err["kind"] == "validation":
            raise ResultsValidationError(err["path"], err["violations"], err["total"])
        if err["kind"] == "user":
            raise UserError(err["message"])
        raise RuntimeError("results loader failed in the child process:\n" + err["traceback"])
    arrays = {}
    for name, (dtype, shape) in zip(_FIELDS, header["arrays"]):
        dt = np.dtype(dtype)
        count = int(np.prod(shape)) if shape else 1
        arrays[name] = np.frombuffer(_read_exact(f, count * dt.itemsize), dtype=dt).reshape(shape)
    return Predictions(boxes=BoxArrays(**arrays), sample_tokens=tuple(header["sample_tokens"]),
                       meta=header["meta"], warnings=header["warnings"])


class ResultsLoader:
    """`load_results` started now, its `Predictions` (or its error) delivered by `result()`."""

    def __init__(self, path: str | os.PathLike, split_tokens: Sequence[str], known_tokens: Any, predefined: bool,
                 max_boxes_per_sample: int, split_name: str, fork: bool | None = None) -> None:
        load = lambda: load_results(path, split_tokens, known_tokens, predefined,  # noqa: E731
                                    max_boxes_per_sample, split_name=split_name)
        self._pid = None
        self._value: Predictions | None = None
        if not (fork_enabled() if fork is None else fork and hasattr(os, "fork")):
            self._value = load()  # errors surface right here, as without a child
            return
        self._pid, self._r = spawn(lambda w: _child(w, load))

    def result(self) -> Predictions:
        if self._pid is None:
            return self._value
        try:
            with os.fdopen(self._r, "rb") as f:
                return _decode(f)
        finally:
            os.waitpid(self._pid, 0)
            self._pid = None

    def cancel(self) -> None:
        """Stop the child (when the parent fails before it needs the predictions)."""
        if self._pid is not None:
            kill_child(self._pid, self._r)
            self._pid = None
