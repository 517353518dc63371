"""SIGINT (Ctrl-C) and SIGTERM (what cluster schedulers send before a kill) as clean, resumable stops.

Inside `StopSignals()` the first SIGINT or SIGTERM only records which signal came (`requested`); the training
loop finishes the optimiser step it is in, writes a checkpoint at that step and ends with
`polarbevdet.engine.step.TrainingInterrupted`, so no step is lost and `--resume` continues exactly there. A
second SIGINT while the step finishes raises KeyboardInterrupt at once (the user insists; the newest earlier
checkpoint stays valid, every write is atomic).
Outside training the CLI turns SIGTERM into the same clean exit as Ctrl-C (`terminate_as_interrupt`).

DataLoader workers ignore both signals (`ignore_stop_signals`, their `worker_init_fn`): Ctrl-C reaches the whole
foreground process group, and a worker that died of it would turn the clean stop into "DataLoader worker exited
unexpectedly"; the main process shuts its workers down itself.
"""

from __future__ import annotations

import contextlib
import os
import signal
from typing import Any, Iterator

EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}  # 128 + the signal number, as a shell reports it


class Terminated(KeyboardInterrupt):
    """SIGTERM outside a training loop: unwinds like Ctrl-C (staging folders removed), exit status 143."""

    exit_code = 143


class StopSignals:
    """Context manager: SIGINT / SIGTERM set `requested` (the signal's name) instead of stopping the process."""

    def __init__(self) -> None:
        self.requested: str | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum: int, frame) -> None:  # noqa: ARG002 - the signal module's signature
        name = signal.Signals(signum).name
        if self.requested == "SIGINT" and name == "SIGINT":
            raise KeyboardInterrupt  # Ctrl-C twice: stop now
        self.requested = self.requested or name

    def __enter__(self) -> "StopSignals":
        import threading

        if threading.current_thread() is threading.main_thread():  # handlers can only be set there
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()


def ignore_stop_signals(worker_id: int = 0) -> None:  # noqa: ARG001 - DataLoader's worker_init_fn signature
    """`worker_init_fn` of data-loading workers: the main process decides when they stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


_OWNER_PID: list[int] = []  # the process that installed `_raise_terminated` (forked children inherit the handler)


def _raise_terminated(signum: int, frame) -> None:  # noqa: ARG001
    if _OWNER_PID and os.getpid() != _OWNER_PID[-1]:  # a forked worker (multiprocessing.Pool.terminate sends SIGTERM):
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # die of it as before, silently
        os.kill(os.getpid(), signal.SIGTERM)
        return
    raise Terminated("SIGTERM")


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM unwinds the main thread like Ctrl-C (output folders' staging copies are removed)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _OWNER_PID.append(os.getpid())
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        _OWNER_PID.pop()
