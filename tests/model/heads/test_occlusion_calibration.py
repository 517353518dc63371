"""The 2D auxiliary targets' occlusion filter, calibrated against the authors' painter's test on REAL frames.

The oracle (`tests/helpers/official_2d_targets.py`) re-implements, from the facts, the authors' 2D GT: projected
hull ∩ canvas, the image augmentation, `min_size` 2 and the far-to-near painter with its farthest-box quirk.
The official preset's setting (`aux2d.min_visible=1e-6, occlusion_stride=1, occlusion_keep_farthest=true`)
must reproduce their per-camera counts on nuscenes-real-a and nearly all of their decisions on the 82 real
mini-val frames (tables only: 2D targets need calibration and boxes, not pixels).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from official_2d_targets import annotation_corners_global, camera_transforms, official_image_targets

from polarbevdet.data.loading.augment import image_aug_matrix, sample_image_aug
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.model.config import AugmentConfig
from polarbevdet.model.presets import get_preset
from polarbevdet.model.heads.targets2d import project_boxes

OUT = (256, 704)
# the authors' pipeline on nuscenes-real-a at test time (resize 0.44, bottom crop): boxes per camera after
# their occlusion filter (before it: the devkit-visible boxes minus the < 2 px ones, 84 in all)
AUTHORS_REAL_A = {"CAM_FRONT": 41, "CAM_FRONT_RIGHT": 18, "CAM_FRONT_LEFT": 2, "CAM_BACK": 9, "CAM_BACK_LEFT": 2,
                  "CAM_BACK_RIGHT": 5}


def _frame(rec, tables, rng=None):
    """(our GT boxes, labels, per-camera geometry, the oracle's inputs) of one sample; rng: train-time augmentation."""
    gt = rec.gt
    by_token = {a["token"]: a for a in tables.table("sample_annotation")}
    corners, centres = annotation_corners_global([by_token[t] for t in gt.annotation_tokens])
    boxes = torch.from_numpy(np.concatenate([gt.center_ego, gt.size_lwh, gt.yaw_ego[:, None],
                                             np.zeros((len(gt.labels), 2))], 1))
    labels = torch.from_numpy(gt.labels.astype(np.int64))
    keyego_T_cam = torch.from_numpy(np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras]))
    ks = np.stack([c.intrinsics for c in rec.cameras])
    posts = np.stack([image_aug_matrix(sample_image_aug(rng, src_size=(900, 1600), out_size=OUT, cfg=AugmentConfig(),
                                                        train=rng is not None)) for _ in rec.cameras])
    return boxes, labels, keyego_T_cam, ks, posts, corners, centres


def _compare(rec, tables, *, min_visible, stride, keep_farthest, rng=None, filter_invisible=True):
    boxes, labels, keyego_T_cam, ks, posts, corners, centres = _frame(rec, tables, rng)
    ours = project_boxes(boxes, labels, bev_T_cam=keyego_T_cam, pix_T_cam=torch.from_numpy(ks),
                         post_T_img=torch.from_numpy(posts), image_size=OUT, min_visible=min_visible,
                         occlusion_stride=stride, keep_farthest=keep_farthest)
    cams = camera_transforms(rec)
    rows = []
    for n, cam in enumerate(rec.cameras):
        ref, _ = official_image_targets(corners, centres, cam_T_global=cams[n], k=ks[n], src_size=(900, 1600),
                                        post_T_img_ours=posts[n], out_size=OUT, filter_invisible=filter_invisible)
        rows.append((cam.channel, set(ours[n].index.tolist()), set(ref)))
    return rows


def _official_setting() -> dict:
    a = get_preset("paper-r50-polar-official").aux2d
    return dict(min_visible=a.min_visible, stride=a.occlusion_stride, keep_farthest=a.occlusion_keep_farthest)


def test_before_occlusion_our_2d_targets_are_the_authors(real_a):
    rec = load_samples(real_a, "v1.0-mini")[0]
    rows = _compare(rec, NuScenesTables(real_a, "v1.0-mini"), min_visible=0.0, stride=8, keep_farthest=False,
                    filter_invisible=False)
    assert all(ours == ref for _, ours, ref in rows)
    assert sum(len(ref) for _, _, ref in rows) == 84


def test_official_setting_reproduces_the_authors_per_camera_counts_on_real_a(real_a):
    rec = load_samples(real_a, "v1.0-mini")[0]
    tables = NuScenesTables(real_a, "v1.0-mini")
    rows = _compare(rec, tables, **_official_setting())
    assert {ch: len(ref) for ch, _, ref in rows} == AUTHORS_REAL_A  # the oracle still gives the recorded counts
    assert {ch: len(ours) for ch, ours, _ in rows} == AUTHORS_REAL_A
    assert all(ours == ref for _, ours, ref in rows)  # the very same boxes, not only the counts
    # without the farthest-box quirk one fully hidden far box (CAM_FRONT_RIGHT, 70 m) is dropped; with the
    # coarse default raster (8 px) and no quirk, partly covered boxes are dropped too
    no_quirk = _compare(rec, tables, min_visible=1e-6, stride=1, keep_farthest=False)
    assert sum(len(ref - ours) for _, ours, ref in no_quirk) == 1
    coarse = _compare(rec, tables, min_visible=1e-6, stride=8, keep_farthest=False)
    assert sum(len(ours) for _, ours, _ in coarse) < 77 - 5


def test_keep_farthest_keeps_a_hidden_far_box():
    k = torch.tensor([[[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]], dtype=torch.float64)
    cam_T = torch.tensor([[[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]]], dtype=torch.float64)  # x fwd
    boxes = torch.tensor([[10.0, 0.0, 0.0, 2.0, 4.0, 4.0, 0.0, 0, 0],  # near, large
                          [30.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0, 0, 0],  # hidden behind it, the farthest
                          [20.0, 8.0, 0.0, 2.0, 1.0, 1.0, 0.0, 0, 0]], dtype=torch.float64)  # visible
    kw = dict(bev_T_cam=cam_T, pix_T_cam=k, post_T_img=torch.eye(3, dtype=torch.float64)[None], image_size=(480, 640),
              min_visible=1e-6, occlusion_stride=1)
    labels = torch.zeros(3, dtype=torch.long)
    assert project_boxes(boxes, labels, **kw)[0].index.tolist() == [0, 2]
    assert project_boxes(boxes, labels, keep_farthest=True, **kw)[0].index.tolist() == [0, 1, 2]


@pytest.mark.slow
def test_official_setting_matches_the_authors_on_the_real_mini_val_frames(realgt_minival):
    """82 real frames x 6 cameras, test-time and one train-time augmentation each: >= 97 % of the authors'
    keep/drop decisions agree (the rest: sub-pixel differences of the 2D boxes — yaw-only GT boxes and edge
    clipping at the near plane vs their fully rotated boxes and hull of the corners in front)."""
    recs = load_samples(realgt_minival, "v1.0-mini", check_files=False)
    tables = NuScenesTables(realgt_minival, "v1.0-mini")
    rng = np.random.default_rng(0)
    n_ref = n_diff = 0
    for rec in recs:
        if not len(rec.gt.labels):
            continue
        for r in (None, rng):
            for _, ours, ref in _compare(rec, tables, rng=r, **_official_setting()):
                n_ref += len(ref)
                n_diff += len(ours ^ ref)
    assert n_ref > 9000
    assert n_diff / n_ref < 0.03, (n_diff, n_ref)
