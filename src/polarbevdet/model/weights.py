"""Loading a state dict into a model with a one-line error that names the first mismatching keys and shapes.

`load_state_dict(strict=True)` reports every mismatch in a multi-line message that a one-line error would cut
mid-sentence; `state_dict_mismatch` compares the key sets and shapes first and says, in one line, how many keys
are missing, unexpected or of another shape, with the first few of each.
"""

from __future__ import annotations

from typing import Mapping

import torch
from torch import nn

from polarbevdet.errors import UserError

SHOWN = 3  # keys named per kind of mismatch


def _shape(t) -> str:
    return "[" + ", ".join(str(int(d)) for d in getattr(t, "shape", ())) + "]"


def state_dict_mismatch(expected: Mapping[str, torch.Tensor], given: Mapping[str, torch.Tensor]) -> str | None:
    """One line describing how `given` differs from `expected` (key sets and tensor shapes); None when it fits."""
    missing = [k for k in expected if k not in given]
    unexpected = [k for k in given if k not in expected]
    shapes = [k for k in expected if k in given and tuple(getattr(given[k], "shape", ())) != tuple(expected[k].shape)]
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing key(s) ({', '.join(missing[:SHOWN])}{', ...' if len(missing) > SHOWN else ''})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected key(s) ({', '.join(unexpected[:SHOWN])}"
                     f"{', ...' if len(unexpected) > SHOWN else ''})")
    if shapes:
        shown = ", ".join(f"{k}: {_shape(given[k])} here, {_shape(expected[k])} in the model" for k in shapes[:SHOWN])
        parts.append(f"{len(shapes)} of another shape ({shown}{', ...' if len(shapes) > SHOWN else ''})")
    return "; ".join(parts) if parts else None


def load_weights(model: nn.Module, state: Mapping[str, torch.Tensor], *, source: str) -> None:
    """`model.load_state_dict(state, strict=True)`, or a one-line UserError naming `source` and the mismatches."""
    if not isinstance(state, Mapping):
        raise UserError(f"{source}: holds no state dict of weights (got {type(state).__name__})")
    diff = state_dict_mismatch(model.state_dict(), state)
    if diff:
        raise UserError(f"{source}: the weights do not fit this model: {diff}")
    try:
        model.load_state_dict(state, strict=True)
    except (RuntimeError, ValueError) as exc:  # e.g. a dtype that cannot be copied: keep its first line whole
        raise UserError(f"{source}: the weights do not load into this model ({str(exc).strip().splitlines()[0]})") \
            from None
