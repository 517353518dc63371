"""A tiny dataroot for the `--eval-fov` tests: one scene of two key frames whose ego faces global +y (so the key ego
frame differs from the map's axes), four cars around it and a results file that finds them all plus one confident
false positive behind the ego."""

from __future__ import annotations

import json
import math

from metric_tables import Ann, Frame, Scene, write_dataroot, yaw_quat

V = "v1.0-fov-test"
EGO = (100.0, 50.0, 0.0)
EGO_YAW = math.pi / 2  # the ego faces global +y: ahead in the ego frame is not ahead in the map frame
# (x, y) in the ego frame: ahead 10 m, behind 10 m, left 20 m, ahead 35 m (beyond RMAX 30)
EGO_XY = {"ahead": (10.0, 0.0), "behind": (-10.0, 0.0), "left": (0.0, 20.0), "far": (35.0, 0.0)}


def to_global(xy) -> list[float]:
    c, s = math.cos(EGO_YAW), math.sin(EGO_YAW)
    return [EGO[0] + c * xy[0] - s * xy[1], EGO[1] + s * xy[0] + c * xy[1], 1.0]


def _pred(token, xy, score):
    return {"sample_token": token, "translation": to_global(xy), "size": [2.0, 4.0, 1.5],
            "rotation": list(yaw_quat(EGO_YAW)), "velocity": [0.0, 0.0], "detection_name": "car",
            "attribute_name": "vehicle.parked", "detection_score": score}


def write_fov_root(r):
    """The dataroot under folder `r` -> (r, results file, sample tokens)."""
    boxes = [Ann("vehicle.car", tuple(to_global(xy)), rotation=yaw_quat(EGO_YAW), attribute="vehicle.parked")
             for xy in EGO_XY.values()]
    info = write_dataroot(r, V, [Scene("scene-f", [Frame(ego=EGO, boxes=boxes), Frame(ego=EGO, boxes=boxes)])],
                          splits={"all": ["scene-f"]})
    poses = json.loads((r / V / "ego_pose.json").read_text())  # the helper writes identity headings: turn the ego
    for p in poses:
        p["rotation"] = list(yaw_quat(EGO_YAW))
    (r / V / "ego_pose.json").write_text(json.dumps(poses))
    toks = info["samples"]
    # every GT found, plus a confident false positive behind the ego (outside the field of view)
    res = {t: [_pred(t, xy, 0.8) for xy in EGO_XY.values()] + [_pred(t, (-15.0, 5.0), 0.95)] for t in toks}
    path = r / "results.json"
    path.write_text(json.dumps({"meta": {"use_camera": True}, "results": res}))
    return r, path, toks
