"""Oracle: load a synthetic dataroot with the official nuscenes-devkit and report what it sees, as JSON.

Run in the devkit environment (numpy < 2), never imported by the package:
    python devkit_load_synthetic.py --dataroot D --version V --split synth_val --out result.json
Reports: table sizes; the DetectionEval GT of the custom split (load_gt_of_sample_tokens, as the
evaluation does); `box_velocity` of every annotation; `points_in_box` recounts of LiDAR points for every
annotation of the first `--recount` samples (points moved lidar -> ego -> global exactly as the devkit's
tutorial does); and for one sample the boxes `get_sample_data` returns per camera.
"""

from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np
from nuscenes import NuScenes
from nuscenes.eval.common.loaders import get_samples_of_custom_split, load_gt_of_sample_tokens
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility, points_in_box
from pyquaternion import Quaternion


def _num(x):
    x = float(x)
    return None if math.isnan(x) else x


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--split", required=True)
    ap.add_argument("--recount", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    out = {"tables": {name: len(getattr(nusc, name)) for name in (
        "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
        "scene", "sample", "sample_data", "sample_annotation", "map")}}

    tokens = get_samples_of_custom_split(split_name=args.split, nusc=nusc)
    gt = load_gt_of_sample_tokens(nusc, tokens, DetectionBox, verbose=False)
    out["split_samples"] = tokens
    out["gt"] = {t: [{"translation": list(b.translation), "size": list(b.size), "rotation": list(b.rotation),
                      "velocity": [_num(v) for v in b.velocity], "detection_name": b.detection_name,
                      "attribute_name": b.attribute_name, "num_pts": int(b.num_pts)} for b in gt.boxes[t]]
                 for t in gt.sample_tokens}
    out["velocity"] = {a["token"]: [_num(v) for v in nusc.box_velocity(a["token"])[:2]]
                       for a in nusc.sample_annotation}
    out["category"] = {a["token"]: a["category_name"] for a in nusc.sample_annotation}

    recount = {}
    for sample in nusc.sample[: args.recount]:
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pc = LidarPointCloud.from_file(os.path.join(nusc.dataroot, sd["filename"]))
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
        pc.translate(np.array(cs["translation"]))
        pc.rotate(Quaternion(pose["rotation"]).rotation_matrix)
        pc.translate(np.array(pose["translation"]))
        for ann in sample["anns"]:
            box = nusc.get_box(ann)
            recount[ann] = int(points_in_box(box, pc.points[:3]).sum())
    out["recount"] = recount

    sample = nusc.sample[0]
    cams = {}
    for ch in sorted(ch for ch, tok in sample["data"].items()  # the rig's cameras (any channel names)
                     if nusc.get("sample_data", tok)["sensor_modality"] == "camera"):
        _, boxes, k = nusc.get_sample_data(sample["data"][ch], box_vis_level=BoxVisibility.ANY)
        cams[ch] = {"intrinsic": np.asarray(k).tolist(),
                    "boxes": [{"token": b.token, "center": b.center.tolist()} for b in boxes]}
    out["cameras"] = {"sample": sample["token"], "channels": cams}
    with open(args.out, "w") as fh:
        json.dump(out, fh)


if __name__ == "__main__":
    main()
