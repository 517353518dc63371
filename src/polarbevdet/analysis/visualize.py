"""Pictures of key frames: the rig's cameras with projected 3D wireframes and a bird's-eye-view panel.

Per sample (one PNG), the camera panels (`panel_layout`): for the nuScenes rig the top row CAM_FRONT_LEFT,
CAM_FRONT, CAM_FRONT_RIGHT, the bottom row CAM_BACK_LEFT, CAM_BACK, CAM_BACK_RIGHT; for any other rig of N cameras
three per row in the rig's azimuth order, left to right as seen from the vehicle (the most counter-clockwise camera
first); images as recorded, not mirrored, each at the same display width (a shorter image keeps its aspect and
the top of its cell). On the right the BEV (forward up, left to
the left) with the ego, range circles every 10 m, each camera's horizontal field of view, a key of the line
styles and optionally the lines of a BEV grid (`grid_overlay`: a `PolarGrid`, every spoke and ring, or a
`CartesianGrid`, its cell lines; either thinned to every k-th line where cells are under 0.8 m).
GT is green (dashed where the box has no LiDAR/radar point, so the metric ignores it), predictions blue and
labelled in the BEV with a short class name and their score ("car .82"); GT optionally with its class name.

One projection: wireframes are `polarbevdet.geometry.projection.project_edges` — the code that makes the
2D auxiliary targets — with bev = key ego (`bev_T_cam = keyego_T_cam`), the camera's `pix_T_cam` and the
display resize as `post_T_img` (`data.augment.resize_matrix`); BEV footprints are the bottom faces of the
same `cuboid_corners`. A scene also gets an animated GIF of its frames (Pillow, 2 frames/s as the key frames).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from polarbevdet.analysis.scene_view import SampleView
from polarbevdet.data.loading.augment import resize_matrix
from polarbevdet.data.classes import CAMERA_CHANNELS, DETECTION_CLASSES
from polarbevdet.geometry.grids import BEVGrid, CartesianGrid, PolarGrid

LAYOUT = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
PANELS_PER_ROW = 3  # other rigs
GT_COLOUR, PRED_COLOUR = "#00d000", "#1f6fff"
GT_TEXT_COLOUR, PRED_TEXT_COLOUR = "#80f080", "#90b8ff"  # lighter tints: small labels on the dark BEV
IMAGE_WIDTH = 560  # display width of each camera panel (px)
BEV_RANGE = 56.0  # m shown around the ego
RANGE_CIRCLES = (10.0, 20.0, 30.0, 40.0, 50.0)
GIF_WIDTH = 1400  # px; frames are downscaled from the PNGs
GIF_FRAME_MS = 500
GRID_COLOUR = "#8090a0"
GRID_MIN_SPACING = 0.8  # m: finer grid lines are thinned to every k-th one (k = ceil(0.8 m / cell size))
BOX_LABEL_SIZE = 5.5  # pt, class / score labels in the BEV
SHORT_NAMES = {"car": "car", "truck": "truck", "bus": "bus", "trailer": "trailer",
               "construction_vehicle": "cons", "pedestrian": "ped", "motorcycle": "moto", "bicycle": "bike",
               "traffic_cone": "cone", "barrier": "barrier"}


@dataclass
class CameraPanel:
    channel: str
    image: np.ndarray  # h, w, 3 uint8  resized for display
    keyego_T_cam: np.ndarray  # 4, 4
    pix_T_cam: np.ndarray  # 3, 3  original image
    post_T_img: np.ndarray  # 3, 3  original -> displayed pixels


def camera_panels(view: SampleView, *, dataroot: str | os.PathLike, width: int = IMAGE_WIDTH) -> list[CameraPanel]:
    """The sample's cameras (the rig's slot order) read and resized to `width` px."""
    from PIL import Image

    from polarbevdet.data.loading.sensor_io import read_image_rgb

    out = []
    for cam in view.record.cameras:
        img = read_image_rgb(Path(dataroot) / cam.image_path)  # H, W, 3
        scale = width / img.shape[1]
        h = int(round(img.shape[0] * scale))
        small = np.asarray(Image.fromarray(img).resize((width, h), Image.BILINEAR))  # h, width, 3
        out.append(CameraPanel(channel=cam.channel, image=small,
                               keyego_T_cam=cam.keyego_T_cam(view.record.global_T_ego),
                               pix_T_cam=np.asarray(cam.intrinsics, dtype=np.float64),
                               post_T_img=resize_matrix(scale)))
    return out


def panel_layout(panels: Sequence[CameraPanel]) -> tuple[tuple[str, ...], ...]:
    """Rows of channel names: `LAYOUT` for the nuScenes rig; otherwise `PANELS_PER_ROW` per row in azimuth order,
    the camera with the largest yaw (most to the left, seen from the vehicle) first."""
    channels = [p.channel for p in panels]
    if sorted(channels) == sorted(CAMERA_CHANNELS):
        return LAYOUT
    yaw = [math.atan2(p.keyego_T_cam[1, 2], p.keyego_T_cam[0, 2]) for p in panels]  # optical axis in ego
    order = [channels[i] for i in sorted(range(len(panels)), key=lambda i: (-yaw[i], i))]
    return tuple(tuple(order[i:i + PANELS_PER_ROW]) for i in range(0, len(order), PANELS_PER_ROW))


def project_wireframes(boxes: np.ndarray, panels: Sequence[CameraPanel]) -> tuple[np.ndarray, np.ndarray]:
    """Ego boxes (M, 7) -> uv (N, M, 12, 2, 2) edge end points in displayed pixels, drawn (N, M, 12).

    An edge is drawn where it has a part in front of the camera (`project_edges`) and its box is one the 2D
    targets keep for that image (`project_boxes`: centre in front of the camera, clipped 2D box ≥ 2 px).
    """
    import torch

    from polarbevdet.geometry.projection import project_edges
    from polarbevdet.model.heads.targets2d import project_boxes

    n, m = len(panels), boxes.shape[0]
    if m == 0 or n == 0:
        return np.zeros((n, m, 12, 2, 2)), np.zeros((n, m, 12), dtype=bool)
    t = lambda key: torch.from_numpy(np.stack([getattr(p, key) for p in panels]))  # noqa: E731
    geometry = {"bev_T_cam": t("keyego_T_cam"), "pix_T_cam": t("pix_T_cam"), "post_T_img": t("post_T_img")}
    b = torch.from_numpy(np.asarray(boxes, dtype=np.float64))  # M, 7
    uv, vis = project_edges(b, **geometry)  # N, M, 12, 2, 2 ; N, M, 12
    in_image = np.zeros((n, m), dtype=bool)  # N, M
    for size in dict.fromkeys(p.image.shape[:2] for p in panels):  # the cameras of each displayed size together
        cams = [k for k, p in enumerate(panels) if p.image.shape[:2] == size]
        sub = {key: value[cams] for key, value in geometry.items()}
        kept = project_boxes(b, torch.zeros(m, dtype=torch.long), image_size=size, **sub)
        for k, targets in zip(cams, kept):
            in_image[k, targets.index.numpy()] = True
    return uv.numpy(), vis.numpy() & in_image[:, :, None]


def footprints(boxes: np.ndarray) -> np.ndarray:
    """Ego boxes (M, 7) -> (M, 4, 2) BEV corners: the bottom face of `cuboid_corners` (front edge = 3 -> 0)."""
    import torch

    from polarbevdet.geometry.projection import cuboid_corners

    if boxes.shape[0] == 0:
        return np.zeros((0, 4, 2))
    return cuboid_corners(torch.from_numpy(np.asarray(boxes, dtype=np.float64)))[:, :4, :2].numpy()


def _bev(xy: np.ndarray) -> np.ndarray:
    """Ego (..., 2) x forward, y left -> plot (..., 2) with forward up and left to the left."""
    return np.stack([-xy[..., 1], xy[..., 0]], axis=-1)


def _wire_segments(uv: np.ndarray, vis: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(M, 12, 2, 2), (M, 12), (M,) -> (K, 2, 2) visible edges of the kept boxes."""
    mask = vis & keep[:, None]  # M, 12
    return uv[mask]


def _draw_camera(ax, panel: CameraPanel, wires: list[tuple[np.ndarray, str, str]]) -> None:
    from matplotlib.collections import LineCollection

    h, w = panel.image.shape[:2]
    ax.imshow(panel.image, interpolation="bilinear")
    for seg, colour, style in wires:
        if len(seg):
            ax.add_collection(LineCollection(seg, colors=colour, linewidths=1.0, linestyles=style))
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    ax.text(6, 6, panel.channel, color="white", fontsize=8, va="top",
            bbox={"facecolor": "black", "alpha": 0.55, "pad": 2, "edgecolor": "none"})


def _camera_fov_rays(panel: CameraPanel, width: int) -> list[np.ndarray]:
    """Two BEV rays (2, 2) per camera: the left and right image borders through the principal point row."""
    from polarbevdet.geometry.transforms import unproject_from_image

    k = panel.pix_T_cam
    uv = np.array([[-0.5, k[1, 2]], [width - 0.5, k[1, 2]]])
    cam_pts = unproject_from_image(k, uv, np.ones(2))  # 2, 3  at depth 1 m
    r, t = panel.keyego_T_cam[:3, :3], panel.keyego_T_cam[:3, 3]
    rays = []
    for p in cam_pts:
        d = r @ p
        d = d[:2] / max(np.linalg.norm(d[:2]), 1e-9)
        rays.append(np.stack([t[:2], t[:2] + BEV_RANGE * 1.5 * d]))
    return rays


def short_name(label: int) -> str:
    """Detection class index -> the short name drawn in the BEV ("ped", "cone", ...)."""
    name = DETECTION_CLASSES[int(label)] if 0 <= int(label) < len(DETECTION_CLASSES) else f"class {int(label)}"
    return SHORT_NAMES.get(name, name)


def box_label(label: int, score: float | None = None) -> str:
    """"car .82": short class name and the score with two decimals ("1.00" for 1), or the name alone."""
    if score is None:
        return short_name(label)
    s = f"{score:.2f}"
    return f"{short_name(label)} {s[1:] if s.startswith('0') else s}"


def overlay_grid(model_config=None) -> BEVGrid:
    """The grid `--grid-overlay` draws: the model's (`ModelConfig.grid`) when one is known, else `PolarGrid()`."""
    return model_config.grid.build() if model_config is not None else PolarGrid()


def _every(step: float) -> int:
    """Draw every k-th line of cells `step` m wide: lines at least `GRID_MIN_SPACING` apart."""
    return max(1, math.ceil(GRID_MIN_SPACING / step - 1e-9))


def _lines_at(lo: float, step: float, n: int, k: int) -> np.ndarray:
    """Cell edges lo + i * step for i = 0, k, 2k, ... and always the last one (n) -> (L,)."""
    idx = np.unique(np.append(np.arange(0, n + 1, k), n))
    return lo + idx * step


def _draw_grid(ax, grid: BEVGrid) -> str:
    """Lines of `grid` in the BEV axes; returns what was drawn, for the key."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle

    style = {"colors": GRID_COLOUR, "linewidths": 0.3, "alpha": 0.45}
    if isinstance(grid, CartesianGrid):
        kx, ky = _every(grid.x_step), _every(grid.y_step)
        xs = _lines_at(grid.x_min, grid.x_step, grid.n_x, kx)  # Lx
        ys = _lines_at(grid.y_min, grid.y_step, grid.n_y, ky)  # Ly
        vertical = np.stack([np.stack([xs, np.full_like(xs, grid.y_min)], -1),
                             np.stack([xs, np.full_like(xs, grid.y_max)], -1)], axis=1)  # Lx, 2, 2
        horizontal = np.stack([np.stack([np.full_like(ys, grid.x_min), ys], -1),
                               np.stack([np.full_like(ys, grid.x_max), ys], -1)], axis=1)  # Ly, 2, 2
        ax.add_collection(LineCollection(_bev(np.concatenate([vertical, horizontal])), **style))
        thinned = f", 1 line in {max(kx, ky)} drawn" if max(kx, ky) > 1 else ""
        return f"Cartesian grid {grid.n_x} x {grid.n_y}{thinned}"
    th = grid.column_edges()[:grid.n_azimuth + (0 if grid.periodic else 1)]  # column edges (a partial range: both ends)
    spokes = np.stack([np.stack([grid.r_min * np.cos(th), grid.r_min * np.sin(th)], -1),
                       np.stack([grid.r_max * np.cos(th), grid.r_max * np.sin(th)], -1)], axis=1)  # N_θ, 2, 2
    ax.add_collection(LineCollection(_bev(spokes), **style))
    k = _every(grid.radius_step)
    radii = _lines_at(grid.r_min, grid.radius_step, grid.n_radius, k)
    if grid.periodic:
        for r in radii:
            ax.add_patch(Circle((0, 0), r, fill=False, edgecolor=GRID_COLOUR, linewidth=0.3, alpha=0.45))
    else:  # arcs from θ0 to θ1, as polylines of 1° steps at most
        a = np.linspace(grid.theta_min, grid.theta_max, max(2, math.ceil(math.degrees(grid.azimuth_span)) + 1))
        arcs = radii[:, None, None] * np.stack([np.cos(a), np.sin(a)], -1)[None]  # L, A, 2
        ax.add_collection(LineCollection(_bev(arcs), **style))
    thinned = f", 1 ring in {k} drawn" if k > 1 else ""
    az = "" if grid.periodic else (f", azimuth {math.degrees(grid.theta_min):.4g} to "
                                   f"{math.degrees(grid.theta_max):.4g} deg")
    return f"polar grid {grid.n_azimuth} x {grid.n_radius}, {grid.r_min:g}-{grid.r_max:g} m{az}{thinned}"


def _label_boxes(ax, fp: np.ndarray, texts: Sequence[str], colour: str, *, above: bool) -> None:
    """One small text per footprint (M, 4, 2 plot coordinates): above its top corner or below its bottom one."""
    for corners, text in zip(fp, texts):
        k = int(np.argmax(corners[:, 1]) if above else np.argmin(corners[:, 1]))
        ax.text(corners[k, 0], corners[k, 1] + (0.4 if above else -0.4), text, color=colour,
                fontsize=BOX_LABEL_SIZE, ha="center", va="bottom" if above else "top", clip_on=True)


def _draw_key(ax, grid_text: str | None) -> None:
    """Legend of the BEV panel: what each line style and colour means."""
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=GT_COLOUR, lw=1.0, ls="-", label="GT with LiDAR/radar points (scored)"),
               Line2D([], [], color=GT_COLOUR, lw=1.0, ls="--", label="GT without points (ignored by the metric)"),
               Line2D([], [], color=PRED_COLOUR, lw=1.0, ls="-", label="prediction, labelled 'class score'"),
               Line2D([], [], color="#e0c040", lw=0.8, alpha=0.7, label="camera field of view"),
               Line2D([], [], color="#c8c8c8", lw=0.8, ls=":", label="range circles every 10 m")]
    if grid_text is not None:
        handles.append(Line2D([], [], color=GRID_COLOUR, lw=0.8, label=grid_text))
    ax.legend(handles=handles, loc="lower left", fontsize=6, facecolor="#101418", edgecolor="#606060",
              labelcolor="white", framealpha=0.85, handlelength=2.4)


def _draw_bev(ax, view: SampleView, panels: Sequence[CameraPanel], *, grid_overlay: BEVGrid | None,
              label_gt: bool = False) -> None:
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Circle, Rectangle

    ax.set_facecolor("#101418")
    grid_text = _draw_grid(ax, grid_overlay) if grid_overlay is not None else None
    for r in RANGE_CIRCLES:
        ax.add_patch(Circle((0, 0), r, fill=False, edgecolor="#c8c8c8", linewidth=0.7, alpha=0.6, linestyle=":"))
        ax.text(r * math.sin(math.radians(-40)), r * math.cos(math.radians(-40)), f"{r:g} m", color="#c8c8c8",
                fontsize=6, ha="center", va="center")
    for p in panels:
        for ray in _camera_fov_rays(p, int(round(p.image.shape[1] / p.post_T_img[0, 0]))):
            ax.plot(*_bev(ray).T, color="#e0c040", linewidth=0.5, alpha=0.5)
    ax.add_patch(Rectangle((-0.865, -1.0), 1.73, 4.08, facecolor="#f0f0f0", edgecolor="none"))  # ego
    for boxes, colour, scored in ((view.gt, GT_COLOUR, view.gt_scored),
                                  (view.pred, PRED_COLOUR, np.ones(len(view.pred), bool))):
        fp = _bev(footprints(boxes))  # M, 4, 2
        for mask, style in ((scored, "solid"), (~scored, "dashed")):
            if mask.any():
                ax.add_collection(PolyCollection(fp[mask], closed=True, facecolors="none", edgecolors=colour,
                                                 linewidths=0.9, linestyles=style))
                front = 0.5 * (fp[mask][:, 0] + fp[mask][:, 3])  # midpoint of the front edge
                centre = fp[mask].mean(axis=1)
                ax.add_collection(LineCollection(np.stack([centre, front], 1), colors=colour, linewidths=0.9))
    _label_boxes(ax, _bev(footprints(view.pred)),
                 [box_label(lab, sc) for lab, sc in zip(view.pred_labels, view.pred_scores)], PRED_TEXT_COLOUR,
                 above=True)
    if label_gt:
        _label_boxes(ax, _bev(footprints(view.gt)), [box_label(lab) for lab in view.gt_labels], GT_TEXT_COLOUR,
                     above=False)
    ax.set_xlim(-BEV_RANGE, BEV_RANGE)
    ax.set_ylim(-BEV_RANGE, BEV_RANGE)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.text(-BEV_RANGE + 1.5, BEV_RANGE - 1.5, "BEV (forward up)", color="white", fontsize=8, va="top")
    _draw_key(ax, grid_text)


def _check_grid(grid_overlay) -> None:
    if isinstance(grid_overlay, bool) or not (grid_overlay is None or isinstance(grid_overlay, (PolarGrid,
                                                                                               CartesianGrid))):
        raise TypeError(f"grid_overlay: expected a PolarGrid, a CartesianGrid or None, got {grid_overlay!r}")


def render_sample(view: SampleView, *, dataroot: str | os.PathLike, grid_overlay: BEVGrid | None = None,
                  label_gt: bool = False, title: str = "", image_width: int = IMAGE_WIDTH):
    """One figure: the camera panels with wireframes (`panel_layout`; each axes labelled with its channel) + the BEV
    panel (module docstring; its axes' label is "bev").

    `grid_overlay`: the grid whose lines to draw in the BEV, or None. `label_gt`: class names on the GT too.
    """
    from matplotlib.figure import Figure

    _check_grid(grid_overlay)
    panels = camera_panels(view, dataroot=dataroot, width=image_width)
    by_channel = {p.channel: k for k, p in enumerate(panels)}
    gt_uv, gt_vis = project_wireframes(view.gt, panels)
    pr_uv, pr_vis = project_wireframes(view.pred, panels)
    layout = panel_layout(panels)
    iw = panels[0].image.shape[1]
    ih = max(p.image.shape[0] for p in panels)  # the height of a row of panels
    cols, rows = max(len(r) for r in layout), len(layout)
    head = 28  # px for the title
    bev = max(2, rows) * ih
    width_px, height_px = cols * iw + bev, max(2, rows) * ih + head
    dpi = 100
    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi, facecolor="black")
    for row, channels in enumerate(layout):
        for col, ch in enumerate(channels):
            if ch not in by_channel:
                continue
            k = by_channel[ch]
            ph = panels[k].image.shape[0]  # top of its cell
            ax = fig.add_axes((col * iw / width_px, 1 - (head + row * ih + ph) / height_px, iw / width_px,
                               ph / height_px), label=ch)
            wires = [(_wire_segments(gt_uv[k], gt_vis[k], view.gt_scored), GT_COLOUR, "solid"),
                     (_wire_segments(gt_uv[k], gt_vis[k], ~view.gt_scored), GT_COLOUR, "dashed"),
                     (_wire_segments(pr_uv[k], pr_vis[k], np.ones(len(view.pred), bool)), PRED_COLOUR, "solid")]
            _draw_camera(ax, panels[k], wires)
    ax = fig.add_axes((cols * iw / width_px, 0, bev / width_px, bev / height_px), label="bev")
    _draw_bev(ax, view, panels, grid_overlay=grid_overlay, label_gt=label_gt)
    fig.text(0.005, 1 - 4 / height_px, title, color="white", fontsize=10, va="top")
    fig.text(0.995, 1 - 4 / height_px, f"GT ({len(view.gt)})", color=GT_COLOUR, fontsize=10, va="top", ha="right")
    if len(view.pred):
        fig.text(0.93, 1 - 4 / height_px, f"predictions ({len(view.pred)})", color=PRED_COLOUR, fontsize=10,
                 va="top", ha="right")
    return fig


def write_gif(pngs: Sequence[Path], path: Path, *, width: int = GIF_WIDTH, frame_ms: int = GIF_FRAME_MS) -> None:
    """Animated GIF (looping) of PNG frames, downscaled to `width` px."""
    from PIL import Image

    frames = []
    for p in pngs:
        with Image.open(p) as im:
            im = im.convert("RGB")
            h = int(round(im.height * width / im.width))
            frames.append(im.resize((width, h), Image.BILINEAR).quantize(colors=256, method=Image.Quantize.MEDIANCUT))
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=frame_ms, loop=0, optimize=False)


def render_views(views: Sequence[SampleView], *, dataroot: str | os.PathLike, out_dir: Path,
                 grid_overlay: BEVGrid | None = None, label_gt: bool = False, gif_name: str | None = None,
                 image_width: int = IMAGE_WIDTH) -> list[dict]:
    """Write `<scene>_<i>_<token>.png` per view (and `<gif_name>` of all frames); return one row per view.

    `grid_overlay`: the grid to draw in every BEV panel (`overlay_grid`), or None; `label_gt`: as
    `render_sample`."""
    from polarbevdet.analysis.plots import save_png
    from polarbevdet.utils.progress import progress

    _check_grid(grid_overlay)
    rows, pngs = [], []
    for i, v in enumerate(progress(views, description="drawing samples", total=len(views))):
        r = v.record
        name = f"{r.scene_name}_{i:03d}_{r.token}.png"
        title = f"{r.scene_name}  sample {r.token}  t={r.timestamp}"
        fig = render_sample(v, dataroot=dataroot, grid_overlay=grid_overlay, label_gt=label_gt, title=title,
                            image_width=image_width)
        save_png(fig, out_dir / name, dpi=100)
        pngs.append(out_dir / name)
        rows.append({"sample_token": r.token, "scene": r.scene_name, "timestamp": r.timestamp,
                     "n_gt": int(len(v.gt)), "n_gt_scored": int(v.gt_scored.sum()), "n_pred": int(len(v.pred)),
                     "png": name})
    if gif_name is not None and pngs:
        write_gif(pngs, out_dir / gif_name, width=min(GIF_WIDTH, 4 * image_width))
    return rows
