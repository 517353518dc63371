"""N cameras end to end (issue 25, items 1 and 3) on tiny synthetic worlds of other rigs.

- five cameras (`waymo5`: other channel names, two image sizes): make-synthetic -> prepare-data (fast = reference
  bytes) -> a `DetectionDataset` batch of 5 cameras -> one forward + loss + backward of `tiny-polar` -> visualize's
  five panels;
- three cameras (`front3`): prepare-data -> `polarbev train --max-steps 2` -> `visualize --checkpoint` draws three
  panels with the trained model's predictions;
- the revolving test's rule: an evenly spaced five-camera rig (a rig file) is regular, turned by one slot = 72°,
  every camera landing exactly on the pose of the slot it is fed at; waymo5 and front3 are not (one-line errors
  that name the yaws, `revolve-test` refuses before any inference); nuScenes keeps its fixed ring.
"""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import torch
from conftest import FAST_TRAIN_SET

from polarbevdet.data.infofiles.infos import info_path, load_infos
from polarbevdet.data.infofiles.prepare import prepare_data
from polarbevdet.data.loading.dataset import DetectionDataset, collate
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.errors import UserError
from polarbevdet.geometry.transforms import matrix_to_quat
from polarbevdet.inference.revolve import (NUSCENES_RIG, batch_rig, camera_yaws_deg, infos_rig, revolve_angle,
                                           revolve_batch, revolve_permutation, rotate_detections,
                                           unrevolve_detections)
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.detector import build_model
from polarbevdet.model.heads.decode import Detections
from polarbevdet.model.presets import get_preset
from polarbevdet.synthetic import SyntheticConfig, make_synthetic
from polarbevdet.synthetic.camera_rig import load_rig
from polarbevdet_cli.main import main as _cli_main

TINY = dict(scenes=1, samples_per_scene=3, objects_per_scene=40, lidar_azimuth_steps=256, workers=0, seed=5)
WAYMO5 = ("FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT")
FRONT3 = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT")


def cli(argv) -> int:
    try:
        return _cli_main([str(a) for a in argv])
    except SystemExit as exc:
        return int(exc.code or 0)


def world(tmp_path_factory, name: str, **config):
    """A tiny synthetic dataroot of a rig, prepared (fast and reference paths: the same bytes)."""
    root = tmp_path_factory.mktemp(name) / "root"
    make_synthetic(root, SyntheticConfig(**{**TINY, **config}))
    infos = root.parent / "infos"
    prepare_data(root, "v1.0-synth", infos, splits="train")
    prepare_data(root, "v1.0-synth", root.parent / "ref", splits="train", reference=True)
    assert info_path(infos, "train").read_bytes() == info_path(root.parent / "ref", "train").read_bytes()
    return root, infos


def ring_rig_file(path, n: int = 5, radius: float = 0.6):
    """A regular rig: n cameras looking out from a circle about (1, 0), yaws 360°/n apart (one is straight ahead)."""
    cams = []
    for i in range(n):
        yaw = math.radians(360.0 * i / n)
        c, s = math.cos(yaw), math.sin(yaw)
        ego_R_cam = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])  # columns: camera x right, y down, z out
        cams.append({"channel": f"RING_{i}", "image_size": [1280, 960],
                     "intrinsic": {"fx": 640.0, "fy": 640.0, "cx": 639.5, "cy": 479.5},
                     "translation": [1.0 + radius * c, radius * s, 1.8],
                     "rotation": matrix_to_quat(ego_R_cam).reshape(4).tolist(),
                     "time_offset_us": 0})  # all at the LiDAR time (± 0.3 ms): the ego barely moves between them
    path.write_text(json.dumps({"format": "polarbevdet-rig", "name": f"ring{n}", "resolution": [128, 96],
                                "description": "test rig", "source": "tests", "cameras": cams}))
    return path


@pytest.fixture(scope="module")
def waymo5(tmp_path_factory):
    return world(tmp_path_factory, "waymo5", rig="waymo5", resolution=(192, 128))


@pytest.fixture(scope="module")
def front3(tmp_path_factory):
    return world(tmp_path_factory, "front3", rig="front3", resolution=(160, 90))


@pytest.fixture(scope="module")
def ring5(tmp_path_factory):
    rig = ring_rig_file(tmp_path_factory.mktemp("rig") / "ring5.json")
    return world(tmp_path_factory, "ring5", rig=str(rig))


@pytest.fixture(scope="module")
def cfg():
    return apply_overrides(get_preset("tiny-polar"), ["data.image_size=64,160", "aux2d.mid_channels=16"])


def test_five_camera_world_prepares_batches_and_trains_a_step(waymo5, cfg):
    root, infos = waymo5
    s = load_infos(info_path(infos, "train"))
    assert s.camera_channels == WAYMO5 and s.index["camera_channels"] == list(WAYMO5)
    assert s.arrays["cam_present"].shape == (3, 5) and s.arrays["cam_present"].all()
    rig = load_rig("waymo5")
    sizes = rig.image_sizes((192, 128))
    assert s.arrays["cam_width"][0].tolist() == [sizes[c][0] for c in WAYMO5] == [192] * 5
    assert s.arrays["cam_height"][0].tolist() == [sizes[c][1] for c in WAYMO5] == [128, 128, 128, 89, 89]
    for j, ch in enumerate(WAYMO5):  # the rig's calibration, scaled to the rendered size
        cal = rig.vehicles[0][ch]
        assert np.allclose(s.arrays["cam_intrinsics"][0, j], cal.scaled_intrinsic(*sizes[ch]))
        assert np.allclose(s.arrays["cam_ego_T_cam"][0, j], cal.ego_T_sensor)
    assert [c.channel for c in s[1].cameras] == list(WAYMO5)

    ds = DetectionDataset(s, dataroot=root, cfg=cfg, train=True, seed=0)
    batch = collate([ds[0], ds[2]])
    assert batch.camera_channels == WAYMO5
    assert batch.images.shape == (2, 5, 3, 64, 160) and batch.geometry.num_cameras == 5
    assert batch.depth_target.shape == (2, 5, 4, 10) and (batch.depth_target > 0).any()
    assert sum(len(b) for b in batch.gt_boxes) > 10
    torch.manual_seed(0)
    model = build_model(cfg)
    out = model(batch)
    assert out.depth_probs.shape[:2] == (2, 5) and out.bev.shape[0] == 2
    losses = model.loss(batch, out)
    assert {"loss_depth", "loss_heatmap", "loss_aux2d_cls"} <= set(losses) and all(
        torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    assert model.depth_net.depth_conv.weight.grad.abs().sum() > 0
    model.eval()
    dets = model.predict(batch)
    assert len(dets) == 2 and dets[0].boxes.shape[1] == 9


def test_five_panels_of_a_five_camera_rig(waymo5):
    from polarbevdet.analysis.scene_view import load_views, select_records
    from polarbevdet.analysis.visualize import panel_layout, render_sample

    root, _ = waymo5
    tables, records = select_records(dataroot=root, version="v1.0-synth", scene="synth-0000")
    view = load_views(records=records[:1], tables=tables, results=None, score_thr=0.3)[0]
    fig = render_sample(view, dataroot=root, image_width=120)
    labels = {ax.get_label(): ax for ax in fig.axes}
    assert set(labels) == {*WAYMO5, "bev"}
    from polarbevdet.analysis.visualize import camera_panels

    panels = camera_panels(view, dataroot=root, width=120)
    assert panel_layout(panels) == (("SIDE_LEFT", "FRONT_LEFT", "FRONT"), ("FRONT_RIGHT", "SIDE_RIGHT"))  # azimuth
    x = {ch: labels[ch].get_position().x0 for ch in WAYMO5}
    assert x["SIDE_LEFT"] < x["FRONT_LEFT"] < x["FRONT"] and x["FRONT_RIGHT"] < x["SIDE_RIGHT"]
    h = {ch: labels[ch].get_position().height for ch in WAYMO5}
    assert h["SIDE_LEFT"] / h["FRONT"] == pytest.approx(89 / 128, abs=0.02)  # a shorter image keeps its aspect
    assert [p.channel for p in panels] == list(WAYMO5)


def test_three_camera_world_trains_and_draws_its_predictions(front3, tmp_path):
    root, infos = front3
    assert load_infos(info_path(infos, "train")).camera_channels == FRONT3
    run = tmp_path / "run"
    sets = [a for item in FAST_TRAIN_SET for a in ("--set", item)]
    n = torch.get_num_threads()
    try:
        assert cli(["train", "--preset", "tiny-polar", "--infos", infos, "--dataroot", root, "--split", "train",
                    "--run-dir", run, "--max-steps", "2", "--batch-size", "2", *sets]) == 0
        assert (run / "checkpoints" / "step_0000002.pt").is_file()
        metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
        assert [m["step"] for m in metrics if "loss" in m][-2:] == [1, 2] and all(
            math.isfinite(m["loss"]) for m in metrics if "loss" in m)
        out = tmp_path / "vis"
        assert cli(["visualize", "--dataroot", root, "--scene", "synth-0000", "--checkpoint", run,
                    "--score-thr", "0", "--out", out]) == 0
    finally:
        torch.set_num_threads(n)
    pngs = sorted(out.glob("synth-0000_*.png"))
    assert len(pngs) == 3 and (out / "results_nusc.json").is_file() and (out / "synth-0000.gif").is_file()
    from PIL import Image

    with Image.open(pngs[0]) as im:  # one row of three 560 px panels (315 px high) + the BEV panel (2 rows high)
        assert im.size == (3 * 560 + 2 * 315, 2 * 315 + 28)
    results = json.loads((out / "results_nusc.json").read_text())["results"]
    assert len(results) == 3 and sum(map(len, results.values())) > 0


# -- the revolving test's rule -------------------------------------------------------------------------------------
def test_an_evenly_spaced_rig_is_revolved_by_one_slot(ring5, cfg):
    root, infos = ring5
    s = load_infos(info_path(infos, "train"))
    rig = infos_rig(s)
    assert rig.channels == tuple(f"RING_{i}" for i in range(5)) and rig.ring == (0, 4, 3, 2, 1)  # clockwise
    assert rig.permutation(1) == [1, 2, 3, 4, 0] and rig.permutation(5) == list(range(5))  # camera k slots CCW
    assert revolve_angle(1, 5) == pytest.approx(2 * math.pi / 5)
    batch = collate([DetectionDataset(s, dataroot=root, cfg=cfg, train=False)[i] for i in range(2)])
    assert batch_rig(batch) == rig
    turned, centers = revolve_batch(batch, k=1, mode="rig")
    assert torch.allclose(centers, torch.zeros_like(centers), atol=1e-9)  # the rig centre is the BEV origin
    perm = rig.permutation(1)
    # every camera fed at slot j sits where slot j's camera sits (to the few mm the ego moves in the cameras'
    # 0.6 ms of timing jitter): a regular rig turned by one slot
    for b in range(2):
        for j in range(5):
            assert torch.allclose(turned.geometry.bev_T_cam[b, j], batch.geometry.bev_T_cam[b, j], atol=1e-2)
            assert torch.equal(turned.images[b, j], batch.images[b, perm[j]])
            assert torch.equal(turned.geometry.pix_T_cam[b, j], batch.geometry.pix_T_cam[b, perm[j]])
    assert camera_yaws_deg(turned.geometry.bev_T_cam[0]) == pytest.approx(camera_yaws_deg(batch.geometry.bev_T_cam[0]),
                                                                         abs=0.05)
    slots, _ = revolve_batch(batch, k=2, mode="slots")
    assert torch.equal(slots.geometry.bev_T_cam, batch.geometry.bev_T_cam)  # slots keep their calibration
    assert torch.equal(slots.images[:, 0], batch.images[:, rig.permutation(2)[0]])
    box = torch.tensor([[10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0, 1.0, 0.0]], dtype=torch.float64)
    det = Detections(boxes=box, scores=torch.ones(1), labels=torch.zeros(1, dtype=torch.long))
    back = unrevolve_detections([det], k=1, centers=centers[:1], num_cameras=5)[0]
    assert torch.allclose(back.boxes, rotate_detections(det, 2 * math.pi / 5).boxes)  # turned back by 72 degrees


@pytest.mark.parametrize("which, names", [  # the yaws of the first sample's cameras in its key ego frame
    ("waymo5", r"FRONT 0\.0°, FRONT_LEFT 45\.0°, FRONT_RIGHT -45\.0°, SIDE_LEFT 90\.0°, SIDE_RIGHT -90\.0°"),
    ("front3", r"CAM_FRONT 0\.[0-9]°, CAM_FRONT_RIGHT -56\.[0-9]°, CAM_FRONT_LEFT 55\.[0-9]°")])
def test_irregular_rigs_are_one_line_errors(which, names, request, cfg, tmp_path, capsys):
    root, infos = request.getfixturevalue(which)
    s = load_infos(info_path(infos, "train"))
    with pytest.raises(UserError, match="the rig is not regular") as info:
        infos_rig(s)
    msg = str(info.value)
    assert "\n" not in msg and re.search(names, msg) and "not evenly spaced around the full turn" in msg, msg
    batch = collate([DetectionDataset(s, dataroot=root, cfg=cfg, train=False)[0]])
    for mode in ("rig", "slots"):
        with pytest.raises(UserError, match="the rig is not regular"):
            revolve_batch(batch, k=1, mode=mode)
    fake = tmp_path / "fake.pt"
    fake.write_bytes(b"not loaded: the rig is refused first")
    code = cli(["revolve-test", "--checkpoint", f"a={fake}", "--infos", infos, "--dataroot", root, "--split", "train",
                "--out", tmp_path / "out"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: revolve test: the rig is not regular"), err
    assert not (tmp_path / "out").exists()
    code = cli(["eval", "--checkpoint", fake, "--revolve", "--infos", infos, "--dataroot", root, "--split", "train",
                "--out", tmp_path / "ev"])  # eval --revolve: the same rule, also before the checkpoint is read
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: revolve test: the rig is not regular"), err
    assert not (tmp_path / "ev").exists()


def test_nuscenes_keeps_its_fixed_ring(real_a, cfg):
    batch = collate([DetectionDataset(load_samples(real_a, "v1.0-mini"), dataroot=real_a, cfg=cfg, train=False)[0]])
    assert batch_rig(batch) is NUSCENES_RIG and revolve_permutation(1) == [2, 0, 4, 5, 3, 1]  # FL at F, F at FR, ...
    turned, _ = revolve_batch(batch, k=1, mode="slots")
    assert torch.equal(turned.images[0], batch.images[0, revolve_permutation(1)])
    unnamed = collate([DetectionDataset(load_samples(real_a, "v1.0-mini"), dataroot=real_a, cfg=cfg,
                                        train=False)[0]])
    unnamed.camera_channels = ()  # a batch built by hand: six cameras are nuScenes'
    assert batch_rig(unnamed) is NUSCENES_RIG


def test_tiny_waymo_polar_trains_and_is_scored_in_its_field_of_view(waymo5, tmp_path):
    """The five-camera world end to end with the Waymo-grid preset: train 2 steps, then `eval --checkpoint
    --eval-fov grid` keeps only what the ±0.64π, 75 m grid can see, and says so."""
    root, infos = waymo5
    cfg = get_preset("tiny-waymo-polar")
    assert not cfg.grid.full_turn and not cfg.grid.circular  # ends, not a seam
    assert cfg.grid.azimuth_range == pytest.approx((-0.64 * math.pi, 0.64 * math.pi))
    run, ev = tmp_path / "run", tmp_path / "ev"
    sets = [a for item in (*FAST_TRAIN_SET, "data.image_size=64,160") for a in ("--set", item)]
    n = torch.get_num_threads()
    try:
        assert cli(["train", "--preset", "tiny-waymo-polar", "--infos", infos, "--dataroot", root, "--split", "train",
                    "--run-dir", run, "--max-steps", "2", "--batch-size", "2", *sets]) == 0
        scenes = [s["name"] for s in json.loads((root / "v1.0-synth" / "scene.json").read_text())]
        split_file = tmp_path / "splits.json"
        split_file.write_text(json.dumps({"mine": scenes}))  # (a predefined split name is a trainval one)
        assert cli(["prepare-data", "--dataroot", root, "--split-file", split_file, "--out", tmp_path / "infos"]) == 0
        assert cli(["eval", "--checkpoint", run, "--infos", tmp_path / "infos", "--dataroot", root, "--version",
                    "v1.0-synth", "--split", "mine", "--split-file", split_file, "--eval-fov", "grid",
                    "--out", ev]) == 0
    finally:
        torch.set_num_threads(n)
    summary = json.loads((ev / "metrics_summary.json").read_text())
    fov = summary["meta"]["eval_fov"]
    assert fov["azimuth_deg"] == pytest.approx([-115.2, 115.2]) and fov["r_max"] == pytest.approx(75.0), fov
    assert math.isfinite(summary["nd_score"]) and summary["meta"]["checkpoint"]["preset"] == "tiny-waymo-polar"
