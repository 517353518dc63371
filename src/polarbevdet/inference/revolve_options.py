"""The options of the revolving test, shared by `polarbev eval --revolve` and `polarbev revolve-test` (no torch:
`eval --results` never imports it). What the modes mean: `polarbevdet.inference.revolve`."""

from __future__ import annotations

REVOLVE_MODES: tuple[str, ...] = ("rig", "slots")


def check_revolve_options(*, revolve: bool, step: int | None, mode: str | None) -> tuple[int, str]:
    """(revolve step, mode) of `eval --revolve [--revolve-step K] [--revolve-mode M]`, by the rule `revolve-test`
    uses: K >= 1 (K = 0 would silently score the original view), a mode of `REVOLVE_MODES`; either option without
    --revolve is a one-line error. Step 0 means no revolve."""
    from polarbevdet.errors import UserError

    if not revolve:
        for flag, value in (("--revolve-step", step), ("--revolve-mode", mode)):
            if value is not None:
                raise UserError(f"{flag} needs --revolve (without it the original view is scored)")
        return 0, "rig"
    step = 1 if step is None else int(step)
    mode = "rig" if mode is None else mode
    if step < 1:
        raise UserError(f"--revolve-step {step}: expected a number of camera slots >= 1")
    if mode not in REVOLVE_MODES:
        raise UserError(f"--revolve-mode {mode}: expected one of {', '.join(REVOLVE_MODES)}")
    return step, mode
