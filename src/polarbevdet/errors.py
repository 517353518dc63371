"""User-facing errors.

A `UserError` is bad input (a file, field or token that is not what was expected). The CLI prints its
message as one line and exits with status 2, without a traceback. Library code raises it with a message
that names the file, table, token or field and what was expected.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user; the message is a complete, one-line explanation."""

    exit_code = 2

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))  # always one line
