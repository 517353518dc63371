"""Load the results file in a forked child process while the parent loads the ground truth.

Parsing a val submission (hundreds of MB of JSON, tens of millions of Python objects) is the largest cost of
an evaluation and is independent of the GT: a child parses and validates it (`results.load_results`) and
sends back only the numpy arrays, while the parent reads the tables. The child then exits with `os._exit`,
so the millions of parsed objects are never freed one by one. Without `os.fork` (Windows), with
`POLARBEV_EVAL_FORK=0`, or in a process that has imported torch, everything runs in-process; the result is
identical.

Wire format: `polarbevdet.utils.forked.send_message` (a JSON header with status, meta, tokens, warnings or
the error; the box arrays raw). No pickle.
"""

from __future__ import annotations

import os
import traceback
from typing import Any, Callable, Sequence

from polarbevdet.errors import UserError
from polarbevdet.eval.boxes import BoxArrays
from polarbevdet.eval.results import Predictions, ResultsValidationError, load_results
from polarbevdet.utils.forked import fork_allowed, kill_child, receive_message, send_message, spawn

_FIELDS = ("sample", "label", "translation", "size", "rotation", "velocity", "attribute", "score", "num_pts")


def fork_enabled() -> bool:
    """Fork by default, except without `os.fork`, with POLARBEV_EVAL_FORK=0, or once torch is imported."""
    return fork_allowed("POLARBEV_EVAL_FORK")


def _child(w: int, load: Callable[[], Predictions]) -> None:
    try:
        header: dict[str, Any]
        columns: dict[str, Any] = {}
        try:
            pred = load()
            header = {"meta": pred.meta, "sample_tokens": list(pred.sample_tokens), "warnings": pred.warnings}
            columns = {f: getattr(pred.boxes, f) for f in _FIELDS}
        except ResultsValidationError as exc:
            header = {"error": {"kind": "validation", "path": exc.path, "violations": exc.violations,
                                "total": exc.total}}
        except UserError as exc:
            header = {"error": {"kind": "user", "message": str(exc)}}
        except BaseException:  # a bug: hand the traceback to the parent
            header = {"error": {"kind": "internal", "traceback": traceback.format_exc()}}
        with os.fdopen(w, "wb") as f:
            send_message(f, header=header, columns=columns)
    finally:
        os._exit(0)


def _decode(f) -> Predictions:
    header, arrays = receive_message(f, "results loader")
    if "error" in header:
        err = header["error"]
        if err["kind"] == "validation":
            raise ResultsValidationError(err["path"], err["violations"], err["total"])
        if err["kind"] == "user":
            raise UserError(err["message"])
        raise RuntimeError("results loader failed in the child process:\n" + err["traceback"])
    return Predictions(boxes=BoxArrays(**arrays), sample_tokens=tuple(header["sample_tokens"]),
                       meta=header["meta"], warnings=header["warnings"])


class ResultsLoader:
    """`load_results` started now, its `Predictions` (or its error) delivered by `result()`."""

    def __init__(self, path: str | os.PathLike, *, split_tokens: Sequence[str], known_tokens: Any, predefined: bool,
                 max_boxes_per_sample: int = 500, split_name: str = "", fork: bool | None = None,
                 foreign_hint: str | None = None) -> None:
        load = lambda: load_results(path, split_tokens=split_tokens, known_tokens=known_tokens,  # noqa: E731
                                    predefined=predefined, max_boxes_per_sample=max_boxes_per_sample,
                                    split_name=split_name, foreign_hint=foreign_hint)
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
