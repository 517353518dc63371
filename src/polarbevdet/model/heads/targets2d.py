"""2D targets of the auxiliary head: 3D GT boxes (BEV frame) projected into every augmented camera image.

Geometry (docs/conventions.md, `CameraGeometry`): a BEV point goes to the camera with `cam_T_bev =
bev_T_cam⁻¹`, to original-image pixels with `pix_T_cam`, to augmented-image pixels with `post_T_img`.
Pixel convention (as `polarbevdet.model.frustum`): integer coordinates are pixel centres, so an H × W image
spans [−½, W − ½) × [−½, H − ½).

Per box and camera (vectorised over both):
- the 12 edges of the cuboid are clipped to the half-space z_cam ≥ `near` (0.1 m) before projection, so a
  box that is partly behind the camera projects to the image of its visible part (projecting corners with
  z ≤ 0 would flip them through the optical centre);
- 2D box = bounds of the projected (clipped) vertices, clipped to the image [−½, W − ½] × [−½, H − ½];
- centre = projection of the 3D box centre; `center_valid` tells whether it lies inside the image;
- dropped: boxes whose centre is behind the camera (z_cam < near), with nothing in front of it, or whose
  clipped 2D box is smaller than `min_size` px (2, as the authors' `LoadAnnotations2D(min_size=2)`) in
  width or height;
- optional occlusion filter (`min_visible`, off by default): boxes painted near to far (by centre depth) on
  a raster of `occlusion_stride`-px cells, each box covering every cell it touches; a box whose window
  (those cells) is less than `min_visible` unpainted when its turn comes is dropped.
  The authors' painter (facts §6, `LoadAnnotations2D._filter_invisible`) keeps a box when at least one pixel
  of it is not covered by nearer boxes, and — a quirk of their zero-initialised index map — always keeps the
  farthest box while any pixel of the image is left unpainted. `min_visible=1e-6, occlusion_stride=1,
  keep_farthest=True` reproduces it (the official preset): on nuscenes-real-a it gives exactly the authors'
  per-camera counts, on the 82 real mini-val frames 98 % of their decisions (docs/heads.md, calibration).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from polarbevdet.geometry.projection import apply_homogeneous, cam_to_pixels, project_edges



@dataclass
class ImageTargets:
    """2D targets of one camera image; m = boxes kept for this image."""

    boxes: Tensor  # m, 4  x0, y0, x1, y1 in augmented-image pixels
    centers: Tensor  # m, 2  projected 3D centre (u, v) in pixels
    center_valid: Tensor  # m bool  centre inside the image
    labels: Tensor  # m int64
    depth: Tensor  # m  centre depth along the optical axis (m)
    index: Tensor  # m int64  index into the sample's GT boxes

    def __len__(self) -> int:
        return int(self.labels.shape[0])


def project_boxes(boxes: Tensor, labels: Tensor, *, bev_T_cam: Tensor, pix_T_cam: Tensor, post_T_img: Tensor,
                  image_size: tuple[int, int], min_size: float = 2.0, near: float = 0.1,
                  min_visible: float = 0.0, occlusion_stride: int = 8,
                  keep_farthest: bool = False) -> list[ImageTargets]:
    """One sample's GT boxes (M, 9) in BEV and cameras (N, ...) -> N ImageTargets (module docstring)."""
    h, w = image_size
    n_cam, m = bev_T_cam.shape[0], boxes.shape[0]
    dtype = torch.float64  # geometry in float64 (it is tiny): no rounding at 1600 px
    boxes = boxes.to(dtype)
    cam_T_bev = torch.linalg.inv(bev_T_cam.to(dtype))  # N, 4, 4
    k, post = pix_T_cam.to(dtype), post_T_img.to(dtype)
    centre_cam = apply_homogeneous(cam_T_bev, boxes[None, :, :3].expand(n_cam, m, 3))  # N, M, 3
    edges_uv, vis = project_edges(boxes, bev_T_cam=bev_T_cam, pix_T_cam=pix_T_cam, post_T_img=post_T_img,
                                  near=near)
    uv = edges_uv.reshape(n_cam, m, 24, 2)  # N, M, 24, 2
    ok = vis[..., None].expand(n_cam, m, 12, 2).reshape(n_cam, m, 24)
    big = torch.finfo(dtype).max
    lo = torch.where(ok[..., None], uv, torch.full_like(uv, big)).amin(dim=2)  # N, M, 2
    hi = torch.where(ok[..., None], uv, torch.full_like(uv, -big)).amax(dim=2)
    x0, y0 = lo[..., 0].clamp(-0.5, w - 0.5), lo[..., 1].clamp(-0.5, h - 0.5)
    x1, y1 = hi[..., 0].clamp(-0.5, w - 0.5), hi[..., 1].clamp(-0.5, h - 0.5)
    front = centre_cam[..., 2] >= near  # N, M
    safe_c = torch.where(front[..., None], centre_cam, centre_cam.new_tensor([0.0, 0.0, 1.0]))
    centre_uv = cam_to_pixels(k, post, safe_c)  # N, M, 2
    keep = front & ok.any(dim=2) & (x1 - x0 >= min_size) & (y1 - y0 >= min_size)
    box2d = torch.stack([x0, y0, x1, y1], dim=-1)  # N, M, 4
    cu, cv = centre_uv[..., 0], centre_uv[..., 1]
    inside = (cu >= -0.5) & (cu < w - 0.5) & (cv >= -0.5) & (cv < h - 0.5)
    out = []
    for n in range(n_cam):
        idx = torch.nonzero(keep[n]).squeeze(1)
        if min_visible > 0 and idx.numel():
            idx = _drop_occluded(idx, box2d[n], centre_cam[n, :, 2], (h, w), min_visible, occlusion_stride,
                                 keep_farthest)
        out.append(ImageTargets(boxes=box2d[n, idx].float(), centers=centre_uv[n, idx].float(),
                                center_valid=inside[n, idx], labels=labels[idx].long(),
                                depth=centre_cam[n, idx, 2].float(), index=idx))
    return out


def _drop_occluded(idx: Tensor, box2d: Tensor, depth: Tensor, image_size: tuple[int, int], min_visible: float,
                   stride: int, keep_farthest: bool = False) -> Tensor:
    """Painter's test on a coarse raster: keep boxes whose unpainted fraction is ≥ min_visible (+ the authors'
    farthest-box quirk with `keep_farthest`)."""
    h, w = image_size
    painted = torch.zeros((h + stride - 1) // stride, (w + stride - 1) // stride, dtype=torch.bool)
    kept = []
    order = idx[torch.argsort(depth[idx], stable=True)].tolist()  # near to far
    for i in order:
        x0, y0, x1, y1 = ((box2d[i] + 0.5) / stride).tolist()
        c0, r0 = int(x0), int(y0)
        c1, r1 = max(int(-(-x1 // 1)), c0 + 1), max(int(-(-y1 // 1)), r0 + 1)
        window = painted[r0:r1, c0:c1]
        if window.numel() and (~window).float().mean().item() >= min_visible:
            kept.append(i)
        painted[r0:r1, c0:c1] = True
    if keep_farthest and order and (not kept or kept[-1] != order[-1]) and not bool(painted.all()):
        kept.append(order[-1])
    return torch.as_tensor(sorted(kept), dtype=torch.long, device=idx.device)
