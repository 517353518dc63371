"""The one attribute-from-motion rule (data/nuscenes/attributes.py), used by the results export and the synthetic GT."""

from __future__ import annotations

import math

import pytest

from polarbevdet.data.nuscenes.attributes import MOVING_SPEED, attribute_for, attribute_of
from polarbevdet.data.classes import ATTRIBUTE_SET, DETECTION_CLASSES

TABLE = {  # class: (moving, still) when only the speed is known
    "car": ("vehicle.moving", "vehicle.parked"), "truck": ("vehicle.moving", "vehicle.parked"),
    "bus": ("vehicle.moving", "vehicle.stopped"), "trailer": ("vehicle.moving", "vehicle.parked"),
    "construction_vehicle": ("vehicle.moving", "vehicle.parked"),
    "pedestrian": ("pedestrian.moving", "pedestrian.standing"),
    "motorcycle": ("cycle.with_rider", "cycle.without_rider"), "bicycle": ("cycle.with_rider", "cycle.without_rider"),
    "traffic_cone": ("", ""), "barrier": ("", ""),
}


@pytest.mark.parametrize("name", DETECTION_CLASSES)
def test_speed_rule(name):
    moving, still = TABLE[name]
    assert attribute_for(name, MOVING_SPEED + 0.01) == moving
    assert attribute_for(name, MOVING_SPEED) == still and attribute_for(name, math.nan) == still
    assert {moving, still} <= ATTRIBUTE_SET | {""}


def test_known_parking_and_riders_override_the_defaults():
    assert attribute_of("bus", moving=False, parked=True) == "vehicle.parked"
    assert attribute_of("car", moving=False, parked=False) == "vehicle.stopped"
    assert attribute_of("car", moving=True, parked=True) == "vehicle.moving"
    assert attribute_of("bicycle", moving=True, rider=False) == "cycle.without_rider"
    assert attribute_of("motorcycle", moving=False, rider=True) == "cycle.with_rider"
    assert attribute_of("animal", moving=True) == ""


def test_results_export_and_synthetic_world_use_this_rule():
    from polarbevdet.inference import results
    from polarbevdet.synthetic import world

    assert results.attribute_for is attribute_for and results.MOVING_SPEED == MOVING_SPEED
    cfg = world.SyntheticConfig(seed=1, scenes=1, samples_per_scene=4, objects_per_scene=60, tables_only=True)
    w = world.build_scene(cfg, 0, geometry=False)
    moving, still = w.attributes
    for a, m, s in zip(w.actors, moving, still):
        det = world.CATEGORY_TO_DETECTION.get(a.category, "")
        rider = a.rider if det in ("bicycle", "motorcycle") else None
        assert (m, s) == (attribute_of(det, moving=True, parked=a.role == "parked", rider=rider),
                          attribute_of(det, moving=False, parked=a.role == "parked", rider=rider))
    assert len(set(still)) >= 4  # parked and stopped vehicles, riders, pedestrians
