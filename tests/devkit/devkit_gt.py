"""Oracle: the official nuscenes-devkit's per-sample GT and geometry, as JSON (runs in the devkit venv).

    python devkit_gt.py --dataroot D --version V --out OUT.json [--scenes a,b] [--eval-split NAME] [--points]
                        [--no-cameras | --camera-every N]

Written for tests/test_devkit_gt.py; it only uses devkit calls (no polarbevdet import):
- per sample (sample-table order, the chosen scenes): for every annotation of `sample['anns']` that
  `category_to_detection_name` keeps: token, detection name, attribute name, `box_velocity()[:2]`,
  num_lidar_pts/num_radar_pts, the global box, and the box moved into the key frame's ego frame with
  devkit `Box.translate/rotate` (centre, yaw = eval `quaternion_yaw` and `yaw_pitch_roll[0]`, velocity
  rotated);
- per camera: `get_sample_data(cam, BoxVisibility.NONE)` -> data path, intrinsics and every box centre in
  the camera frame (the devkit's global -> camera-ego -> camera chain);
- `--eval-split`: additionally `nuscenes.eval.common.loaders.load_gt` for that (predefined) split;
- `--points`: `explorer.map_pointcloud_to_image(LIDAR_TOP, cam)` pixel coordinates and depths.
- the per-class count of kept boxes with num_lidar_pts + num_radar_pts >= 1.
NaN is written as the JSON literal NaN.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from nuscenes import NuScenes
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.geometry_utils import BoxVisibility
from pyquaternion import Quaternion

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def floats(a) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=float).ravel()]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--scenes", default="")
    ap.add_argument("--eval-split", default="")
    ap.add_argument("--points", action="store_true")
    ap.add_argument("--no-cameras", action="store_true")
    ap.add_argument("--camera-every", type=int, default=1, help="camera details for every N-th sample only")
    args = ap.parse_args()

    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    scenes = set(s for s in args.scenes.split(",") if s)
    attribute_map = {a["token"]: a["name"] for a in nusc.attribute}
    out: dict = {"samples": [], "counts": {}}
    for sample in nusc.sample:
        scene = nusc.get("scene", sample["scene_token"])
        if scenes and scene["name"] not in scenes:
            continue
        with_cameras = not args.no_cameras and len(out["samples"]) % args.camera_every == 0
        lidar_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
        boxes = []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None:
                continue
            attrs = ann["attribute_tokens"]
            vel = nusc.box_velocity(ann_token)[:2]
            box = nusc.get_box(ann_token)
            box.velocity = np.array([vel[0], vel[1], 0.0])
            box.translate(-np.array(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            npts = ann["num_lidar_pts"] + ann["num_radar_pts"]
            boxes.append({
                "token": ann_token, "instance_token": ann["instance_token"], "detection_name": name,
                "attribute_name": attribute_map[attrs[0]] if attrs else "",
                "velocity": floats(vel), "num_lidar_pts": ann["num_lidar_pts"], "num_radar_pts": ann["num_radar_pts"],
                "translation": floats(ann["translation"]), "size": floats(ann["size"]),
                "rotation": floats(ann["rotation"]),
                "center_ego": floats(box.center), "yaw_ego": float(quaternion_yaw(box.orientation)),
                "yaw_pitch_roll_ego": float(box.orientation.yaw_pitch_roll[0]),
                "velocity_ego": floats(box.velocity[:2]), "wlh": floats(box.wlh),
            })
            if npts >= 1:
                out["counts"][name] = out["counts"].get(name, 0) + 1
        rec = {"token": sample["token"], "scene_name": scene["name"], "timestamp": sample["timestamp"],
               "prev": sample["prev"], "next": sample["next"], "lidar_path": lidar_sd["filename"],
               "ego_translation": floats(pose["translation"]), "boxes": boxes, "cameras": {}}
        if with_cameras:
            for cam in CAMERAS:
                if cam not in sample["data"]:
                    continue
                path, cam_boxes, k = nusc.get_sample_data(sample["data"][cam], box_vis_level=BoxVisibility.NONE)
                kept = {b["token"] for b in boxes}
                entry = {"filename": nusc.get("sample_data", sample["data"][cam])["filename"],
                         "intrinsic": floats(k), "centers": {b.token: floats(b.center) for b in cam_boxes
                                                              if b.token in kept}}
                if args.points:
                    pts, depth, _ = nusc.explorer.map_pointcloud_to_image(sample["data"]["LIDAR_TOP"],
                                                                          sample["data"][cam])
                    entry["points_uv"] = [floats(pts[0]), floats(pts[1])]
                    entry["points_depth"] = floats(depth)
                rec["cameras"][cam] = entry
        out["samples"].append(rec)

    if args.eval_split:
        from nuscenes.eval.common.loaders import load_gt
        from nuscenes.eval.detection.data_classes import DetectionBox

        gt = load_gt(nusc, args.eval_split, DetectionBox, verbose=False)
        out["load_gt"] = {tok: [[b.detection_name, b.attribute_name, floats(b.velocity), int(b.num_pts),
                                 floats(b.translation)] for b in gt[tok]] for tok in gt.sample_tokens}
    with open(args.out, "w") as f:
        json.dump(out, f, allow_nan=True)


if __name__ == "__main__":
    main()
