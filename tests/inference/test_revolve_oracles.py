"""The revolving test end to end through the export path (predict_to_results -> results JSON -> the metric) on
data_samples (the real nuScenes rig, 6 key frames of synth_val), with two "models" that are exact oracles:

- `GTOracle`: on the revolved input it answers the GT turned by −revolve_angle(k) about the rig centre (the
  world as the turned vehicle sees it); the export turns it back. Right angle: exactly the un-revolved scores;
  the wrong sign, or a world turned about the ego origin, loses (so the test can fail).
- `Perceiver`: a perfect lift that does not know k. It knows what each image shows (every GT centre as pixel
  + depth in that image, heading and velocity in that camera's frame) and places it with whatever
  calibration the slot carries (`frustum_to_bev`, the view transformer's lift). Mode "rig" keeps its scores
  exactly; mode "slots" (the slot's calibration) makes even this perfect model lose most of its mAP.
"""

from __future__ import annotations

import hashlib
import math

import pytest
import torch
from torch import nn

from conftest import DATA_SAMPLES
from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.data.loading.dataset import DetectionDataset, collate
from polarbevdet.data.infofiles.infos import load_infos
from polarbevdet.eval.evaluate import evaluate_results
from polarbevdet.inference.predict import predict_to_results
from polarbevdet.inference.revolve import revolve_angle, rig_centers, rotate_detections
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset
from polarbevdet.model.frustum import bev_to_pixels, frustum_to_bev
from polarbevdet.model.heads.decode import Detections

VERSION, SPLIT = "v1.0-synth", "synth_val"


@pytest.fixture(scope="module")
def cfg():
    return apply_overrides(get_preset("tiny-polar"), ["data.image_size=64,160"])


@pytest.fixture(scope="module")
def records(data_samples_infos):
    return list(load_infos(data_samples_infos / "infos_val.npz"))


def clean(boxes: torch.Tensor) -> torch.Tensor:
    return torch.nan_to_num(boxes.double(), nan=0.0)  # unknown GT velocity -> 0 (the same in every run)


class GTOracle(nn.Module):
    """Answers the batch's GT (the true BEV frame) turned by `angle` about the rig centre (or the ego origin)."""

    def __init__(self, *, angle: float, about: str = "rig", order: dict[str, int]) -> None:
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))
        self.angle, self.about, self.order = angle, about, order

    def predict(self, batch) -> list[Detections]:
        centers = rig_centers(batch.geometry.bev_T_cam)  # B, 2
        if self.about == "ego":
            centers = torch.linalg.inv(batch.ego_T_bev.double())[:, :2, 3]  # the ego origin in the BEV frame
        out = []
        for b, (boxes, labels) in enumerate(zip(batch.gt_boxes, batch.gt_labels)):
            m = len(labels)
            scores = 0.95 - 1e-5 * (self.order[batch.sample_tokens[b]] * 1000 + torch.arange(m, dtype=torch.float64))
            det = Detections(boxes=clean(boxes).float(), scores=scores.float(), labels=labels)
            out.append(rotate_detections(det, self.angle, center=centers[b]))
        return out


def image_key(img: torch.Tensor) -> str:
    return hashlib.sha1(img.contiguous().numpy().tobytes()).hexdigest()


class Perceiver(nn.Module):
    """A perfect, k-agnostic lift: what each image shows, placed with the calibration of the slot it is in."""

    def __init__(self) -> None:
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))
        self.seen: dict[str, dict[str, torch.Tensor]] = {}
        self.count = 0

    def learn(self, batch) -> None:
        """From un-revolved batches: each GT box goes to the camera that sees its centre most centrally."""
        geo = batch.geometry
        h, w = batch.images.shape[-2:]
        for b, (boxes, labels) in enumerate(zip(batch.gt_boxes, batch.gt_labels)):
            gt = clean(boxes)  # M, 9
            m = gt.shape[0]
            g = CameraGeometry(pix_T_cam=geo.pix_T_cam[b:b + 1], post_T_img=geo.post_T_img[b:b + 1],
                               bev_T_cam=geo.bev_T_cam[b:b + 1])
            uvd = bev_to_pixels(gt[None, None, :, :3].expand(1, 6, m, 3), g)[0]  # N, M, 3
            u, v, d = uvd.unbind(-1)
            inside = (d > 0.5) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)  # N, M
            cost = torch.where(inside, (u - (w - 1) / 2).abs(), torch.full_like(u, math.inf))
            cam = cost.argmin(0)  # M
            seen = inside.any(0)
            heading = torch.stack([torch.cos(gt[:, 6]), torch.sin(gt[:, 6]), torch.zeros(m, dtype=gt.dtype)], 1)
            vel = torch.stack([gt[:, 7], gt[:, 8], torch.zeros(m, dtype=gt.dtype)], 1)  # M, 3
            scores = 0.95 - 1e-5 * (self.count + torch.arange(m, dtype=torch.float64))
            self.count += m
            for n in range(6):
                sel = seen & (cam == n)
                cam_R_bev = torch.linalg.inv(geo.bev_T_cam[b, n].double())[:3, :3]
                self.seen[image_key(batch.images[b, n])] = {
                    "uvd": uvd[n, sel], "heading": heading[sel] @ cam_R_bev.T, "vel": vel[sel] @ cam_R_bev.T,
                    "size": gt[sel, 3:6], "labels": labels[sel], "scores": scores[sel]}

    def predict(self, batch) -> list[Detections]:
        geo = batch.geometry
        out = []
        for b in range(batch.images.shape[0]):
            parts = []
            for n in range(6):
                o = self.seen[image_key(batch.images[b, n])]
                at = (slice(b, b + 1), slice(n, n + 1))
                g = CameraGeometry(pix_T_cam=geo.pix_T_cam[at], post_T_img=geo.post_T_img[at], bev_T_cam=geo.bev_T_cam[at])
                centre = frustum_to_bev(o["uvd"], g)[0, 0]  # P, 3 in the BEV frame this slot implies
                bev_R_cam = geo.bev_T_cam[b, n].double()[:3, :3]
                hd, vl = o["heading"] @ bev_R_cam.T, o["vel"] @ bev_R_cam.T  # P, 3
                yaw = torch.atan2(hd[:, 1], hd[:, 0])[:, None]
                parts.append((torch.cat([centre, o["size"], yaw, vl[:, :2]], 1), o["scores"], o["labels"]))
            boxes, scores, labels = (torch.cat(x) for x in zip(*parts))
            out.append(Detections(boxes=boxes.float(), scores=scores.float(), labels=labels))
        return out


def score(model, records, cfg, tmp_path, tag, *, k=0, mode="rig") -> dict:
    path = tmp_path / f"{tag}.json"
    predict_to_results(model=model, cfg=cfg, records=records, dataroot=DATA_SAMPLES, out_path=path, batch_size=2,
                       workers=0, device=torch.device("cpu"), progress=False, revolve_step=k, revolve_mode=mode)
    s = evaluate_results(path, dataroot=DATA_SAMPLES, version=VERSION, split=SPLIT).summary
    return {"NDS": s["nd_score"], "mAP": s["mean_ap"], "mATE": s["tp_errors"]["trans_err"]}


@pytest.fixture(scope="module")
def order(records):
    return {r.token: i for i, r in enumerate(records)}


@pytest.mark.parametrize("k", [1, 2])
def test_gt_oracle_turned_the_right_way_scores_exactly_the_same(records, cfg, order, tmp_path, k):
    ref = score(GTOracle(angle=0.0, order=order), records, cfg, tmp_path, "ref")
    assert ref["NDS"] > 0.99 and abs(ref["mAP"] - 1.0) < 1e-9, ref  # GT as predictions (velocity 0 if unknown)
    a = revolve_angle(k)
    right = score(GTOracle(angle=-a, order=order), records, cfg, tmp_path, "right", k=k)
    assert right["mAP"] == ref["mAP"] and abs(right["NDS"] - ref["NDS"]) < 1e-6 and right["mATE"] < 1e-5, (ref, right)
    wrong = score(GTOracle(angle=+a, order=order), records, cfg, tmp_path, "wrong", k=k)  # turned back twice
    assert wrong["NDS"] < ref["NDS"] - 0.5 and wrong["mAP"] < 0.1, wrong
    # a world turned about the ego origin comes back shifted by 2 sin(30° k) |c| (|c| ~ 0.99 m here)
    ego = score(GTOracle(angle=-a, about="ego", order=order), records, cfg, tmp_path, "ego", k=k)
    shift = 2 * math.sin(a / 2) * 0.99
    assert ego["mAP"] < ref["mAP"] - 0.05 and abs(ego["mATE"] - shift) < 0.1, (ego, shift)


def test_a_perfect_perceiver_loses_nothing_in_rig_mode_and_much_in_slots_mode(records, cfg, tmp_path):
    model = Perceiver()
    ds = DetectionDataset(records, dataroot=DATA_SAMPLES, cfg=cfg, train=False, with_depth=False)
    for i in range(len(ds)):
        model.learn(collate([ds[i]]))
    ref = score(model, records, cfg, tmp_path, "ref")
    assert ref["mAP"] > 0.9 and ref["mATE"] < 1e-4, ref  # the lift round trip is exact
    for k in (1, 2):
        rig = score(model, records, cfg, tmp_path, f"rig{k}", k=k, mode="rig")
        assert rig["mAP"] == ref["mAP"] and abs(rig["NDS"] - ref["NDS"]) < 1e-6, (k, ref, rig)
    slots = score(model, records, cfg, tmp_path, "slots", k=1, mode="slots")
    assert slots["mAP"] < 0.5 * ref["mAP"] and slots["NDS"] < ref["NDS"] - 0.2, (ref, slots)
