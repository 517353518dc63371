"""Camera rendering with a z-buffer: textured ground plane, sky, contact shadows and shaded box faces.

Vectorised numpy; no ray tracing of every pixel against every box. Each visible face is a planar quad, so
the pixels inside its screen rectangle map to face coordinates by one homography: with the face
P(a, b) = C0 + a E1 + b E2 in the camera frame, pixel ~ K [E1 E2 C0] (a, b, 1)^T, and the camera depth is
affine in (a, b). The ground is the plane z = 0, intersected per pixel with one affine map of the pixel
grid. Pixel (row i, column j) samples the ray through (u, v) = (j + 0.5, i + 0.5) of the intrinsics K.

Outputs per camera: the RGB image, the depth (camera z) of every pixel (inf for sky), the id of the object
seen in each pixel (actor index, -1 background, -2 ground, -3 sky) and, for the visibility, each actor's
silhouette area (pixels its faces cover before occlusion by anything else).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from polarbevdet.data.synthetic.materials import face_albedo, sky_colour
from polarbevdet.data.synthetic.parts import CuboidSet
from polarbevdet.data.synthetic.world import SceneWorld

NEAR = 0.15  # m
FAR = 400.0  # m: the ground is drawn up to here, then the haze takes over
SMALL_FACE = 900  # px: faces with smaller screen rectangles are drawn together in one batch
ID_BACKGROUND, ID_GROUND, ID_SKY = -1, -2, -3

# Faces of a unit cuboid: (origin corner, edge 1, edge 2) in half-size units; outward normal = e1 x e2.
_FACE_O = np.array([[1, -1, -1], [-1, 1, -1], [1, 1, -1], [-1, -1, -1], [-1, -1, 1], [-1, 1, -1]], np.float64)
_FACE_E1 = np.array([[0, 2, 0], [0, -2, 0], [-2, 0, 0], [2, 0, 0], [2, 0, 0], [2, 0, 0]], np.float64)
_FACE_E2 = np.array([[0, 0, 2], [0, 0, 2], [0, 0, 2], [0, 0, 2], [0, 2, 0], [0, -2, 0]], np.float64)
_FACE_N = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)


@dataclass
class CameraView:
    """One camera at one instant: intrinsics of the rendered size and the global -> camera transform."""

    pix_T_cam: np.ndarray  # 3, 3
    cam_T_global: np.ndarray  # 4, 4
    width: int
    height: int


@dataclass
class Rendered:
    planar: np.ndarray  # 3, H, W uint8 (RGB planes)
    depth: np.ndarray  # H, W float32 (inf where sky)
    ids: np.ndarray  # H, W int32
    silhouette: dict[int, int]  # actor index -> pixels covered before occlusion

    @property
    def image(self) -> np.ndarray:
        """H, W, 3 uint8 RGB."""
        return np.ascontiguousarray(self.planar.transpose(1, 2, 0))

    def pil_image(self):
        from PIL import Image

        return Image.merge("RGB", [Image.fromarray(p) for p in self.planar])


def face_geometry(cub: CuboidSet) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Global-frame faces of all cuboids: origin (N, 6, 3), e1, e2 (N, 6, 3), unit normals (N, 6, 3)."""
    half = 0.5 * cub.size  # N, 3
    c, s = np.cos(cub.yaw), np.sin(cub.yaw)
    rot = np.zeros((len(cub), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0

    def world(v: np.ndarray, translate: bool) -> np.ndarray:
        local = v[None, :, :] * half[:, None, :]  # N, 6, 3
        out = np.einsum("nij,nfj->nfi", rot, local)
        return out + cub.center[:, None, :] if translate else out

    normals = np.einsum("nij,fj->nfi", rot, _FACE_N)
    return world(_FACE_O, True), world(_FACE_E1, False), world(_FACE_E2, False), normals


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Clip a camera-frame polygon (k, 3) to z >= NEAR (Sutherland-Hodgman against one plane)."""
    out = []
    k = poly.shape[0]
    for i in range(k):
        p, q = poly[i], poly[(i + 1) % k]
        pin, qin = p[2] >= NEAR, q[2] >= NEAR
        if pin:
            out.append(p)
        if pin != qin:
            f = (NEAR - p[2]) / (q[2] - p[2])
            out.append(p + f * (q - p))
    return np.array(out).reshape(-1, 3)


class Renderer:
    """Renders views of one scene; keeps per-resolution pixel grids."""

    def __init__(self, world: SceneWorld, width: int, height: int) -> None:
        self.world = world
        self.width, self.height = width, height
        self.us = np.arange(width, dtype=np.float32) + np.float32(0.5)
        self.vs = np.arange(height, dtype=np.float32) + np.float32(0.5)
        self.pixel_index = np.arange(width * height, dtype=np.int64).reshape(height, width)

    # -- ground and sky ------------------------------------------------------------------------------
    def _background(self, view: CameraView, color: np.ndarray, depth: np.ndarray, ids: np.ndarray) -> None:
        """Sky and ground (z = 0) over the whole image; boxes are drawn over it afterwards (they stand on the
        ground, so the ground never occludes them). Dense row slabs: rows [0, r1) hold all sky pixels, rows
        [r0, H) all ground pixels."""
        light = self.world.lighting
        global_T_cam = np.linalg.inv(view.cam_T_global)
        m = (global_T_cam[:3, :3] @ np.linalg.inv(view.pix_T_cam)).astype(np.float32)  # pixel -> ray (cam z = 1)
        o = global_T_cam[:3, 3]
        u, v = self.us[None, :], self.vs[:, None]
        dz = m[2, 0] * u + (m[2, 1] * v + m[2, 2])  # H, W
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(-o[2]) / dz  # camera depth of the ground point
        ground = (dz < 0) & (t < FAR)
        rows = np.nonzero(ground.any(axis=1))[0]
        r0 = int(rows.min()) if rows.size else self.height
        rows = np.nonzero((~ground).any(axis=1))[0]
        r1 = int(rows.max()) + 1 if rows.size else 0
        if r1 > 0:  # the sky is smooth: evaluate it on a 4x coarser grid and repeat
            us, vs = u[:, ::4] + np.float32(1.5), v[:r1:4] + np.float32(1.5)
            dx = m[0, 0] * us + (m[0, 1] * vs + m[0, 2])
            dy = m[1, 0] * us + (m[1, 1] * vs + m[1, 2])
            dzs = m[2, 0] * us + (m[2, 1] * vs + m[2, 2])
            sky = sky_colour(dzs / np.sqrt(dx * dx + dy * dy + dzs * dzs), light.sky_zenith, light.sky_horizon)
            color[:, :r1] = np.repeat(np.repeat(sky, 4, axis=1), 4, axis=2)[:, :r1, : self.width]
            ids[:r1] = ID_SKY
        if r0 < self.height:
            vg = v[r0:]
            tg = np.where(ground[r0:], t[r0:], np.float32(FAR))
            # coordinates relative to the road origin keep float32 precise
            gx = np.float32(o[0] - self.world.road.origin[0]) + tg * (m[0, 0] * u + (m[0, 1] * vg + m[0, 2]))
            gy = np.float32(o[1] - self.world.road.origin[1]) + tg * (m[1, 0] * u + (m[1, 1] * vg + m[1, 2]))
            s_road, t_road = self.world.road.to_road_relative(gx.reshape(-1), gy.reshape(-1))
            albedo, _ = self.world.ground.albedo(s_road, t_road)
            shade = np.float32(light.ambient + light.diffuse * max(light.sun[2], 0.0))
            col = self._haze(albedo * shade, tg.reshape(-1)).reshape(3, -1, self.width)
            g = ground[r0:]
            color[:, r0:] = np.where(g[None], col, color[:, r0:])
            depth[r0:] = np.where(g, tg, depth[r0:])
            ids[r0:] = np.where(g, np.int32(ID_GROUND), ids[r0:])

    def _haze(self, col: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """Aerial perspective: (3, k) colours fade to the haze colour with distance (k,)."""
        light = self.world.lighting
        e = np.exp(dist.astype(np.float32) * np.float32(-1.0 / light.haze_distance))
        haze = light.haze.astype(np.float32)[:, None]
        return haze + (col - haze) * e[None, :]

    # -- quads ---------------------------------------------------------------------------------------
    def _quad_pixels(self, view: CameraView, c0: np.ndarray, e1: np.ndarray, e2: np.ndarray):
        """Screen rectangle and face coordinates of a camera-frame quad; None if it covers no pixel."""
        corners = np.stack([c0, c0 + e1, c0 + e1 + e2, c0 + e2])
        if (corners[:, 2] < NEAR).any():
            corners = _clip_near(corners)
            if corners.shape[0] < 3:
                return None
        k = view.pix_T_cam
        uvw = corners @ k.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        x0 = max(int(np.floor(uv[:, 0].min() - 0.5)), 0)
        x1 = min(int(np.ceil(uv[:, 0].max() + 0.5)), self.width)
        y0 = max(int(np.floor(uv[:, 1].min() - 0.5)), 0)
        y1 = min(int(np.ceil(uv[:, 1].max() + 0.5)), self.height)
        if x1 <= x0 or y1 <= y0:
            return None
        h = k @ np.stack([e1, e2, c0], axis=1)
        try:
            hi = np.linalg.inv(h)
        except np.linalg.LinAlgError:
            return None
        u, v = self.us[None, x0:x1], self.vs[y0:y1, None]
        qw = hi[2, 0] * u + (hi[2, 1] * v + hi[2, 2])
        with np.errstate(divide="ignore", invalid="ignore"):
            a = (hi[0, 0] * u + (hi[0, 1] * v + hi[0, 2])) / qw
            b = (hi[1, 0] * u + (hi[1, 1] * v + hi[1, 2])) / qw
        z = c0[2] + a * e1[2] + b * e2[2]
        inside = (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (z > NEAR)
        return (y0, y1, x0, x1), a, b, z, inside

    def _shadows(self, view: CameraView, t: float, color: np.ndarray, ids: np.ndarray) -> None:
        """Soft dark blobs on the ground under each object (contact shadows); only ground pixels change."""
        n = len(self.world.actors)
        if n == 0:
            return
        x, y, _, yaw = self.world.actor_poses(t)
        wl = np.array([a.size_wlh[:2] for a in self.world.actors]) + 0.3  # N, 2 (w, l) with a margin
        c, s = np.cos(yaw), np.sin(yaw)
        fx = np.stack([c, s, np.zeros(n)], 1) * wl[:, 1:2]
        fy = np.stack([-s, c, np.zeros(n)], 1) * wl[:, 0:1]
        origin = np.stack([x, y, np.zeros(n)], 1) - 0.5 * (fx + fy)
        r, tr = view.cam_T_global[:3, :3], view.cam_T_global[:3, 3]
        c0, e1, e2 = origin @ r.T + tr, fx @ r.T, fy @ r.T
        quad = np.stack([c0, c0 + e1, c0 + e1 + e2, c0 + e2], 1)  # N, 4, 3
        k = view.pix_T_cam
        qx, qy, qz = quad[..., 0], quad[..., 1], quad[..., 2]
        out = ((k[0, 0] * qx + k[0, 2] * qz < 0).all(-1) | (k[0, 0] * qx + (k[0, 2] - self.width) * qz > 0).all(-1)
               | (k[1, 1] * qy + k[1, 2] * qz < 0).all(-1) | (k[1, 1] * qy + (k[1, 2] - self.height) * qz > 0).all(-1)
               | (qz < NEAR).all(-1) | (np.linalg.norm(c0, axis=1) > 120.0))
        racks = np.array([a.kind == "bicycle_rack" for a in self.world.actors])
        for i in np.nonzero(~out & ~racks)[0]:
            q = self._quad_pixels(view, c0[i], e1[i], e2[i])
            if q is None:
                continue
            (y0, y1, x0, x1), qa, qb, _, inside = q
            m = inside & (ids[y0:y1, x0:x1] == ID_GROUND)
            if not m.any():
                continue
            l_, w_ = wl[i, 1], wl[i, 0]
            edge = np.minimum(np.minimum(qa[m], 1 - qa[m]) * l_, np.minimum(qb[m], 1 - qb[m]) * w_)
            f = (1.0 - 0.55 * np.clip(edge / 0.35, 0.0, 1.0)).astype(np.float32)
            for ch in range(3):
                view_c = color[ch, y0:y1, x0:x1]
                view_c[m] *= f

    def _visible_faces(self, view: CameraView, cub: CuboidSet):
        """Front-facing faces of the cuboids that can cover a pixel, nearest first, with their homographies.

        Returns (cuboid index, face index, rect (F, 4), inverse homography (F, 3, 3), c0, e1, e2 camera-frame,
        lambert (F,)); faces crossing the near plane get their rectangle from the clipped polygon.
        """
        r, tr = view.cam_T_global[:3, :3], view.cam_T_global[:3, 3]
        k = view.pix_T_cam
        cam_center = -r.T @ tr
        dist = np.linalg.norm(cub.center - cam_center, axis=1) - 0.5 * np.linalg.norm(cub.size, axis=1)
        keep = np.nonzero(dist < FAR * 0.6)[0]
        if keep.size == 0:
            return None
        sub = CuboidSet(*(getattr(cub, f)[keep] for f in (
            "center", "size", "yaw", "pattern", "col_a", "col_b", "prm", "reflect", "owner")))
        o, e1, e2, nrm = face_geometry(sub)
        oc = o @ r.T + tr  # K, 6, 3 camera frame
        e1c, e2c = e1 @ r.T, e2 @ r.T
        quad = np.stack([oc, oc + e1c, oc + e1c + e2c, oc + e2c], axis=2)  # K, 6, 4, 3
        # frustum culling with the four side planes through the optical centre and the near plane
        x, y, z = quad[..., 0], quad[..., 1], quad[..., 2]
        fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
        outside = ((fx * x + cx * z < 0).all(-1) | (fx * x + (cx - self.width) * z > 0).all(-1)
                   | (fy * y + cy * z < 0).all(-1) | (fy * y + (cy - self.height) * z > 0).all(-1)
                   | (z < NEAR).all(-1))
        front = (np.einsum("kfi,kfi->kf", nrm @ r.T, oc) < -1e-9) & ~outside
        kk, ff = np.nonzero(front)
        if kk.size == 0:
            return None
        c0, a1, a2 = oc[kk, ff], e1c[kk, ff], e2c[kk, ff]
        len1, len2 = np.linalg.norm(a1, axis=1), np.linalg.norm(a2, axis=1)
        # split faces whose screen rectangle is much larger than the face (long kerbs and walls seen at a
        # grazing angle) into strips, so that few pixels are tested in vain
        q = quad[kk, ff]
        crossing = (q[..., 2] < NEAR).any(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = q @ k.T
            uv = uvw[..., :2] / uvw[..., 2:3]
        span = uv.max(1) - uv.min(1)
        rect_area = span[:, 0] * span[:, 1]
        x_, y_ = uv[..., 0], uv[..., 1]
        quad_area = 0.5 * np.abs((x_ * np.roll(y_, -1, 1) - np.roll(x_, -1, 1) * y_).sum(1))
        scr1 = np.linalg.norm(uv[:, 1] - uv[:, 0], axis=1)
        scr2 = np.linalg.norm(uv[:, 3] - uv[:, 0], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            n_split = np.where((rect_area > 1500) & (rect_area > 3 * quad_area),
                               np.ceil(rect_area / np.maximum(quad_area, 1.0) / 2.0), 1.0)
            along1 = scr1 >= scr2
        n_split = np.where(crossing, np.ceil(np.maximum(len1, len2) / 3.0), n_split)
        along1 = np.where(crossing, len1 >= len2, along1)
        n_split = np.clip(np.nan_to_num(n_split, nan=1.0), 1, 32).astype(np.int64)
        rep = np.repeat(np.arange(kk.size), n_split)
        piece = np.arange(rep.size) - np.repeat(np.cumsum(n_split) - n_split, n_split)
        nrep, al = n_split[rep], along1[rep]
        frac0 = (piece / nrep)[:, None]
        c0 = c0[rep] + np.where(al[:, None], a1[rep], a2[rep]) * frac0
        a1 = np.where(al[:, None], a1[rep] / nrep[:, None], a1[rep])
        a2 = np.where(al[:, None], a2[rep], a2[rep] / nrep[:, None])
        kk, ff, len1, len2 = kk[rep], ff[rep], len1[rep], len2[rep]
        # texture coordinates of the strip within its face: metres = scale * (a or b) + offset
        tex = np.stack([np.where(al, len1 / nrep, len1), np.where(al, len1 * piece / nrep, 0.0),
                        np.where(al, len2, len2 / nrep), np.where(al, 0.0, len2 * piece / nrep), len1, len2], 1)
        q = np.stack([c0, c0 + a1, c0 + a1 + a2, c0 + a2], axis=1)  # F, 4, 3
        zmax = q[..., 2].max(1)
        keep_f = zmax > NEAR
        kk, ff, c0, a1, a2, tex, q = kk[keep_f], ff[keep_f], c0[keep_f], a1[keep_f], a2[keep_f], tex[keep_f], q[keep_f]
        crossing = (q[..., 2] < NEAR).any(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = q @ k.T
            uv = uvw[..., :2] / uvw[..., 2:3]
        rect = np.stack([np.floor(uv[..., 1].min(-1) - 0.5), np.ceil(uv[..., 1].max(-1) + 0.5),
                         np.floor(uv[..., 0].min(-1) - 0.5), np.ceil(uv[..., 0].max(-1) + 0.5)], axis=1)
        for j in np.nonzero(crossing)[0]:
            poly = _clip_near(q[j])
            if poly.shape[0] < 3:
                rect[j] = (0, 0, 0, 0)
                continue
            pw = poly @ k.T
            puv = pw[:, :2] / pw[:, 2:3]
            rect[j] = (np.floor(puv[:, 1].min() - 0.5), np.ceil(puv[:, 1].max() + 0.5),
                       np.floor(puv[:, 0].min() - 0.5), np.ceil(puv[:, 0].max() + 0.5))
        rect[:, 0:2] = np.clip(rect[:, 0:2], 0, self.height)
        rect[:, 2:4] = np.clip(rect[:, 2:4], 0, self.width)
        ok = (rect[:, 1] > rect[:, 0]) & (rect[:, 3] > rect[:, 2])
        kk, ff, rect, c0, a1, a2, tex = kk[ok], ff[ok], rect[ok].astype(np.int64), c0[ok], a1[ok], a2[ok], tex[ok]
        h = np.einsum("ij,fjk->fik", k, np.stack([a1, a2, c0], axis=2))
        det = np.linalg.det(h)
        good = np.abs(det) > 1e-12 * np.abs(h).max(axis=(1, 2)) ** 3
        kk, ff, rect, c0, a1, a2, h, tex = (kk[good], ff[good], rect[good], c0[good], a1[good], a2[good], h[good],
                                            tex[good])
        hi = np.linalg.inv(h)
        order = np.argsort(np.linalg.norm(c0 + 0.5 * (a1 + a2), axis=1), kind="stable")
        light = self.world.lighting
        lam = light.ambient + light.diffuse * np.clip(nrm[kk, ff] @ light.sun, 0.0, None)
        return (keep[kk][order], ff[order], rect[order], hi[order], c0[order], a1[order], a2[order], lam[order],
                tex[order])

    def render(self, view: CameraView, cub: CuboidSet, t: float) -> Rendered:
        """Render the cuboids (global frame, posed at time t) and the ground from one camera."""
        hgt, wid = self.height, self.width
        color = np.zeros((3, hgt, wid), np.float32)  # planar
        depth = np.full((hgt, wid), np.inf, np.float32)
        ids = np.full((hgt, wid), ID_BACKGROUND, np.int32)
        self._background(view, color, depth, ids)
        sil = _Silhouettes(hgt * wid)
        faces = self._visible_faces(view, cub) if len(cub) else None
        if faces is not None:
            ci, ff, rect, hi, c0, e1, e2, lam, tex = faces
            hi, c0, e1, e2 = (x.astype(np.float32) for x in (hi, c0, e1, e2))
            area = (rect[:, 1] - rect[:, 0]) * (rect[:, 3] - rect[:, 2])
            big = area > SMALL_FACE
            for j in np.nonzero(big)[0]:
                self._draw_face(cub, int(ci[j]), int(ff[j]), rect[j], hi[j], c0[j], e1[j], e2[j], float(lam[j]),
                                tex[j], color, depth, ids, sil)
            small = np.nonzero(~big)[0]
            if small.size:
                self._draw_small(cub, ci[small], ff[small], rect[small], hi[small], c0[small], e1[small], e2[small],
                                 lam[small], tex[small], color, depth, ids, sil)
        self._shadows(view, t, color, ids)
        np.multiply(color, np.float32(255.0), out=color)
        np.add(color, np.float32(0.5), out=color)
        np.clip(color, 0.0, 255.0, out=color)
        return Rendered(color.astype(np.uint8), depth, ids, sil.counts())

    def _shade(self, cub: CuboidSet, pattern: int, sel_faces: tuple, a: np.ndarray, b: np.ndarray, z: np.ndarray,
               lam, tex) -> np.ndarray:
        """Colour (3, k) of face pixels: albedo x lambert x noise, then haze (by each face's depth)."""
        ci, ff = sel_faces
        sa, oa, sb, ob, len1, len2 = tex
        am, bm = a * sa + oa, b * sb + ob
        alb, fac = face_albedo(pattern, am, bm, len1, len2, cub.col_a[ci, ff].T if np.ndim(ci) else
                               cub.col_a[ci, ff], cub.col_b[ci, ff].T if np.ndim(ci) else cub.col_b[ci, ff],
                               cub.prm[ci, ff].T if np.ndim(ci) else cub.prm[ci, ff],
                               (ci % 97).astype(np.float32) * np.float32(1.37) if np.ndim(ci) else
                               np.float32((ci % 97) * 1.37))
        light = self.world.lighting
        e = np.exp(z * np.float32(-1.0 / light.haze_distance))
        k = np.float32(lam) * e if fac is None else np.float32(lam) * e * fac
        haze = light.haze.astype(np.float32)[:, None]
        return alb * k + haze * (np.float32(1.0) - e)

    def _draw_face(self, cub, ci, ff, rect, hi, c0, e1, e2, lam, tex, color, depth, ids, sil) -> None:
        y0, y1, x0, x1 = (int(v) for v in rect)
        u, v = self.us[None, x0:x1], self.vs[y0:y1, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            iw = np.float32(1.0) / (hi[2, 0] * u + (hi[2, 1] * v + hi[2, 2]))
            a = (hi[0, 0] * u + (hi[0, 1] * v + hi[0, 2])) * iw
            b = (hi[1, 0] * u + (hi[1, 1] * v + hi[1, 2])) * iw
        z = c0[2] + a * e1[2] + b * e2[2]
        inside = (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (z > np.float32(NEAR))
        owner = int(cub.owner[ci])
        if owner >= 0:
            sil.add_rect(owner, (y0, y1, x0, x1), inside, self.width)
        wi = np.flatnonzero(inside & (z < depth[y0:y1, x0:x1]))
        if wi.size == 0:
            return
        gi = self.pixel_index[y0:y1, x0:x1].take(wi)
        zw = z.reshape(-1).take(wi)
        depth.reshape(-1)[gi] = zw
        ids.reshape(-1)[gi] = owner
        t32 = tuple(np.float32(x) for x in tex)
        col = self._shade(cub, int(cub.pattern[ci, ff]), (ci, ff), a.reshape(-1).take(wi), b.reshape(-1).take(wi),
                          np.float32(zw.mean()), lam, t32)
        flat = color.reshape(3, -1)
        for ch in range(3):
            flat[ch][gi] = col[ch]

    def _draw_small(self, cub, ci, ff, rect, hi, c0, e1, e2, lam, tex, color, depth, ids, sil) -> None:
        """All small faces at once: their pixels are concatenated and the nearest face per pixel wins."""
        hh, ww = rect[:, 1] - rect[:, 0], rect[:, 3] - rect[:, 2]
        n = hh * ww
        f = np.repeat(np.arange(n.size), n)
        local = np.arange(f.size) - np.repeat(np.cumsum(n) - n, n)
        yy = rect[f, 0] + local // ww[f]
        xx = rect[f, 2] + local % ww[f]
        u, v = xx.astype(np.float32) + np.float32(0.5), yy.astype(np.float32) + np.float32(0.5)
        h = hi.reshape(-1, 9)
        with np.errstate(divide="ignore", invalid="ignore"):
            iw = np.float32(1.0) / (h[f, 6] * u + h[f, 7] * v + h[f, 8])
            a = (h[f, 0] * u + h[f, 1] * v + h[f, 2]) * iw
            b = (h[f, 3] * u + h[f, 4] * v + h[f, 5]) * iw
        z = c0[f, 2] + a * e1[f, 2] + b * e2[f, 2]
        pix = yy * self.width + xx
        inside = (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (z > np.float32(NEAR))
        owners = cub.owner[ci]
        obj = inside & (owners[f] >= 0)
        sil.add_pixels(owners[f[obj]], pix[obj])
        cand = np.flatnonzero(inside & (z < depth.reshape(-1).take(pix)))
        if cand.size == 0:
            return
        order = np.lexsort((z[cand], pix[cand]))
        cand = cand[order]
        pc = pix[cand]
        first = np.ones(cand.size, bool)
        first[1:] = pc[1:] != pc[:-1]
        win = cand[first]
        pw, fw = pix[win], f[win]
        depth.reshape(-1)[pw] = z[win]
        ids.reshape(-1)[pw] = owners[fw]
        flat = color.reshape(3, -1)
        pats = cub.pattern[ci[fw], ff[fw]]
        for code in np.unique(pats):
            sel = np.flatnonzero(pats == code)
            fs = fw[sel]
            col = self._shade(cub, int(code), (ci[fs], ff[fs]), a[win[sel]], b[win[sel]], z[win[sel]],
                              lam[fs].astype(np.float32), tuple(tex[fs, j].astype(np.float32) for j in range(6)))
            for ch in range(3):
                flat[ch][pw[sel]] = col[ch]


class _Silhouettes:
    """Pixels covered by each actor's faces, before occlusion (union over its faces)."""

    def __init__(self, n_pixels: int) -> None:
        self.n = n_pixels
        self.masks: dict[int, np.ndarray] = {}
        self.codes: list[np.ndarray] = []

    def add_rect(self, owner: int, rect, inside: np.ndarray, width: int) -> None:
        m = self.masks.get(owner)
        if m is None:
            m = self.masks[owner] = np.zeros(self.n, bool)
        y0, y1, x0, x1 = rect
        m.reshape(-1, width)[y0:y1, x0:x1] |= inside

    def add_pixels(self, owners: np.ndarray, pix: np.ndarray) -> None:
        if owners.size:
            self.codes.append(owners.astype(np.int64) * self.n + pix)

    def counts(self) -> dict[int, int]:
        out: dict[int, int] = {}
        if self.codes:
            codes = np.unique(np.concatenate(self.codes))
            own, pix = codes // self.n, codes % self.n
            for o in np.unique(own):
                m = self.masks.get(int(o))
                if m is not None:
                    m[pix[own == o]] = True
            counts = np.bincount(own)
            for o in np.nonzero(counts)[0]:
                if int(o) not in self.masks:
                    out[int(o)] = int(counts[o])
        for o, m in self.masks.items():
            out[o] = int(np.count_nonzero(m))
        return out
