"""The attribute of a detection from its motion: one rule for results files and for synthetic ground truth.

nuScenes attributes of the 10 detection classes (the names of `classes.ATTRIBUTES`):
- car, truck, bus, trailer, construction_vehicle: moving -> `vehicle.moving`; standing still -> `vehicle.parked`,
  or `vehicle.stopped` when the object is known to be stopped in traffic (`parked=False`); when that is unknown
  (`parked=None`: a detector's output) a bus is `vehicle.stopped` and any other vehicle `vehicle.parked`, as
  mmdetection3d's nuScenes export does;
- bicycle, motorcycle: `cycle.with_rider` / `cycle.without_rider` (`rider`; unknown -> whether it moves);
- pedestrian: `pedestrian.moving` / `pedestrian.standing`;
- traffic_cone, barrier (and anything else): '' (no attribute).
An object moves when its speed exceeds `MOVING_SPEED` (0.2 m/s; NaN counts as still).
"""

from __future__ import annotations

MOVING_SPEED = 0.2  # m/s
VEHICLES = frozenset({"car", "truck", "bus", "trailer", "construction_vehicle"})
CYCLES = frozenset({"bicycle", "motorcycle"})


def attribute_of(detection_name: str, *, moving: bool, parked: bool | None = None, rider: bool | None = None) -> str:
    """The attribute of an object of class `detection_name` (module docstring)."""
    if detection_name in VEHICLES:
        if moving:
            return "vehicle.moving"
        if parked is None:
            parked = detection_name != "bus"
        return "vehicle.parked" if parked else "vehicle.stopped"
    if detection_name in CYCLES:
        return "cycle.with_rider" if (moving if rider is None else rider) else "cycle.without_rider"
    if detection_name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    return ""


def attribute_for(detection_name: str, speed: float) -> str:
    """The attribute of a detection moving at `speed` m/s, nothing else known (results files)."""
    return attribute_of(detection_name, moving=speed > MOVING_SPEED)
