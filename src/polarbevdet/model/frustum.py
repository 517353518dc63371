"""Frustum geometry of the view transformer: depth bins, frustum points, and their place in the BEV frame.

Pixel convention (docs/conventions.md, OpenCV/nuScenes intrinsics): continuous pixel coordinates in which
integer values are pixel *centres*; pixel column j covers [j - 0.5, j + 0.5). A feature map of size Hf × Wf
computed from an H × W (augmented) image has strides s_y = H / Hf, s_x = W / Wf, and feature cell (i, j) covers
the pixels [j·s_x - 0.5, (j+1)·s_x - 0.5) × [i·s_y - 0.5, (i+1)·s_y - 0.5). Its centre is

    u_j = (j + 0.5)·s_x - 0.5,     v_i = (i + 0.5)·s_y - 0.5          (placement "centre", the default)

in augmented-image pixels. A LiDAR point projected to (u, v) belongs to cell (⌊(v + 0.5)/s_y⌋, ⌊(u + 0.5)/s_x⌋)
(`pixel_to_feature_cell`), the rule the depth target must use so that target and frustum agree.
The official code (facts §3.1, BEVDet heritage) instead uses end-aligned points `linspace(0, W - 1, Wf)`,
`linspace(0, H - 1, Hf)` (placement "official"): for 704 px / 44 cells the spacing is 16.35 px instead of 16,
the first column sits 7.5 px left of its cell centre and the last 7.5 px right of it, i.e. the frustum is
stretched by 2.2 % about the image centre (≈ 0.8° of azimuth at the image edges for nuScenes' ~70° lenses at
704 px, about half a 256-bin polar column).

Depth: bin k has the value d_k = start + k·step (official `arange(1, 52, 0.5)`, D = 102). The frustum places its
points at d_k. `DepthBins.bin_index` assigns a metric depth to a bin; "nearest" (default) makes bin k the interval
[d_k - step/2, d_k + step/2) centred on its frustum depth; "floor" is the official BEVDet/PolarBEVDet target
(bin k = [d_k, d_k + step)), which puts every frustum point at the near edge of its bin (mean bias -step/2).

All geometry is float64: binning float32 points moves points across polar cell edges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch

from polarbevdet.data.loading.batch import CameraGeometry

Placement = Literal["centre", "official"]


@dataclass(frozen=True)
class DepthBins:
    """Discrete depths of the categorical depth distribution (paper: 1–52 m, step 0.5 → 102 bins)."""

    start: float = 1.0
    stop: float = 52.0
    step: float = 0.5

    def __post_init__(self) -> None:
        if not (self.step > 0 and self.stop > self.start and self.start > 0):
            raise ValueError(f"DepthBins needs 0 < start < stop and step > 0, got {self}")

    @property
    def num_bins(self) -> int:
        """Number of values start + k·step < stop (as `arange(start, stop, step)`, exact for round ratios)."""
        ratio = (self.stop - self.start) / self.step
        return int(round(ratio)) if abs(ratio - round(ratio)) < 1e-9 else int(math.ceil(ratio))

    def values(self, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
        """(D,) frustum depths d_k = start + k·step (m)."""
        k = torch.arange(self.num_bins, dtype=torch.float64, device=device)
        return (self.start + k * self.step).to(dtype)

    def bin_index(self, depth: torch.Tensor, rounding: Literal["nearest", "floor"] = "nearest") -> torch.Tensor:
        """Metric depth (...) -> bin index (...) int64, -1 outside the bins (or depth ≤ 0 / non-finite).

        nearest: k = ⌊(d - start)/step + 1/2⌋, bins centred on their frustum depth (unbiased).
        floor:   k = ⌊(d - start)/step⌋, the official assignment (frustum depth = near edge of the bin).
        """
        u = (depth.to(torch.float64) - self.start) / self.step
        if rounding == "nearest":
            u = u + 0.5
        elif rounding != "floor":
            raise ValueError(f"rounding must be 'nearest' or 'floor', got {rounding!r}")
        k = torch.floor(torch.nan_to_num(u, nan=-1.0))
        ok = (k >= 0) & (k < self.num_bins) & (depth > 0) & torch.isfinite(depth)
        return torch.where(ok, k, torch.full_like(k, -1)).to(torch.int64)


def feature_pixel_centres(
    image_size: tuple[int, int], feature_size: tuple[int, int], placement: Placement = "centre"
) -> tuple[torch.Tensor, torch.Tensor]:
    """(v (Hf,), u (Wf,)) float64 augmented-image pixel coordinates of the frustum columns/rows (module doc)."""
    (h, w), (hf, wf) = _check_sizes(image_size, feature_size)
    if placement == "centre":
        u = (torch.arange(wf, dtype=torch.float64) + 0.5) * (w / wf) - 0.5
        v = (torch.arange(hf, dtype=torch.float64) + 0.5) * (h / hf) - 0.5
    elif placement == "official":
        u = torch.linspace(0, w - 1, wf, dtype=torch.float64)
        v = torch.linspace(0, h - 1, hf, dtype=torch.float64)
    else:
        raise ValueError(f"placement must be 'centre' or 'official', got {placement!r}")
    return v, u


def pixel_to_feature_cell(
    uv: torch.Tensor, image_size: tuple[int, int], feature_size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Augmented-image pixels uv (..., 2) -> (row, col, inside) of the feature cell containing them."""
    (h, w), (hf, wf) = _check_sizes(image_size, feature_size)
    uv = uv.to(torch.float64)
    col = torch.floor((uv[..., 0] + 0.5) / (w / wf))
    row = torch.floor((uv[..., 1] + 0.5) / (h / hf))
    inside = (col >= 0) & (col < wf) & (row >= 0) & (row < hf) & torch.isfinite(uv).all(dim=-1)
    row = torch.nan_to_num(row, nan=0.0).clamp(0, hf - 1).to(torch.int64)
    col = torch.nan_to_num(col, nan=0.0).clamp(0, wf - 1).to(torch.int64)
    return row, col, inside


def make_frustum(
    image_size: tuple[int, int],
    feature_size: tuple[int, int],
    depth_bins: DepthBins,
    *,
    placement: Placement = "centre",
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Frustum points (D, Hf, Wf, 3) of (u, v, d): augmented-image pixels (u right, v down) and depth d (m).

    image_size = (H, W) of the augmented network input, feature_size = (Hf, Wf) of the context/depth maps.
    """
    v, u = feature_pixel_centres(image_size, feature_size, placement)
    d = depth_bins.values()
    dd, vv, uu = torch.meshgrid(d, v, u, indexing="ij")  # D, Hf, Wf
    return torch.stack([uu, vv, dd], dim=-1).to(dtype)  # D, Hf, Wf, 3


def _pixel_to_bev_affine(geometry: CameraGeometry) -> tuple[torch.Tensor, torch.Tensor]:
    """(M, t) with p_bev = d · M @ (u, v, 1) + t for augmented pixels (u, v) at camera depth d. float64."""
    post_T_img = geometry.post_T_img.to(torch.float64)  # B, N, 3, 3
    pix_T_cam = geometry.pix_T_cam.to(torch.float64)  # B, N, 3, 3
    bev_T_cam = geometry.bev_T_cam.to(torch.float64)  # B, N, 4, 4
    m = bev_T_cam[..., :3, :3] @ torch.linalg.inv(pix_T_cam) @ torch.linalg.inv(post_T_img)  # B, N, 3, 3
    return m, bev_T_cam[..., :3, 3]  # B, N, 3, 3 / B, N, 3


def frustum_to_bev(frustum: torch.Tensor, geometry: CameraGeometry) -> torch.Tensor:
    """Frustum (D, Hf, Wf, 3) of (u, v, d) -> points (B, N, D, Hf, Wf, 3) in the BEV frame, float64.

    Undoes the image augmentation (post_T_img⁻¹), back-projects (u₀·d, v₀·d, d) with pix_T_cam⁻¹, then
    applies bev_T_cam (camera → key ego → origin shift → BDA): paper eq. 1 with T⁻¹ = bev_T_cam. Any leading
    shape (..., 3) of (u, v, d) works and gives (B, N, ..., 3).
    """
    m, t = _pixel_to_bev_affine(geometry)  # B, N, 3, 3 / B, N, 3
    f = frustum.to(device=m.device, dtype=torch.float64)  # ..., 3
    b, n = m.shape[:2]
    m_t, t = m.reshape(b * n, 3, 3).transpose(1, 2), t.reshape(b * n, 1, 1, 3)
    if f.dim() == 4 and bool((f[..., :2] == f[:1, ..., :2]).all()):  # a frustum: the same pixels at every depth
        uv = f[0, ..., :2].reshape(-1, 2)  # Hf·Wf, 2
        rays = torch.cat([uv, torch.ones_like(uv[:, :1])], dim=1) @ m_t  # B·N, Hf·Wf, 3  (per metre of depth)
        points = rays.unsqueeze(1) * f[..., 2].reshape(1, f.shape[0], -1, 1) + t  # B·N, D, Hf·Wf, 3
    else:
        uv1 = torch.cat([f[..., :2], torch.ones_like(f[..., :1])], dim=-1).reshape(-1, 3)  # P, 3
        points = (uv1 @ m_t).unsqueeze(1) * f.reshape(1, 1, -1, 3)[..., 2:] + t  # B·N, 1, P, 3
    return points.reshape(b, n, *f.shape)


def bev_to_pixels(points: torch.Tensor, geometry: CameraGeometry) -> torch.Tensor:
    """Inverse of `frustum_to_bev`: BEV points (B, N, ..., 3) -> (u, v, d) (B, N, ..., 3), float64.

    (u, v) are augmented-image pixels, d the camera depth (z); points behind the camera give d ≤ 0.
    """
    b, n = points.shape[:2]
    p = points.to(torch.float64).reshape(b, n, -1, 3)  # B, N, P, 3
    cam_T_bev = torch.linalg.inv(geometry.bev_T_cam.to(torch.float64))  # B, N, 4, 4  (BDA may scale: not Rᵀ)
    cam = torch.einsum("bnij,bnpj->bnpi", cam_T_bev[..., :3, :3], p) + cam_T_bev[:, :, None, :3, 3]  # B, N, P, 3
    k = geometry.post_T_img.to(torch.float64) @ geometry.pix_T_cam.to(torch.float64)  # B, N, 3, 3
    homog = torch.einsum("bnij,bnpj->bnpi", k, cam)  # B, N, P, 3  (u·d, v·d, d) for an affine post_T_img
    uvd = torch.cat([homog[..., :2] / homog[..., 2:], cam[..., 2:]], dim=-1)  # B, N, P, 3
    return uvd.reshape(points.shape)


def _check_sizes(image_size, feature_size) -> tuple[tuple[int, int], tuple[int, int]]:
    (h, w), (hf, wf) = (int(image_size[0]), int(image_size[1])), (int(feature_size[0]), int(feature_size[1]))
    if min(h, w, hf, wf) <= 0 or hf > h or wf > w:
        raise ValueError(f"image_size (H, W) = {image_size} and feature_size (Hf, Wf) = {feature_size} "
                         "are inconsistent")
    return (h, w), (hf, wf)


def reference_rig_geometry(
    batch_size: int = 1,
    *,
    image_size: tuple[int, int] = (256, 704),
    log: str = "n015-2018-07-24-11-22-45+0800",
    channels: tuple[str, ...] = (
        "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"
    ),
    source_size: tuple[int, int] = (900, 1600),
) -> CameraGeometry:
    """Geometry of a real nuScenes camera rig (package resource camera_calibrations.json), test-time augmented.

    The 1600 × 900 images are resized by W / 1600 (0.44 for 704 px) and bottom-cropped to `image_size`, as the
    authors' test pipeline; bev_T_cam = ego_T_cam (no origin shift, no BDA). For benchmarks, tools and tests.
    """
    from polarbevdet.geometry.transforms import make_transform
    from polarbevdet.resources import load_resource_json

    calib = {(c["log"], c["channel"]): c for c in load_resource_json("camera_calibrations.json")}
    h, w = image_size
    scale = w / source_size[1]
    crop_top = source_size[0] * scale - h  # bottom crop
    # pixel-centre convention: u' = s·(u + ½) - ½ - crop
    post = torch.tensor([[scale, 0, 0.5 * scale - 0.5], [0, scale, 0.5 * scale - 0.5 - crop_top], [0, 0, 1]],
                        dtype=torch.float64)
    pix, bev = [], []
    for ch in channels:
        if (log, ch) not in calib:
            raise ValueError(f"camera_calibrations.json has no {ch} for log {log}")
        c = calib[(log, ch)]
        pix.append(torch.tensor(c["camera_intrinsic"], dtype=torch.float64))
        bev.append(torch.from_numpy(make_transform(c["rotation_wxyz"], c["translation"])))
    n = len(channels)
    rep = lambda t: t.expand(batch_size, *t.shape).clone()  # noqa: E731
    return CameraGeometry(
        pix_T_cam=rep(torch.stack(pix)), post_T_img=rep(post.expand(n, 3, 3)), bev_T_cam=rep(torch.stack(bev))
    )
