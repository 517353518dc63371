"""The optional `deploy` extra (onnx, onnxruntime): imported on demand, a one-line error when it is missing."""

from __future__ import annotations

import importlib
from types import ModuleType

from polarbevdet.errors import UserError

INSTALL_HINT = 'pip install "polarbevdet[deploy]" (from a clone: pip install -e ".[deploy]")'


def require(module: str, *, command: str) -> ModuleType:
    """Import `module` (onnx, onnxruntime) or raise a UserError naming `command` and the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise UserError(f"{command} needs {module}, part of the `deploy` extra ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else module}); install it with {INSTALL_HINT}") \
            from None
