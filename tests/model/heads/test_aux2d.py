"""2D auxiliary head: projection targets (synthetic camera), Hungarian matching, losses, switches."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.model.heads.aux2d import Aux2DHead
from polarbevdet.model.heads.losses import box_iou_giou
from polarbevdet.model.heads.matching import MatchCosts, hungarian_match, match_cost
from polarbevdet.model.heads.targets2d import project_boxes

K = torch.tensor([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]], dtype=torch.float64)
SIZE = (480, 640)


def forward_camera() -> torch.Tensor:
    """bev_T_cam of a camera at the BEV origin, 1.5 m up, looking along +x (cam z = bev x, cam x = -bev y)."""
    m = torch.eye(4, dtype=torch.float64)
    m[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64)
    m[2, 3] = 1.5
    return m


def project(boxes, labels=None, post=None, **kw):
    boxes = torch.as_tensor(boxes, dtype=torch.float64).reshape(-1, 9)
    labels = torch.zeros(len(boxes), dtype=torch.long) if labels is None else labels
    post = torch.eye(3, dtype=torch.float64) if post is None else post
    return project_boxes(boxes, labels, bev_T_cam=forward_camera()[None], pix_T_cam=K[None], post_T_img=post[None],
                         image_size=kw.pop("image_size", SIZE), **kw)[0]


def test_projection_of_a_box_ahead_is_the_analytic_rectangle():
    # axis-aligned 2 m cube centred 10 m ahead at camera height: near face at depth 9 spans ±1 m
    t = project([10.0, 0.0, 1.5, 2.0, 2.0, 2.0, 0.0, 0.0, 0.0])
    f = 500.0
    expected = [320 - f / 9, 240 - f / 9, 320 + f / 9, 240 + f / 9]
    np.testing.assert_allclose(t.boxes[0].numpy(), expected, atol=1e-3)
    np.testing.assert_allclose(t.centers[0].numpy(), [320, 240], atol=1e-4)
    assert t.center_valid.tolist() == [True] and t.depth[0].item() == pytest.approx(10.0)


def test_box_behind_dropped_and_straddling_box_clipped():
    boxes = [[-10.0, 0.0, 1.5, 2.0, 2.0, 2.0, 0.0, 0, 0],   # behind the camera
             [1.0, 0.0, 1.5, 6.0, 2.0, 2.0, 0.0, 0, 0],     # centre in front, rear part behind the camera
             [200.0, 0.0, 1.5, 0.5, 0.5, 0.5, 0.0, 0, 0],   # far and tiny: < 2 px
             [10.0, 40.0, 1.5, 2.0, 2.0, 2.0, 0.0, 0, 0]]   # outside the field of view
    t = project(boxes)
    assert t.index.tolist() == [1]
    # the box reaches behind the camera: its visible part fills the image edge to edge
    np.testing.assert_allclose(t.boxes[0].numpy(), [-0.5, -0.5, 639.5, 479.5], atol=1e-6)
    # projecting the raw corners instead would flip the rear ones through the optical centre
    t2 = project(boxes, near=0.1, min_size=0.0)
    assert 2 in t2.index.tolist()  # the tiny far box is only removed by the size threshold


def test_partial_box_bounds_follow_the_near_plane():
    """A box crossing z = near: the 2D box bounds the clipped cuboid (reference: qhull halfspace intersection)."""
    from scipy.spatial import HalfspaceIntersection

    near = 0.5
    cx, cy, cz, l, w, h, yaw = 2.0, 0.8, 1.0, 5.0, 1.0, 1.0, 0.4
    t = project([[cx, cy, cz, l, w, h, yaw, 0.0, 0.0]], image_size=(4000, 4000), near=near)
    cam_T_bev = torch.linalg.inv(forward_camera()).numpy()
    # halfspaces A x + b <= 0 in camera coordinates: the 6 box faces and z_cam >= near
    c, s = math.cos(yaw), math.sin(yaw)
    axes_bev = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # box axes (rows) in BEV
    centre_cam = cam_T_bev[:3, :3] @ [cx, cy, cz] + cam_T_bev[:3, 3]
    rows = []
    for axis, half in zip(axes_bev, (l / 2, w / 2, h / 2)):
        a = cam_T_bev[:3, :3] @ axis
        rows += [np.append(a, -(a @ centre_cam) - half), np.append(-a, a @ centre_cam - half)]
    rows.append(np.array([0.0, 0.0, -1.0, near]))
    verts = HalfspaceIntersection(np.array(rows), centre_cam).intersections
    uv = (K.numpy() @ verts.T).T
    uv = uv[:, :2] / uv[:, 2:]
    ref = np.clip(np.concatenate([uv.min(0), uv.max(0)]), -0.5, 3999.5)
    assert centre_cam[2] > near and verts[:, 2].min() == pytest.approx(near)  # really cut by the plane
    np.testing.assert_allclose(t.boxes[0].numpy(), ref, atol=1e-2)


def test_post_transform_is_applied():
    box = [10.0, 1.0, 1.0, 2.0, 2.0, 2.0, 0.3, 0, 0]
    base = project(box, image_size=(10_000, 10_000))
    post = torch.tensor([[0.44, 0.0, -15.0], [0.0, 0.44, -40.0], [0, 0, 1]], dtype=torch.float64)
    aug = project(box, post=post, image_size=(10_000, 10_000))
    np.testing.assert_allclose(aug.boxes[0].numpy(), (base.boxes[0] * 0.44 + torch.tensor([-15.0, -40, -15, -40])).numpy(),
                               atol=1e-3)
    np.testing.assert_allclose(aug.centers[0].numpy(), (base.centers[0] * 0.44 + torch.tensor([-15.0, -40])).numpy(),
                               atol=1e-3)
    # a horizontal flip (u -> W - 1 - u, pixel centres) mirrors the box
    flip = torch.tensor([[-1.0, 0, 639], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    a, b = project(box), project(box, post=flip)
    np.testing.assert_allclose(b.boxes[0, [2, 1, 0, 3]].numpy() * [-1, 1, -1, 1] + [639, 0, 639, 0], a.boxes[0].numpy(),
                               atol=1e-3)


def test_occlusion_filter_drops_hidden_boxes():
    boxes = [[10.0, 0.0, 1.5, 2.0, 3.0, 3.0, 0.0, 0, 0],   # near, large
             [20.0, 0.0, 1.5, 2.0, 1.0, 1.0, 0.0, 0, 0],   # behind it, fully hidden
             [20.0, 6.0, 1.5, 2.0, 1.0, 1.0, 0.0, 0, 0]]   # off to the side, visible
    assert project(boxes).index.tolist() == [0, 1, 2]
    assert project(boxes, min_visible=0.2).index.tolist() == [0, 2]


def test_hungarian_picks_the_known_optimum():
    # greedy (row by row) would take (0, 0) = 1 and then pay 9; the optimum pays 2 + 2 + 1 = 5
    # rows: cells, columns: GT boxes; the optimum 2 + 2 + 1 is unique
    cost = torch.tensor([[1.0, 2.0, 9.0],
                         [2.0, 9.0, 9.0],
                         [9.0, 9.0, 1.0],
                         [9.0, 9.0, 9.0]])
    cells, gts = hungarian_match(cost)
    assert gts.tolist() == [0, 1, 2]
    assert cells.tolist() == [1, 0, 2]
    totals = sorted(sum(cost[p, g].item() for g, p in enumerate(perm)) for perm in itertools.permutations(range(4), 3))
    assert cost[cells, gts].sum().item() == totals[0] == 5.0 < totals[1]
    # non-finite entries never break the solver
    cells, gts = hungarian_match(torch.tensor([[float("inf"), 1.0], [0.0, float("nan")]]))
    assert cells.tolist() == [1, 0]
    assert hungarian_match(torch.zeros(5, 0))[0].numel() == 0


def test_match_cost_selects_the_cells_that_predict_each_box():
    gt = torch.tensor([[10.0, 10, 50, 40], [100, 50, 140, 120]])
    gt_c = torch.tensor([[30.0, 25], [120, 85]])
    boxes = torch.tensor([[0.0, 0, 5, 5]] * 6)
    centres = torch.tensor([[2.0, 2]] * 6)
    boxes[4], centres[4] = gt[0], gt_c[0]
    boxes[1], centres[1] = gt[1] + 1, gt_c[1] + 1
    logits = torch.full((6, 10), -4.0)
    logits[4, 3], logits[1, 7] = 2.0, 2.0
    cost = match_cost(cls_logits=logits, boxes=boxes, centers=centres, gt_labels=torch.tensor([3, 7]), gt_boxes=gt,
                      gt_centers=gt_c, image_size=(160, 160), weights=MatchCosts())
    cells, gts = hungarian_match(cost)
    assert cells.tolist() == [4, 1] and gts.tolist() == [0, 1]


def synthetic_batch(b: int = 2, n: int = 2):
    boxes = [torch.tensor([[12.0, 1.0, 1.0, 4.0, 2.0, 1.6, 0.2, 0, 0], [9.0, -3.0, 1.0, 1.0, 0.8, 1.8, 0.0, 0, 0]]),
             torch.tensor([[8.0, -2.0, 1.2, 4.5, 2.0, 1.6, 1.2, 0, 0]])][:b]
    labels = [torch.tensor([0, 5]), torch.tensor([1])][:b]
    scale = torch.tensor([[0.25, 0, 0], [0, 0.25, 0], [0, 0, 1]], dtype=torch.float64)  # 640x480 -> 160x120
    geom = CameraGeometry(pix_T_cam=K.expand(b, n, 3, 3).clone(), post_T_img=scale.expand(b, n, 3, 3).clone(),
                          bev_T_cam=forward_camera().expand(b, n, 4, 4).clone())
    return boxes, labels, geom


def test_aux_head_forward_loss_backward_and_switches():
    torch.manual_seed(0)
    head = Aux2DHead(in_channels=16, mid_channels=32, stride=16)
    feats = torch.randn(2, 2, 16, 8, 10, requires_grad=True)
    out = head(feats)
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "cls_logits": (2, 2, 10, 8, 10), "centerness": (2, 2, 1, 8, 10), "ltrb": (2, 2, 4, 8, 10),
        "center_offset": (2, 2, 2, 8, 10)}
    assert torch.sigmoid(head.cls.bias).allclose(torch.tensor(0.01))
    boxes, labels, geom = synthetic_batch()
    losses = head.loss(out, boxes, labels, geom, (128, 160))
    assert set(losses) == {"loss_aux2d_cls", "loss_aux2d_l1", "loss_aux2d_giou", "loss_aux2d_center",
                           "loss_aux2d_heatmap"}
    assert all(torch.isfinite(v) and v > 0 for v in losses.values())
    sum(losses.values()).backward()
    assert torch.isfinite(feats.grad).all()
    off = Aux2DHead(in_channels=16, mid_channels=32, cls_weight=0.0, center_weight=0.0, heatmap_weight=0.0)
    assert set(off.loss(off(feats), boxes, labels, geom, (128, 160))) == {"loss_aux2d_l1", "loss_aux2d_giou"}
    empty = head.loss(out, [torch.zeros(0, 9)] * 2, [torch.zeros(0, dtype=torch.long)] * 2, geom, (128, 160))
    assert empty["loss_aux2d_l1"].item() == 0 and empty["loss_aux2d_cls"].item() > 0


@pytest.fixture
def one_thread():
    """Small-tensor training loops run 5-10x slower with 2 intra-op threads on a shared 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_aux_head_fits_a_fixed_target(one_thread):
    """A few Adam steps on one batch drive every sub-loss down (the head can learn its targets)."""
    torch.manual_seed(1)
    head = Aux2DHead(in_channels=8, mid_channels=32, stride=16)
    feats = torch.randn(2, 1, 8, 8, 10)
    boxes, labels, geom = synthetic_batch(n=1)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    first = None
    for _ in range(40):
        losses = head.loss(head(feats), boxes, labels, geom, (128, 160))
        total = sum(losses.values())
        first = first or {k: v.item() for k, v in losses.items()}
        opt.zero_grad()
        total.backward()
        opt.step()
    last = {k: v.item() for k, v in head.loss(head(feats), boxes, labels, geom, (128, 160)).items()}
    assert sum(last.values()) < 0.5 * sum(first.values())
    for k in ("loss_aux2d_l1", "loss_aux2d_giou", "loss_aux2d_center", "loss_aux2d_heatmap"):
        assert last[k] < 0.6 * first[k], (k, first[k], last[k])
    # the matched cells now predict their boxes and classes (QFL pulls the score towards the IoU)
    out = head(feats)
    pred_boxes, pred_centres = head.predicted_boxes(out, (128, 160))
    t = head.targets(boxes, labels, geom, (128, 160))[0][0]
    cls = out["cls_logits"][0, 0].flatten(1).T  # P, K
    cells, gts = hungarian_match(match_cost(cls_logits=cls, boxes=pred_boxes[0, 0], centers=pred_centres[0, 0],
                                            gt_labels=t.labels, gt_boxes=t.boxes, gt_centers=t.centers,
                                            image_size=(128, 160), weights=MatchCosts()))
    iou, _ = box_iou_giou(pred_boxes[0, 0, cells], t.boxes[gts], pairwise=False)
    assert iou.mean() > 0.4, iou  # about 0.1 at initialisation
    score = torch.sigmoid(cls[cells, t.labels[gts]])
    assert score.mean() > 0.1, score  # prior 0.01
