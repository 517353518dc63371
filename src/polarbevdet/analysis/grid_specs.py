"""Which BEV grids an analysis compares: `--grid` spec strings and model presets -> named grids.

Spec syntax (also in `polarbev grid-density --help` and docs/analysis.md):

    polar:<N_θ>x<N_r>:<r_max>              azimuth bins x radius bins over [0, r_max) m
    polar:<N_θ>x<N_r>:<r_min>-<r_max>      ... over [r_min, r_max) m           e.g. polar:256x64:0-51.2
    polar:<N_θ>x<N_r>:<r_min>-<r_max>:<az0>,<az1>   ... over the azimuths [az0, az1) in degrees (0 ahead,
                                           counter-clockwise; default the full turn -180,180; the numbers of
                                           `eval --eval-fov`)               e.g. polar:256x96:0-75:-115.2,115.2
    cartesian:<N_x>x<N_y>:<h>              the square [-h, h)² m                 e.g. cartesian:128x128:51.2
    cartesian:<N_x>x<N_y>:<x0>,<x1>,<y0>,<y1>   the rectangle [x0, x1) x [y0, y1) m

The default comparison is the paper's (section "Polar vs. Cartesian at different distances"): the LSS
Cartesian 128 x 128 grid over ±51.2 m against the polar 256 x 64 grid over 0-51.2 m, the same number of cells.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Sequence

from polarbevdet.errors import UserError
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid

DEFAULT_SPECS = ("cartesian:128x128:51.2", "polar:256x64:0-51.2")
SPEC_HELP = ("polar:NTxNR:RMAX | polar:NTxNR:RMIN-RMAX | polar:NTxNR:RMIN-RMAX:AZ0,AZ1 (degrees) | "
             "cartesian:NXxNY:H (square ±H) | cartesian:NXxNY:X0,X1,Y0,Y1 (metres)")

_NUM = r"[0-9]+(?:\.[0-9]*)?(?:[eE][+-]?[0-9]+)?"
_SNUM = r"[+-]?" + _NUM
_POLAR = re.compile(rf"polar:([0-9]+)x([0-9]+):(?:({_NUM})-)?({_NUM})(?::({_SNUM}),({_SNUM}))?")
_CART = re.compile(rf"cartesian:([0-9]+)x([0-9]+):(?:({_SNUM}),({_SNUM}),({_SNUM}),({_SNUM})|({_NUM}))")


@dataclass(frozen=True)
class NamedGrid:
    name: str  # how tables and plots label it: the spec text or the preset name
    grid: PolarGrid | CartesianGrid

    @property
    def spec(self) -> str:
        return grid_spec(self.grid)


def _g(v: float) -> str:
    return f"{v:g}" if float(f"{v:g}") == v else repr(float(v))


def grid_spec(grid: PolarGrid | CartesianGrid) -> str:
    """The canonical spec text of a grid (parses back to the same grid, height range aside)."""
    if isinstance(grid, PolarGrid):
        text = f"polar:{grid.n_azimuth}x{grid.n_radius}:{_g(grid.r_min)}-{_g(grid.r_max)}"
        if grid.periodic and grid.theta_min == -math.pi:
            return text  # the default full turn: no azimuth part
        return text + ":" + ",".join(_g(round(math.degrees(t), 9)) for t in (grid.theta_min, grid.theta_max))
    if grid.x_min == grid.y_min == -grid.x_max == -grid.y_max:
        return f"cartesian:{grid.n_x}x{grid.n_y}:{_g(grid.x_max)}"
    return f"cartesian:{grid.n_x}x{grid.n_y}:" + ",".join(_g(v) for v in (grid.x_min, grid.x_max, grid.y_min, grid.y_max))


def _bad(text: str, why: str) -> UserError:
    return UserError(f"--grid {text!r}: {why}; expected {SPEC_HELP}, e.g. polar:256x64:0-51.2 or cartesian:128x128:51.2")


def _azimuth_range(text: str, az0: str | None, az1: str | None) -> tuple[float, float]:
    """The optional ':AZ0,AZ1' of a polar spec (degrees) -> (θ0, θ1) radians; the full turn without it."""
    if az0 is None:
        return (PolarGrid.theta_min, PolarGrid.theta_max)
    a0, a1 = float(az0), float(az1)
    if not (-180.0 <= a0 < 180.0 and a0 < a1 <= a0 + 360.0):
        raise _bad(text, "the azimuth range needs -180 <= AZ0 < 180 and AZ0 < AZ1 <= AZ0 + 360 (degrees)")
    t0 = max(math.radians(a0), -math.pi)
    return t0, (t0 + 2.0 * math.pi if a1 - a0 == 360.0 else min(math.radians(a1), t0 + 2.0 * math.pi))


def parse_grid_spec(text: str) -> NamedGrid:
    """'polar:256x64:0-51.2' / 'cartesian:128x128:51.2' / ... -> NamedGrid (module docstring for the syntax)."""
    s = text.strip().lower()
    if m := _POLAR.fullmatch(s):
        n_az, n_r = int(m.group(1)), int(m.group(2))
        r_min = float(m.group(3)) if m.group(3) is not None else 0.0
        r_max = float(m.group(4))
        if n_az < 1 or n_r < 1:
            raise _bad(text, "bin counts must be >= 1")
        if not (math.isfinite(r_max) and 0 <= r_min < r_max):
            raise _bad(text, "the radius range must satisfy 0 <= RMIN < RMAX")
        theta = _azimuth_range(text, m.group(5), m.group(6))
        grid: PolarGrid | CartesianGrid = PolarGrid(n_azimuth=n_az, n_radius=n_r, r_min=r_min, r_max=r_max,
                                                    theta_min=theta[0], theta_max=theta[1])
    elif m := _CART.fullmatch(s):
        n_x, n_y = int(m.group(1)), int(m.group(2))
        if m.group(7) is not None:
            h = float(m.group(7))
            x0, x1, y0, y1 = -h, h, -h, h
        else:
            x0, x1, y0, y1 = (float(m.group(i)) for i in range(3, 7))
        if n_x < 1 or n_y < 1:
            raise _bad(text, "cell counts must be >= 1")
        if not all(math.isfinite(v) for v in (x0, x1, y0, y1)) or not (x0 < x1 and y0 < y1):
            raise _bad(text, "the extent must be finite with X0 < X1 and Y0 < Y1 (H > 0)")
        grid = CartesianGrid(n_x=n_x, n_y=n_y, x_min=x0, x_max=x1, y_min=y0, y_max=y1)
    else:
        raise _bad(text, "does not parse")
    return NamedGrid(name=grid_spec(grid), grid=grid)


def preset_grid(name: str) -> NamedGrid:
    """The grid of model preset `name` (`polarbevdet.model.presets.get_preset(name).grid`)."""
    from polarbevdet.model.presets import get_preset

    try:
        cfg = get_preset(name)
    except UserError as exc:
        raise UserError(f"--preset: {exc}") from None
    return NamedGrid(name=name, grid=cfg.grid.build())


def select_grids(*, presets: Sequence[str] = (), specs: Sequence[str] = ()) -> list[NamedGrid]:
    """Presets first, then specs, in the given order; the paper's pair when both are empty. Names are unique."""
    grids = [preset_grid(p) for p in presets] + [parse_grid_spec(s) for s in specs]
    if not grids:
        grids = [parse_grid_spec(s) for s in DEFAULT_SPECS]
    seen: set[str] = set()
    for g in grids:
        if g.name in seen:
            raise UserError(f"grid {g.name!r} given twice (--preset / --grid): name each grid once")
        seen.add(g.name)
    return grids
