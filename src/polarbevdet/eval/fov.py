"""`--eval-fov`: score only the boxes inside a polar field of view, the region a partial-azimuth grid sees.

A `FieldOfView` is azimuth θ ∈ [θ0, θ1) and radius r_min ≤ r < r_max about a pole in each sample's **key ego
frame** (x forward, y left, the ego pose of the key-frame LIDAR_TOP record, as the metric's range filter):
θ = atan2(y − p_y, x − p_x), r = |xy − p|. The azimuth test is the polar grid's own (`PolarGrid.azimuth_offset`:
θ − θ0 folded into the 2π window centred on the range), so a box is inside exactly where the grid's columns are.

- `--eval-fov AZ0,AZ1,RMAX` (degrees, metres; `parse_eval_fov`): the pole is the ego origin;
- `--eval-fov grid`: the model's own grid (`grid_fov`): its azimuth range and [r_min, r_max), about the grid's
  pole in each sample, the BEV origin = the camera centre c of that sample (mean xy of the camera positions in
  the key ego frame, `data.align_camera_center`) or the ego origin without it.

`fov_mask` is applied to the GT **and** to the predictions, after (and beside) the devkit's range, point and
bike-rack filters (`eval.evaluate`): a box outside counts neither as a miss nor as a false positive. Without
`--eval-fov` nothing here runs and the metric is the devkit's, byte for byte. What was chosen and how many boxes
it dropped is stated in metrics_summary.json (`meta.eval_fov`) and in the printed report (`describe`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np

from polarbevdet.errors import UserError
from polarbevdet.eval.boxes import BoxArrays, rotation_matrices
from polarbevdet.geometry.grids import PolarGrid, check_azimuth_range

GRID = "grid"  # --eval-fov grid: the checkpoint's (or export's) own grid
SPEC_HELP = "AZ0,AZ1,RMAX (degrees, degrees, metres; e.g. -115.2,115.2,75) or 'grid' (the model's own grid)"


@dataclass(frozen=True)
class FieldOfView:
    """Azimuth [θ0, θ1) (radians) and radius [r_min, r_max) (m) about a pole in the key ego frame."""

    azimuth_min: float
    azimuth_max: float
    r_max: float
    r_min: float = 0.0
    # the pole (x, y) in the key ego frame, by sample token; samples not listed: `pole`
    pole: tuple[float, float] = (0.0, 0.0)
    sample_poles: Mapping[str, tuple[float, float]] | None = field(default=None, compare=False, repr=False)
    pole_text: str = "the ego origin"  # how the report names the pole
    source: str = "--eval-fov"  # where the field of view came from (the option, or the checkpoint's grid)

    def __post_init__(self) -> None:
        why = check_azimuth_range(self.azimuth_min, self.azimuth_max)
        if why is not None:
            raise UserError(f"eval field of view: {why}")
        if not (math.isfinite(self.r_max) and 0.0 <= self.r_min < self.r_max):
            raise UserError(f"eval field of view: need 0 <= r_min < r_max, got r_min={self.r_min} r_max={self.r_max}")

    @property
    def grid(self) -> PolarGrid:
        """A one-cell polar grid with these bounds: its azimuth rule decides what is inside."""
        return PolarGrid(n_azimuth=1, n_radius=1, r_min=self.r_min, r_max=self.r_max, theta_min=self.azimuth_min,
                         theta_max=self.azimuth_max)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """xy (N, 2) relative to the pole (key ego axes) -> (N,) bool inside (NaN: outside)."""
        xy = np.asarray(xy, dtype=np.float64)
        g = self.grid
        theta, r = g.to_polar(xy)
        with np.errstate(invalid="ignore"):
            inside = (r >= self.r_min) & (r < self.r_max)
            if not g.periodic:
                rel = g.azimuth_offset(theta)
                inside &= (rel >= 0) & (rel < g.azimuth_span)
        return inside

    def poles(self, sample_tokens: Iterable[str]) -> np.ndarray:
        """(S, 2) pole of every sample, in the order of `sample_tokens`."""
        own = self.sample_poles or {}
        return np.array([own.get(t, self.pole) for t in sample_tokens], dtype=np.float64).reshape(-1, 2)

    def describe(self) -> dict[str, Any]:
        """What metrics_summary.json's `meta.eval_fov` states (degrees and metres)."""
        return {"azimuth_deg": [_deg(self.azimuth_min), _deg(self.azimuth_max)], "r_min": self.r_min,
                "r_max": self.r_max, "pole": self.pole_text, "source": self.source}

    def text(self) -> str:
        """One line for the printed report."""
        return fov_text(self.describe())


def _deg(rad: float) -> float:
    return round(math.degrees(rad), 9)


def fov_text(meta: Mapping[str, Any]) -> str:
    """metrics_summary.json's `meta.eval_fov` as one line: the region, and the boxes it dropped when counted."""
    a0, a1 = meta["azimuth_deg"]
    az = "all azimuths" if a1 - a0 >= 360.0 - 1e-6 else f"azimuth [{a0:g}°, {a1:g}°)"
    r = f"{meta['r_min']:g} <= r < {meta['r_max']:g} m" if meta["r_min"] else f"r < {meta['r_max']:g} m"
    line = f"{az}, {r} about {meta['pole']} ({meta['source']})"
    if "pred_outside" in meta:
        line += (f"; outside it {meta['gt_outside']} GT and {meta['pred_outside']} predictions were dropped, "
                 f"{meta['gt_inside']} GT and {meta['pred_inside']} predictions scored")
    elif "gt_outside" in meta:
        line += f"; outside it {meta['gt_outside']} GT were dropped, {meta['gt_inside']} GT scored"
    return line


def parse_eval_fov(text: str, *, option: str = "--eval-fov") -> FieldOfView | str:
    """'AZ0,AZ1,RMAX' (degrees, degrees, metres) -> FieldOfView about the ego origin; 'grid' -> GRID."""
    s = str(text).strip()
    if s.lower() == GRID:
        return GRID
    parts = [p.strip() for p in s.split(",")]
    try:
        a0, a1, r_max = (float(p) for p in parts) if len(parts) == 3 else (None, None, None)
    except ValueError:
        a0 = None
    if a0 is None or not all(math.isfinite(v) for v in (a0, a1, r_max)):
        raise UserError(f"{option} {text!r}: expected {SPEC_HELP}")
    if not (-180.0 <= a0 < 180.0 and a0 < a1 <= a0 + 360.0) or r_max <= 0:
        raise UserError(f"{option} {text!r}: need -180 <= AZ0 < 180, AZ0 < AZ1 <= AZ0 + 360 (degrees) and RMAX > 0")
    t0, t1 = math.radians(a0), math.radians(a1)
    t0 = max(t0, -math.pi)  # radians(-180) is -π; never below it by rounding
    if a1 - a0 == 360.0:
        t1 = t0 + 2.0 * math.pi  # exactly a full turn
    return FieldOfView(azimuth_min=t0, azimuth_max=min(t1, t0 + 2.0 * math.pi), r_max=r_max,
                       source=f"{option} {s}")


def grid_fov(grid, *, sample_poles: Mapping[str, tuple[float, float]] | None = None, camera_centre: bool = False,
             source: str = "the model's grid") -> FieldOfView:
    """The field of view of a model's polar grid: its azimuth range and [r_min, r_max) about its pole (the camera
    centre of each sample in `sample_poles` with `camera_centre`, else the ego origin)."""
    if not isinstance(grid, PolarGrid):
        raise UserError(f"--eval-fov grid: {source} is {getattr(grid, 'kind', type(grid).__name__)}, not polar (no "
                        f"azimuth range); give the field of view as AZ0,AZ1,RMAX")
    return FieldOfView(azimuth_min=grid.theta_min, azimuth_max=grid.theta_max, r_min=grid.r_min, r_max=grid.r_max,
                       sample_poles=dict(sample_poles) if camera_centre and sample_poles else None,
                       pole_text="each sample's camera centre (the grid's BEV origin)" if camera_centre
                       else "the ego origin (the grid's BEV origin)", source=source)


def resolve_eval_fov(spec, *, grid, camera_centre: bool, records, source: str) -> FieldOfView | None:
    """`--eval-fov` as parsed (`parse_eval_fov`: None, a FieldOfView, or GRID) -> the FieldOfView to score with;
    GRID = `grid_fov` of the model's grid, its pole the camera centre of each record with `camera_centre`."""
    if spec is None or isinstance(spec, FieldOfView):
        return spec
    if spec != GRID:
        raise ValueError(f"eval_fov: expected None, a FieldOfView or {GRID!r}, got {spec!r}")
    poles = camera_centre_poles(records) if camera_centre and isinstance(grid, PolarGrid) else None
    return grid_fov(grid, sample_poles=poles, camera_centre=camera_centre, source=source)


def camera_centre_poles(records) -> dict[str, tuple[float, float]]:
    """Sample token -> the camera centre c (x, y) of that sample in its key ego frame: the BEV origin of a model with
    `data.align_camera_center` (`data.loading.augment.camera_center`, as `data.loading.dataset.bev_frame`)."""
    from polarbevdet.data.loading.augment import camera_center

    out = {}
    for rec in records:
        c = camera_center(np.stack([cam.keyego_T_cam(rec.global_T_ego) for cam in rec.cameras]))
        out[rec.token] = (float(c[0]), float(c[1]))
    return out


def fov_mask(boxes: BoxArrays, fov: FieldOfView, *, ego_translation: np.ndarray, ego_rotation: np.ndarray,
             sample_tokens: list[str]) -> np.ndarray:
    """(N,) bool: the box centre lies inside `fov` in its sample's key ego frame.

    ego_translation (S, 3), ego_rotation (S, 4) (w, x, y, z): the global ego pose of each evaluated sample."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    rot = rotation_matrices(np.asarray(ego_rotation, dtype=np.float64))  # S, 3, 3  global_R_ego
    d = boxes.translation - ego_translation[boxes.sample]  # N, 3  global offsets
    ego = np.einsum("nji,nj->ni", rot[boxes.sample], d)  # N, 3  R^T d: the centre in the key ego frame
    poles = fov.poles(sample_tokens)  # S, 2
    return fov.contains(ego[:, :2] - poles[boxes.sample])
