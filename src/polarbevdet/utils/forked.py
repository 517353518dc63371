"""Shared plumbing for work done in a forked child that streams numpy bytes back through a pipe.

Used by the metric (the results file is parsed while the tables load) and by `prepare-data` (the
`sample_annotation` columns are built while the other tables load). Never pickle: callers send raw
array bytes and JSON headers.
"""

from __future__ import annotations

import os
import signal
import sys
import warnings
from typing import Callable


def fork_allowed(env_var: str) -> bool:
    """True unless there is no `os.fork`, `env_var` is "0", or torch is imported (a process with CUDA /
    OpenMP state is not forked)."""
    if not hasattr(os, "fork") or os.environ.get(env_var, "1").strip() == "0":
        return False
    return "torch" not in sys.modules


def spawn(child: Callable[[int], None]) -> tuple[int, int]:
    """Fork; the child runs `child(write_fd)` (which must end with `os._exit`). Returns (pid, read_fd)."""
    r, w = os.pipe()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # Python >= 3.12: fork with threads
        pid = os.fork()
    if pid == 0:  # pragma: no cover - runs in the child
        os.close(r)
        child(w)
        os._exit(1)  # not reached: `child` exits itself
    os.close(w)
    return pid, r


def read_exact(f, n: int, what: str) -> bytearray:
    """Exactly `n` bytes from the pipe `f`; `what` names the child for the error if it ended early."""
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = f.readinto(view[got:])
        if not k:
            raise RuntimeError(f"{what}: the child process ended early")
        got += k
    return buf


def kill_child(pid: int, read_fd: int) -> None:
    """Stop a child that is no longer needed, reap it and close our end of its pipe."""
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    os.waitpid(pid, 0)
    os.close(read_fd)
