"""User-facing errors.

A `UserError` is bad input (a file, field or token that is not what was expected). The CLI prints its
message as one line and exits with status 2, without a traceback. Library code raises it with a message
that names the file, table, token or field and what was expected.
"""

from __future__ import annotations


_WORKER_PREFIX = "Caught UserError in DataLoader worker"
_WORKER_TAIL = "UserError: "


class UserError(Exception):
    """Bad input from the user; the message is a complete, one-line explanation.

    A UserError raised in a torch DataLoader worker (a truncated image, a short LiDAR file) reaches the main
    process re-built from the worker's whole formatted traceback (`torch._utils.ExceptionWrapper.reraise`);
    that text is reduced here to the worker's own message, so the one line is the same with or without
    workers."""

    exit_code = 2

    def __init__(self, message: str) -> None:
        text = str(message)
        if text.startswith(_WORKER_PREFIX) and _WORKER_TAIL in text:
            text = text.rsplit(_WORKER_TAIL, 1)[1]
        super().__init__(" ".join(text.split()))  # always one line
