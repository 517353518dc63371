"""Temporal-stereo geometry and the group-wise correlation cost volume (fast path beside its reference).

Pure functions, device-agnostic torch. Frames and pixels: docs/conventions.md; the equations: docs/stereo.md.

1. **Projection** (`stereo_projection`), float64. For a current camera n and a previous camera m of the same slot:
       A = post_T_img @ pix_T_cam                       (augmented intrinsics, last row (0, 0, 1))
       global_T_cam = global_T_bev @ bev_T_cam            (BDA cancels: the camera's rigid pose)
       prevcam_T_curcam = inv(global_T_cam_prev[m]) @ global_T_cam_cur[n]   (R, t)
   A current augmented pixel (u, v) at depth d (its camera z) is the point d·A_cur⁻¹(u, v, 1) of the current
   camera; in the previous augmented image it lands at q = d·L(u, v, 1) + τ with
       L = A_prev[m] R A_cur[n]⁻¹,  τ = A_prev[m] t,     (u', v') = q_xy / q_z,  z' = q_z (depth in camera m).
2. **Validity**: z' > 1e-5 m and the pixel inside the previous image, u' ∈ (−½, W − ½), v' ∈ (−½, H − ½)
   (integer pixels are centres; the authors' `|grid| < 1` in our pixel convention).
3. **Sampling** the previous stride-s features (H_s × W_s, cell j centred at pixel (j + ½)s − ½) bilinearly at
   x = (u' + ½)/s − ½, y = (v' + ½)/s − ½, zeros beyond the outer cell centres (grid_sample's
   align_corners=False, padding "zeros").
   `pixel_offset` δ (`stereo.pixel_grid`): 0 above; ½ is the authors' grid (their pixel centres at +½): the
   current cell j at pixel s·j + s/2, validity u' ∈ (0, W), sampling at x = u'/s − ½ (their u'/W·2 − 1 with
   align_corners=False). In general: cell centre (j + ½)s − ½ + δ, u' ∈ (−½ + δ, W − ½ + δ), x = (u' + ½ − δ)/s − ½.
4. **Group-wise correlation**: channels split into G groups, cost_g = Σ_{c in group g} f_cur,c · f_prev,c
   (the features are L2-normalised, so Σ_g cost_g is the cosine similarity). A point seen by several previous
   cameras gets the mean over them; a point seen by none gets 0.

`cost_volume` loops over the previous cameras and samples only the valid points (one F.grid_sample per slot and
previous camera on the list of its valid points; memory ∝ valid points × C, never B·N·M·K·H·W·C);
`cost_volume_reference` runs F.grid_sample densely on every hypothesis point of every (previous, current) camera
pair and masks. They agree to float rounding, values and gradients w.r.t. the current features, and a
four-corner gather (`bilinear_gather`) checks grid_sample's sampling convention (tests/model/test_stereo.py).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from polarbevdet.data.loading.batch import CameraGeometry
from polarbevdet.model.precision import float32_region

MIN_DEPTH = 1e-5  # metres: a projected point must be in front of the previous camera (the authors' 1e-5)


def augmented_intrinsics(geometry: CameraGeometry) -> torch.Tensor:
    """A = post_T_img @ pix_T_cam (B, N, 3, 3) float64: camera frame -> augmented homogeneous pixels."""
    return geometry.post_T_img.to(torch.float64) @ geometry.pix_T_cam.to(torch.float64)


def global_T_cam(geometry: CameraGeometry, global_T_bev: torch.Tensor) -> torch.Tensor:
    """(B, N, 4, 4) float64 camera poses: global_T_bev (B, 4, 4) @ bev_T_cam (B, N, 4, 4)."""
    g = global_T_bev.to(torch.float64)
    return g.unsqueeze(1) @ geometry.bev_T_cam.to(device=g.device, dtype=torch.float64)  # B, N, 4, 4


def stereo_projection(cur: CameraGeometry, cur_global_T_bev: torch.Tensor, prev: CameraGeometry,
                      prev_global_T_bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(L (B, M, N, 3, 3), τ (B, M, N, 3)) float64 with q = d·L(u, v, 1) + τ (module doc, step 1)."""
    a_cur = augmented_intrinsics(cur)  # B, N, 3, 3
    a_prev = augmented_intrinsics(prev).to(a_cur.device)  # B, M, 3, 3
    g_cur = global_T_cam(cur, cur_global_T_bev)  # B, N, 4, 4
    g_prev = global_T_cam(prev, prev_global_T_bev).to(a_cur.device)  # B, M, 4, 4
    rel = torch.linalg.solve(g_prev.unsqueeze(2), g_cur.unsqueeze(1))  # B, M, N, 4, 4  prevcam_T_curcam
    lin = a_prev.unsqueeze(2) @ rel[..., :3, :3] @ torch.linalg.inv(a_cur).unsqueeze(1)  # B, M, N, 3, 3
    tau = (a_prev.unsqueeze(2) @ rel[..., :3, 3:]).squeeze(-1)  # B, M, N, 3
    return lin, tau


def stride_pixels(image_size: tuple[int, int], stride_size: tuple[int, int], *,
                  device: torch.device | str | None = None, pixel_offset: float = 0.0) -> torch.Tensor:
    """(H_s·W_s, 3) float64 homogeneous augmented-image pixels (u, v, 1) of the stride-s cell centres, row-major
    (+ `pixel_offset`: ½ for the authors' grid, the module doc)."""
    (h, w), (hs, ws) = image_size, (int(stride_size[0]), int(stride_size[1]))  # ints, also from a traced shape
    u = (torch.arange(ws, dtype=torch.float64, device=device) + 0.5) * (w / ws) - 0.5  # W_s
    v = (torch.arange(hs, dtype=torch.float64, device=device) + 0.5) * (h / hs) - 0.5  # H_s
    if pixel_offset:
        u, v = u + pixel_offset, v + pixel_offset
    vv, uu = torch.meshgrid(v, u, indexing="ij")  # H_s, W_s
    return torch.stack([uu, vv, torch.ones_like(uu)], dim=-1).reshape(-1, 3)  # H_s·W_s, 3


def project_points(lin: torch.Tensor, tau: torch.Tensor, pixels: torch.Tensor,
                   depths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One previous camera: lin (B, N, 3, 3), tau (B, N, 3), pixels (P, 3), depths (B, N, K, P) metres
    -> (u', v', z') each (B, N, K, P) float64 in the previous augmented image."""
    base = torch.einsum("bnij,pj->bnpi", lin, pixels)  # B, N, P, 3  (the point per metre of depth)
    q = depths.to(torch.float64).unsqueeze(-1) * base.unsqueeze(2) + tau[:, :, None, None, :]  # B, N, K, P, 3
    z = q[..., 2]  # B, N, K, P
    safe = torch.where(z > MIN_DEPTH, z, torch.ones_like(z))
    return q[..., 0] / safe, q[..., 1] / safe, z


def _valid_and_cells(u: torch.Tensor, v: torch.Tensor, z: torch.Tensor, image_size: tuple[int, int],
                     stride_size: tuple[int, int], pixel_offset: float = 0.0
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(valid, x, y): the module doc's steps 2-3; x, y fractional cells of the previous stride-s map."""
    (h, w), (hs, ws) = image_size, stride_size
    if pixel_offset:  # the authors' grid: pixel p of theirs is our p - δ
        u, v = u - pixel_offset, v - pixel_offset
    valid = (z > MIN_DEPTH) & (u > -0.5) & (u < w - 0.5) & (v > -0.5) & (v < h - 0.5)
    return valid, (u + 0.5) * (ws / w) - 0.5, (v + 0.5) * (hs / h) - 0.5


def bilinear_gather(flat: torch.Tensor, base: torch.Tensor, x: torch.Tensor, y: torch.Tensor,
                    size: tuple[int, int]) -> torch.Tensor:
    """The obviously-correct bilinear sample of step 3: rows of `flat` (maps·H_s·W_s, C) at fractional cells (x, y)
    (P,) of the map starting at row `base` (P,) int64, zeros beyond the outer cell centres -> (P, C)."""
    hs, ws = size
    x0, y0 = torch.floor(x), torch.floor(y)  # P
    out = flat.new_zeros(x.shape[0], flat.shape[1])  # P, C
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        cx, cy = x0 + dx, y0 + dy  # P
        weight = (1 - (x - cx).abs()) * (1 - (y - cy).abs())  # P  bilinear weight of this corner
        inside = (cx >= 0) & (cx <= ws - 1) & (cy >= 0) & (cy <= hs - 1)
        idx = base + (cy.clamp(0, hs - 1) * ws + cx.clamp(0, ws - 1)).to(torch.int64)  # P
        out = out + flat.index_select(0, idx) * torch.where(inside, weight, 0.0).to(flat.dtype).unsqueeze(1)
    return out


def cost_volume(cur_features: torch.Tensor, prev_features: torch.Tensor, lin: torch.Tensor, tau: torch.Tensor,
                depths: torch.Tensor, *, groups: int, image_size: tuple[int, int],
                pixel_offset: float = 0.0) -> torch.Tensor:
    """Group-wise correlation of the current features with the previous frame's at every hypothesis.

    cur_features (B, N, C, H_s, W_s) (gradients flow), prev_features (B, M, C, H_s, W_s) (detached), lin / tau from
    `stereo_projection`, depths (B, N, K, H_s, W_s) metres -> (B, N, G, K, H_s, W_s) in the features' dtype, at
    least float32 (half-precision features under autocast are sampled and correlated in float32, autocast off:
    `model.precision.POLICY`).
    """
    with float32_region(cur_features.device):
        return _cost_volume(cur_features, prev_features, lin, tau, depths, groups=groups, image_size=image_size,
                            pixel_offset=pixel_offset)


def _cost_volume(cur_features: torch.Tensor, prev_features: torch.Tensor, lin: torch.Tensor, tau: torch.Tensor,
                 depths: torch.Tensor, *, groups: int, image_size: tuple[int, int],
                 pixel_offset: float = 0.0) -> torch.Tensor:
    cur_features = cur_features.to(torch.promote_types(cur_features.dtype, torch.float32))
    b, n, c, hs, ws = cur_features.shape
    m, k = prev_features.shape[1], depths.shape[2]
    if c % groups:
        raise ValueError(f"{c} stereo channels do not split into {groups} groups")
    pixels = stride_pixels(image_size, (hs, ws), device=lin.device, pixel_offset=pixel_offset)  # P, 3
    d = depths.reshape(b, n, k, hs * ws)  # B, N, K, P
    cur_flat = cur_features.permute(0, 1, 3, 4, 2).reshape(-1, c)  # B·N·H_s·W_s, C
    prev = prev_features.to(cur_features.dtype)  # B, M, C, H_s, W_s
    total = cur_features.new_zeros(b * n * k * hs * ws, groups)  # B·N·K·P, G
    count = torch.zeros(b * n * k * hs * ws, dtype=torch.int64, device=cur_features.device)  # B·N·K·P
    for cam in range(m):
        u, v, z = project_points(lin[:, cam], tau[:, cam], pixels, d)  # B, N, K, P each
        valid, x, y = _valid_and_cells(u, v, z, image_size, (hs, ws), pixel_offset)
        point = valid.reshape(-1).nonzero().squeeze(1)  # V  flat (b, n, k, p) of the valid points
        if point.numel() == 0:
            continue
        bi = point // (n * k * hs * ws)  # V  slot (ascending: nonzero is row-major)
        pix = point % (hs * ws)  # V  stride-s cell (row-major)
        ni = (point // (k * hs * ws)) % n  # V  current camera
        gx = (2 * x.reshape(-1)[point] + 1) / ws - 1  # V  normalised (align_corners=False)
        gy = (2 * y.reshape(-1)[point] + 1) / hs - 1
        grid = torch.stack([gx, gy], dim=-1).to(cur_features.dtype)  # V, 2
        per_slot = torch.bincount(bi, minlength=b).tolist()  # B  valid points of each slot
        sampled = torch.cat([
            F.grid_sample(prev[s, cam].unsqueeze(0), g.view(1, -1, 1, 2), mode="bilinear", padding_mode="zeros",
                          align_corners=False).view(c, -1).T  # V_s, C
            for s, g in enumerate(grid.split(per_slot)) if g.shape[0]])  # V, C
        current = cur_flat.index_select(0, (bi * n + ni) * hs * ws + pix)  # V, C
        corr = (current * sampled).reshape(-1, groups, c // groups).sum(dim=2)  # V, G
        total = total.index_add(0, point, corr)
        count = count + valid.reshape(-1).to(torch.int64)
    mean = total / count.clamp_min(1).to(total.dtype).unsqueeze(1)  # B·N·K·P, G
    return mean.reshape(b, n, k, hs, ws, groups).permute(0, 1, 5, 2, 3, 4)  # B, N, G, K, H_s, W_s


def cost_volume_reference(cur_features: torch.Tensor, prev_features: torch.Tensor, lin: torch.Tensor,
                          tau: torch.Tensor, depths: torch.Tensor, *, groups: int,
                          image_size: tuple[int, int], pixel_offset: float = 0.0) -> torch.Tensor:
    """The obviously-correct dense version of `cost_volume`: for every (previous m, current n) camera pair,
    F.grid_sample of the whole previous map at every hypothesis point, masked by validity, averaged over m."""
    with float32_region(cur_features.device):
        return _cost_volume_reference(cur_features, prev_features, lin, tau, depths, groups=groups,
                                      image_size=image_size, pixel_offset=pixel_offset)


def _cost_volume_reference(cur_features: torch.Tensor, prev_features: torch.Tensor, lin: torch.Tensor,
                           tau: torch.Tensor, depths: torch.Tensor, *, groups: int,
                           image_size: tuple[int, int], pixel_offset: float = 0.0) -> torch.Tensor:
    cur_features = cur_features.to(torch.promote_types(cur_features.dtype, torch.float32))
    b, n, c, hs, ws = cur_features.shape
    m, k = prev_features.shape[1], depths.shape[2]
    pixels = stride_pixels(image_size, (hs, ws), device=lin.device, pixel_offset=pixel_offset)  # P, 3
    out = cur_features.new_zeros(b, n, groups, k, hs, ws)
    count = cur_features.new_zeros(b, n, 1, k, hs, ws)
    for cam in range(m):
        u, v, z = project_points(lin[:, cam], tau[:, cam], pixels, depths.reshape(b, n, k, hs * ws))  # B, N, K, P
        valid, x, y = _valid_and_cells(u, v, z, image_size, (hs, ws), pixel_offset)
        for ci in range(n):
            gx = (2 * x[:, ci] + 1) / ws - 1  # B, K, P  normalised, align_corners=False
            gy = (2 * y[:, ci] + 1) / hs - 1
            grid = torch.stack([gx, gy], dim=-1).reshape(b, k * hs, ws, 2).to(cur_features.dtype)  # B, K·H_s, W_s, 2
            sampled = F.grid_sample(prev_features[:, cam].to(cur_features.dtype), grid, mode="bilinear",
                                    padding_mode="zeros", align_corners=False)  # B, C, K·H_s, W_s
            sampled = sampled.reshape(b, c, k, hs, ws)
            prod = (cur_features[:, ci].unsqueeze(2) * sampled).reshape(b, groups, c // groups, k, hs, ws).sum(2)
            mask = valid[:, ci].reshape(b, 1, k, hs, ws).to(cur_features.dtype)  # B, 1, K, H_s, W_s
            out[:, ci] = out[:, ci] + prod * mask
            count[:, ci] = count[:, ci] + mask
    return out / count.clamp_min(1)  # B, N, G, K, H_s, W_s
