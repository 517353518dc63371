"""Heads on the REAL nuScenes fixtures: GT -> targets -> decode -> results file scores at the copied-GT
ceiling with our metric; 2D targets enclose the objects in the six real images (picture saved)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.augment import BDAParams, bev_T_ego_matrix, camera_center, transform_boxes
from polarbevdet.data.classes import CAMERA_CHANNELS, DETECTION_CLASSES
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.geometry.transforms import box_corners, invert_transform, transform_points, wrap_angle
from polarbevdet.model.heads.center_head import CenterHead
from polarbevdet.inference.results import attribute_for, detections_to_nuscenes, write_results
from polarbevdet.model.heads.targets2d import project_boxes

FIXTURES = {"a": ("real_a", "v1.0-mini", "mini_train"), "b": ("real_b", "v1.0-trainval", "val")}


def sample_and_velocity(root: Path, version: str):
    """The fixture's sample and the REAL global GT velocities (annotation_extras.json; the devkit gives NaN)."""
    rec = load_samples(root, version)[0]
    extras = json.loads((root / "annotation_extras.json").read_text())["annotations"]
    rows = [extras.get(t, {}).get("velocity_global_xy_real") or [None, None] for t in rec.gt.annotation_tokens]
    vel = np.array([[np.nan if x is None else float(x) for x in row] for row in rows], dtype=np.float64)
    return rec, vel.reshape(-1, 2)


def ego_boxes(rec, vel_global: np.ndarray) -> np.ndarray:
    gt = rec.gt
    r = rec.global_T_ego[:3, :3]
    vel_ego = (np.concatenate([vel_global, np.zeros((len(vel_global), 1))], 1) @ r)[:, :2]  # R^T v
    return np.concatenate([gt.center_ego, gt.size_lwh, gt.yaw_ego[:, None], vel_ego], axis=1)


def perfect_maps(head: CenterHead, boxes: torch.Tensor, labels: torch.Tensor):
    """Maps holding every target at its centre cell; object i gets logit 3 + 0.01·i (distinct scores)."""
    t = head.build_targets([boxes], [labels])
    rows, cols = head.grid.shape
    heat = torch.full((1, head.num_classes, rows, cols), -12.0)
    logits = 3.0 + 0.01 * torch.arange(t.batch.numel(), dtype=torch.float32)
    heat[t.batch, t.labels, t.row, t.col] = logits
    reg = torch.zeros(1, 10, rows, cols)
    reg[t.batch, :, t.row, t.col] = t.regression  # NaN where the GT velocity is unknown
    parts = reg.split([2, 1, 3, 2, 2], dim=1)
    cells = set(zip(t.labels.tolist(), t.row.tolist(), t.col.tolist()))
    return t, logits, len(cells), {"heatmap": heat, **dict(zip(("reg", "height", "dim", "rot", "vel"), parts))}


@pytest.mark.parametrize("which", ["a", "b"])
@pytest.mark.parametrize("grid", [PolarGrid(), CartesianGrid()], ids=["polar", "cartesian"])
def test_gt_through_targets_scores_at_copied_gt_ceiling(which, grid, request, tmp_path):
    from polarbevdet.eval.evaluate import evaluate_results

    fixture, version, split = FIXTURES[which]
    root = request.getfixturevalue(fixture)
    rec, vel_global = sample_and_velocity(root, version)
    gt = rec.gt
    keyego_T_cams = np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras])
    # a non-trivial BEV frame: camera-centre origin, BDA rotation, scale and flip (undone by ego_T_bev)
    bev_T_ego = bev_T_ego_matrix(BDAParams(rot_deg=17.0, scale=0.97, flip_dx=True), camera_center(keyego_T_cams))
    boxes_bev = torch.from_numpy(transform_boxes(ego_boxes(rec, vel_global), bev_T_ego)).float()
    labels = torch.from_numpy(gt.labels.copy())  # the record arrays are read-only views
    head = CenterHead(in_channels=8, grid=grid)
    t, logits, n_cells, maps = perfect_maps(head, boxes_bev, labels)
    det = head.decode(maps, nms=False, score_threshold=0.5)[0]
    assert len(det) == n_cells
    # Two objects of one class in one cell decode as one: never on the polar grid here (its cells are 0.25 m
    # wide at 10 m), once per scene on the 0.8 m Cartesian grid (barriers 0.6 m apart on a, cones 0.3 m on b).
    lost = t.batch.numel() - n_cells
    assert lost == 0 if isinstance(grid, PolarGrid) else lost <= 1
    ours = detections_to_nuscenes(det, sample_token=rec.token, ego_T_bev=np.linalg.inv(bev_T_ego),  # not rigid (scale)
                                  global_T_ego=rec.global_T_ego)

    # which GT object each detection is: the targets keep GT order among the boxes inside the grid
    valid = head.coder.encode(boxes_bev).valid.numpy()
    gt_index = np.nonzero(valid)[0]
    scores = torch.sigmoid(logits).numpy()
    obj = np.array([int(np.argmin(np.abs(scores - b["detection_score"]))) for b in ours])
    assert len(set(obj.tolist())) == len(obj) == len(gt_index) - lost
    g = gt_index[obj]
    tr = np.array([b["translation"] for b in ours])
    np.testing.assert_allclose(tr, gt.center_global[g], atol=2e-4)  # float32 BEV targets, metres
    np.testing.assert_allclose(np.array([b["size"] for b in ours]), gt.size_lwh[g][:, [1, 0, 2]], rtol=1e-5)
    yaw_gt = np.arctan2(2 * (gt.rotation_global[:, 0] * gt.rotation_global[:, 3]),
                        1 - 2 * gt.rotation_global[:, 3] ** 2)  # yaw-only quaternions
    q = np.array([b["rotation"] for b in ours])
    yaw = 2 * np.arctan2(q[:, 3], q[:, 0])
    # ~2e-4 rad: the ego frame is pitched/rolled against the map; a yaw in ego (the heading's azimuth there,
    # as the data layer and mmdet3d define it) does not map back to exactly the same global yaw
    assert np.abs(wrap_angle(yaw - yaw_gt[g])).max() < 1e-3
    v = np.array([b["velocity"] for b in ours])
    known = np.isfinite(vel_global[g]).all(1)
    assert known.sum() >= len(g) - 2
    speed = np.hypot(*vel_global[g][known].T)
    err = np.hypot(*(v[known] - vel_global[g][known]).T)
    assert (err <= 1e-4 + 1e-3 * speed).all()  # same pitch/roll effect as the yaw
    assert len(gt_index) == len(gt) - int((~valid).sum())
    xy = boxes_bev[:, :2].double().numpy()
    if isinstance(grid, PolarGrid):  # exactly the boxes beyond the grid have no target
        np.testing.assert_array_equal(~valid, np.hypot(xy[:, 0], xy[:, 1]) >= grid.r_max)
    else:
        np.testing.assert_array_equal(~valid, (np.abs(xy) >= 51.2).any(1))

    # the ceiling: the GT copied straight from the tables, same scores, velocities and attribute rule
    def copied(i: int, score: float) -> dict:
        name = DETECTION_CLASSES[int(gt.labels[i])]
        vx, vy = (float(x) for x in vel_global[i])
        return {"sample_token": rec.token, "translation": gt.center_global[i].tolist(),
                "size": gt.size_lwh[i][[1, 0, 2]].tolist(), "rotation": gt.rotation_global[i].tolist(),
                "velocity": [vx, vy], "detection_name": name, "detection_score": score,
                "attribute_name": attribute_for(name, math.hypot(vx, vy))}

    copy_scores = np.full(len(gt), 1e-3)  # boxes without a target (outside the grid) are copied too
    copy_scores[gt_index] = scores[: len(gt_index)]
    merged = set(gt_index.tolist()) - set(g.tolist())  # objects that lost their cell to another
    raw = [copied(i, float(copy_scores[i])) for i in range(len(gt)) if i not in merged]
    write_results(tmp_path / "ours.json", {rec.token: ours})
    write_results(tmp_path / "copy.json", {rec.token: raw})
    a = evaluate_results(tmp_path / "ours.json", dataroot=root, version=version, split=split).summary
    b = evaluate_results(tmp_path / "copy.json", dataroot=root, version=version, split=split).summary
    if merged:  # the full copy scores higher only through the merged object
        write_results(tmp_path / "full.json", {rec.token: [copied(i, float(copy_scores[i])) for i in range(len(gt))]})
        full = evaluate_results(tmp_path / "full.json", dataroot=root, version=version, split=split).summary
        assert full["mean_ap"] >= b["mean_ap"] - 1e-9
    assert a["mean_ap"] == pytest.approx(b["mean_ap"], abs=1e-9)
    assert b["mean_ap"] > (0.45 if which == "a" else 0.2)  # classes in range: 5 on a, 3 on b
    for cls in DETECTION_CLASSES:
        for th, ap in b["label_aps"][cls].items():
            assert a["label_aps"][cls][th] == pytest.approx(ap, abs=1e-9), (cls, th)
    for k, err in b["tp_errors"].items():
        assert a["tp_errors"][k] == pytest.approx(err, abs=1e-4), k
    assert a["nd_score"] == pytest.approx(b["nd_score"], abs=1e-4)


def any_corner_visible(corners_cam: np.ndarray, k: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The devkit's `box_in_image(..., BoxVisibility.ANY)`: some corner in the image and in front (> 0.1 m)."""
    h, w = size
    uvw = corners_cam @ k.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / uvw[..., 2:3]
    vis = (uv[..., 0] > 0) & (uv[..., 0] < w) & (uv[..., 1] > 0) & (uv[..., 1] < h) & (corners_cam[..., 2] > 0.1)
    return vis.any(-1)


def test_2d_targets_enclose_the_objects_in_the_real_images(real_a, tmp_path):
    from polarbevdet.data.loading.sensor_io import read_image_rgb, read_lidar_points

    rec = load_samples(real_a, "v1.0-mini")[0]
    gt = rec.gt
    boxes = np.concatenate([gt.center_ego, gt.size_lwh, gt.yaw_ego[:, None], np.zeros((len(gt), 2))], 1)
    ego_T_cams = np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras])  # BEV = key ego here
    ks = np.stack([c.intrinsics for c in rec.cameras])
    size = (900, 1600)
    tg = project_boxes(torch.from_numpy(boxes), torch.from_numpy(gt.labels.copy()), bev_T_cam=torch.from_numpy(ego_T_cams),
                       pix_T_cam=torch.from_numpy(ks), post_T_img=torch.eye(3, dtype=torch.float64).expand(6, 3, 3),
                       image_size=size)

    # 1. the devkit's per-camera box counts with BoxVisibility.ANY (fixture README): 2/48/18 front, 2/10/5 back,
    #    computed as the devkit does (global box with its full rotation -> camera at its own timestamp)
    from polarbevdet.geometry.transforms import quat_to_matrix

    #    over all 69 annotations (the devkit draws the pushable/pullable trolley too; our GT has 68)
    from polarbevdet.data.nuscenes.tables import NuScenesTables

    anns = NuScenesTables(real_a, "v1.0-mini").table("sample_annotation")
    assert len(anns) == 69
    r_glob = quat_to_matrix(np.array([a["rotation"] for a in anns]))  # A, 3, 3
    lwh = np.array([a["size"] for a in anns])[:, [1, 0, 2]]
    s = lwh[:, None, :] * (box_corners(np.zeros((1, 3)), np.ones((1, 3)), np.zeros(1))[0])[None]  # A, 8, 3
    corners_global = np.einsum("mij,mkj->mki", r_glob, s) + np.array([a["translation"] for a in anns])[:, None]
    to_gt = {tok: i for i, tok in enumerate(gt.annotation_tokens)}
    gt_of_ann = np.array([to_gt.get(a["token"], -1) for a in anns])
    devkit = {"CAM_FRONT_LEFT": 2, "CAM_FRONT": 48, "CAM_FRONT_RIGHT": 18, "CAM_BACK_LEFT": 2, "CAM_BACK": 10,
              "CAM_BACK_RIGHT": 5}
    loose = project_boxes(torch.from_numpy(boxes), torch.from_numpy(gt.labels.copy()),
                          bev_T_cam=torch.from_numpy(ego_T_cams), pix_T_cam=torch.from_numpy(ks),
                          post_T_img=torch.eye(3, dtype=torch.float64).expand(6, 3, 3), image_size=size, min_size=0.0)
    for n, cam in enumerate(rec.cameras):
        cam_T_global = invert_transform(cam.global_T_ego @ cam.ego_T_cam)
        c_cam = transform_points(cam_T_global, corners_global.reshape(-1, 3)).reshape(-1, 8, 3)
        any_vis = any_corner_visible(c_cam, ks[n], size)
        assert int(any_vis.sum()) == devkit[cam.channel], cam.channel
        # every devkit-visible box is a target unless its centre is behind the camera or it is < 2 px
        kept, kept_any_size = set(tg[n].index.tolist()), set(loose[n].index.tolist())
        centre_depth = transform_points(invert_transform(ego_T_cams[n]), gt.center_ego)[:, 2]
        for i in gt_of_ann[any_vis]:
            assert i < 0 or i in kept or centre_depth[i] < 0.1 or i in kept_any_size, (cam.channel, i)

    # 2. LiDAR points inside each 3D box project inside its 2D box
    pts = read_lidar_points(real_a / rec.lidar.path)[:, :3]
    pts_ego = transform_points(rec.lidar.ego_T_lidar, pts)
    checked = 0
    for n, cam in enumerate(rec.cameras):
        cam_T_ego = invert_transform(ego_T_cams[n])
        t = tg[n]
        for j, i in enumerate(t.index.tolist()):
            local = (pts_ego - gt.center_ego[i]) @ np.array([[math.cos(gt.yaw_ego[i]), -math.sin(gt.yaw_ego[i]), 0],
                                                             [math.sin(gt.yaw_ego[i]), math.cos(gt.yaw_ego[i]), 0],
                                                             [0, 0, 1]])
            inside = (np.abs(local) <= gt.size_lwh[i] / 2).all(1)
            p_cam = transform_points(cam_T_ego, pts_ego[inside])
            p_cam = p_cam[p_cam[:, 2] > 0.1]
            if not len(p_cam):
                continue
            uv = p_cam @ ks[n].T
            uv = uv[:, :2] / uv[:, 2:]
            in_img = (uv[:, 0] >= -0.5) & (uv[:, 0] < 1599.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 899.5)
            x0, y0, x1, y1 = t.boxes[j].double().numpy()
            u, v = uv[in_img, 0], uv[in_img, 1]
            assert ((u >= x0 - 1e-3) & (u <= x1 + 1e-3) & (v >= y0 - 1e-3) & (v <= y1 + 1e-3)).all(), (cam.channel, i)
            checked += int(in_img.sum())
    assert checked > 500

    # 3. the picture: boxes and projected centres on the six images (look at it: see the report)
    from PIL import Image, ImageDraw

    palette = [(255, 60, 60), (255, 160, 0), (255, 255, 0), (0, 200, 0), (0, 255, 255), (60, 120, 255),
               (200, 0, 255), (255, 0, 160), (255, 255, 255), (160, 160, 160)]
    tiles = []
    for n, cam in enumerate(rec.cameras):
        img = Image.fromarray(read_image_rgb(real_a / cam.image_path))
        draw = ImageDraw.Draw(img)
        t = tg[n]
        for j in range(len(t)):
            colour = palette[int(t.labels[j])]
            draw.rectangle(t.boxes[j].tolist(), outline=colour, width=3)
            if t.center_valid[j]:
                cx, cy = t.centers[j].tolist()
                draw.ellipse([cx - 6, cy - 6, cx + 6, cy + 6], fill=colour)
        draw.text((20, 20), f"{cam.channel}: {len(t)} boxes", fill=(255, 255, 255))
        tiles.append(img.resize((800, 450)))
    mosaic = Image.new("RGB", (2400, 900))
    order = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"]
    for k, ch in enumerate(order):
        mosaic.paste(tiles[CAMERA_CHANNELS.index(ch)], ((k % 3) * 800, (k // 3) * 450))
    out = tmp_path / "aux2d_targets_real_a.png"
    mosaic.save(out)
    if os.environ.get("POLARBEV_KEEP_PICTURES"):
        mosaic.save(Path(os.environ["POLARBEV_KEEP_PICTURES"]) / out.name)
    assert out.stat().st_size > 100_000


def test_results_format_hand_case(tmp_path):
    """One detection through a flipped, shifted BEV frame and a 90° global pose, checked by hand."""
    from polarbevdet.eval.results import parse_results_json
    from polarbevdet.model.heads.decode import Detections
    from polarbevdet.inference.results import results_document

    # BEV = ego shifted by c = (1, 0, 0) and mirrored in y (flip_dy): bev = diag(1, -1, 1) @ (ego - c)
    bev_T_ego = bev_T_ego_matrix(BDAParams(flip_dy=True), np.array([1.0, 0.0, 0.0]))
    global_T_ego = np.eye(4)
    global_T_ego[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # ego x -> global y
    global_T_ego[:3, 3] = [100.0, 200.0, 1.0]
    # in BEV: at (4, -2), heading -30°, moving 2 m/s along its heading; ego: (5, 2), heading +30°
    yaw = math.radians(-30)
    det = Detections(boxes=torch.tensor([[4.0, -2.0, 0.5, 4.5, 1.9, 1.6, yaw, 2 * math.cos(yaw), 2 * math.sin(yaw)]],
                                        dtype=torch.float64),
                     scores=torch.tensor([0.8]), labels=torch.tensor([DETECTION_CLASSES.index("bus")]))
    out = detections_to_nuscenes(det, sample_token="tok", ego_T_bev=np.linalg.inv(bev_T_ego), global_T_ego=global_T_ego)
    (box,) = out
    np.testing.assert_allclose(box["translation"], [100 - 2.0, 200 + 5.0, 1.5], atol=1e-12)
    assert box["size"] == pytest.approx([1.9, 4.5, 1.6])  # w, l, h
    g_yaw = math.radians(30 + 90)
    np.testing.assert_allclose(box["rotation"], [math.cos(g_yaw / 2), 0, 0, math.sin(g_yaw / 2)], atol=1e-12)
    np.testing.assert_allclose(box["velocity"], [2 * math.cos(g_yaw), 2 * math.sin(g_yaw)], atol=1e-12)
    assert box["detection_name"] == "bus" and box["attribute_name"] == "vehicle.moving"
    assert box["detection_score"] == pytest.approx(0.8)
    write_results(tmp_path / "r.json", {"tok": out})
    assert parse_results_json(tmp_path / "r.json") == results_document({"tok": out})
    with pytest.raises(Exception, match="500"):
        results_document({"tok": out * 501})


@pytest.mark.parametrize("name,moving,still", [
    ("car", "vehicle.moving", "vehicle.parked"), ("truck", "vehicle.moving", "vehicle.parked"),
    ("trailer", "vehicle.moving", "vehicle.parked"), ("construction_vehicle", "vehicle.moving", "vehicle.parked"),
    ("bus", "vehicle.moving", "vehicle.stopped"), ("bicycle", "cycle.with_rider", "cycle.without_rider"),
    ("motorcycle", "cycle.with_rider", "cycle.without_rider"), ("pedestrian", "pedestrian.moving", "pedestrian.standing"),
    ("traffic_cone", "", ""), ("barrier", "", "")])
def test_attribute_heuristic(name, moving, still):
    assert attribute_for(name, 0.21) == moving and attribute_for(name, 0.2) == still
    assert attribute_for(name, float("nan")) == still
