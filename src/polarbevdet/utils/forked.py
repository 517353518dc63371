"""Shared plumbing for work done in a forked child that streams numpy bytes back through a pipe.

Used by the metric (the results file is parsed while the tables load) and by `prepare-data` (the
`sample_annotation` columns are built while the other tables load). Never pickle: both speak the one wire
format of `send_message` / `receive_message` (a JSON header, raw array bytes, joined strings).
"""

from __future__ import annotations

import json
import mmap
import os
import signal
import struct
import sys
import warnings
from typing import Any, Callable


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


def kill_child(pid: int, read_fd: int | None) -> None:
    """Stop a child that is no longer needed, reap it and close our end of its pipe (None: already closed)."""
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    os.waitpid(pid, 0)
    if read_fd is not None:
        os.close(read_fd)


class SharedBuffer:
    """Anonymous shared memory, made before the fork: a child puts arrays in, the parent reads them in place
    (no copy through the pipe). Filled front to back by one writer; `put` returns None when it is full."""

    ALIGN = 64

    def __init__(self, size: int) -> None:
        self.mm = mmap.mmap(-1, max(int(size), self.ALIGN))  # MAP_SHARED | MAP_ANONYMOUS
        self.pos = 0

    def put(self, a) -> int | None:
        nbytes = a.nbytes
        if self.pos + nbytes > len(self.mm):
            return None
        offset = self.pos
        self.mm[offset:offset + nbytes] = memoryview(a).cast("B") if nbytes else b""
        self.pos = -(-(offset + nbytes) // self.ALIGN) * self.ALIGN
        return offset

    def view(self, offset: int, dtype: str, shape: list[int]):
        import numpy as np

        dt = np.dtype(dtype)
        count = int(np.prod(shape)) if shape else 1
        return np.frombuffer(self.mm, dtype=dt, count=count, offset=offset).reshape(shape)


# -- the one wire format of these pipes ---------------------------------------------------------------------
# An 8-byte little-endian length, a JSON header {"header": ..., "fields": [[name, kind, spec], ...]}, then each
# field's bytes: an array raw ("a", spec = [dtype, shape]) or, with a `SharedBuffer`, only where it lies there
# ("m", spec = [dtype, shape, offset]); a list of strings newline-joined UTF-8 ("s", spec = [bytes, count]) or,
# when a string holds a newline, as a JSON list ("j", spec = bytes). No pickle.
def send_message(f, *, header: Any = None, columns: dict[str, Any] | None = None,
                 shared: SharedBuffer | None = None) -> None:
    """Write one message (a JSON-able `header` and named numpy arrays / string lists) to the pipe file `f`;
    arrays go into `shared` where it has room."""
    import numpy as np

    fields: list[list] = []
    payloads: list[Any] = []
    for name, v in (columns or {}).items():
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v)
            offset = shared.put(a) if shared is not None else None
            if offset is not None:
                fields.append([name, "m", [a.dtype.str, list(a.shape), offset]])
                continue
            fields.append([name, "a", [a.dtype.str, list(a.shape)]])
            payloads.append(memoryview(a).cast("B") if a.size else b"")
            continue
        text = "\n".join(v).encode()
        if text.count(b"\n") == max(len(v) - 1, 0):
            fields.append([name, "s", [len(text), len(v)]])
        else:  # a string with a newline: the exact (slower) form
            text = json.dumps(list(v)).encode()
            fields.append([name, "j", len(text)])
        payloads.append(text)
    head = json.dumps({"header": header, "fields": fields}, allow_nan=True).encode()
    f.write(struct.pack("<Q", len(head)) + head)
    for p in payloads:
        f.write(p)


def receive_message(f, what: str, shared: SharedBuffer | None = None) -> tuple[Any, dict[str, Any]]:
    """(header, columns) of one `send_message` message from the pipe file `f`; `what` names the child. Arrays in
    `shared` are read-only views into it."""
    import numpy as np

    (n,) = struct.unpack("<Q", read_exact(f, 8, what))
    head = json.loads(bytes(read_exact(f, n, what)))
    out: dict[str, Any] = {}
    for name, kind, spec in head["fields"]:
        if kind == "a":
            dt = np.dtype(spec[0])
            count = int(np.prod(spec[1])) if spec[1] else 1
            out[name] = np.frombuffer(read_exact(f, count * dt.itemsize, what), dtype=dt).reshape(spec[1])
        elif kind == "m":
            out[name] = shared.view(spec[2], spec[0], spec[1])
        elif kind == "s":
            out[name] = read_exact(f, spec[0], what).decode().split("\n") if spec[1] else []
        else:
            out[name] = json.loads(bytes(read_exact(f, spec, what)))
    return head["header"], out
