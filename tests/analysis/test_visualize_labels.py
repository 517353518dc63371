"""visualize reads well: predictions are labelled 'class score' in the BEV (GT class names on request), a key
explains the line styles, `--grid-overlay` draws the grid it is given (the checkpoint model's in the CLI, the
default polar grid with --results), and messages call the drawn key frames a scene, not a split."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from conftest import DATA_SAMPLES
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_hex
from matplotlib.patches import Circle

import polarbevdet.analysis.visualize as vis
from polarbevdet.analysis.scene_view import load_views, select_records
from polarbevdet.data.classes import DETECTION_CLASSES
from polarbevdet.errors import UserError
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid
from polarbevdet.model.presets import get_preset
from polarbevdet_cli.main import main

SCENE = "synth-0000"
META = {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}


@pytest.fixture(scope="module")
def view():
    """The first key frame of data_samples' synth-0000, 3 GT boxes without points, predictions = shifted GT."""
    tables, records = select_records(dataroot=DATA_SAMPLES, version="v1.0-synth", scene=SCENE)
    (v,) = load_views(records=records[:1], tables=tables, results=None, score_thr=0.0)
    scored = v.gt_scored.copy()
    scored[:3] = False
    pred = v.gt[3:].copy()
    pred[:, 0] += 0.7
    scores = np.linspace(0.35, 0.97, len(pred))
    return dataclasses.replace(v, gt_scored=scored, pred=pred, pred_labels=v.gt_labels[3:].copy(),
                               pred_scores=scores)


def bev_of(fig):
    return next(a for a in fig.axes if a.get_label() == "bev")


def render(view, **kw):
    return vis.render_sample(view, dataroot=DATA_SAMPLES, image_width=160, **kw)


def grid_lines(ax) -> list[LineCollection]:
    return [c for c in ax.collections if isinstance(c, LineCollection)
            and to_hex(c.get_colors()[0]) == vis.GRID_COLOUR]


def grid_circles(ax) -> list[Circle]:
    return [p for p in ax.patches if isinstance(p, Circle) and to_hex(p.get_edgecolor()) == vis.GRID_COLOUR]


def test_box_label_text():
    assert vis.box_label(DETECTION_CLASSES.index("car"), 0.8249) == "car .82"
    assert vis.box_label(DETECTION_CLASSES.index("pedestrian"), 1.0) == "ped 1.00"
    assert vis.box_label(DETECTION_CLASSES.index("traffic_cone")) == "cone"


def test_predictions_are_labelled_with_class_and_score(view):
    ax = bev_of(render(view))
    texts = [t for t in ax.texts if t.get_fontsize() == vis.BOX_LABEL_SIZE]
    expected = [vis.box_label(lab, s) for lab, s in zip(view.pred_labels, view.pred_scores)]
    assert sorted(t.get_text() for t in texts) == sorted(expected)  # one per prediction, GT unlabelled
    assert len(set(expected)) > 3 and any(".97" in e for e in expected)
    centres = vis._bev(view.pred[:, :2])  # P, 2  plot coordinates
    for t, c, box in zip(texts, centres, view.pred):  # drawn in prediction order, at a corner of their box
        x, y = t.get_position()
        assert np.hypot(x - c[0], y - c[1]) <= 0.5 * np.hypot(box[3], box[4]) + 0.5
        assert y > c[1] and t.get_clip_on()  # above the box


def test_gt_class_names_on_request(view):
    ax = bev_of(render(view, label_gt=True))
    names = sorted(t.get_text() for t in ax.texts if t.get_fontsize() == vis.BOX_LABEL_SIZE
                   and to_hex(t.get_color()) == vis.GT_TEXT_COLOUR)
    assert names == sorted(vis.short_name(lab) for lab in view.gt_labels)


def test_key_explains_the_line_styles(view):
    ax = bev_of(render(view))
    legend = ax.get_legend()
    entries = {t.get_text(): h for t, h in zip(legend.get_texts(), legend.legend_handles)}
    style = {k: (to_hex(h.get_color()), h.get_linestyle()) for k, h in entries.items()}
    assert style["GT with LiDAR/radar points (scored)"] == (vis.GT_COLOUR, "-")
    assert style["GT without points (ignored by the metric)"] == (vis.GT_COLOUR, "--")
    assert style["prediction, labelled 'class score'"] == (vis.PRED_COLOUR, "-")
    # the key matches the drawing: GT footprints solid and dashed in green, predictions solid in blue
    drawn = {(to_hex(c.get_edgecolor()[0]), c.get_linestyle()[0][1] is not None)
             for c in ax.collections if isinstance(c, PolyCollection)}
    assert drawn == {(vis.GT_COLOUR, False), (vis.GT_COLOUR, True), (vis.PRED_COLOUR, False)}
    assert not any("grid" in k for k in entries)  # no grid drawn, none explained


def test_grid_overlay_draws_the_grid_it_is_given(view):
    ax = bev_of(render(view, grid_overlay=PolarGrid(n_azimuth=64, n_radius=16, r_min=1.0, r_max=49.0)))
    (spokes,) = grid_lines(ax)
    assert len(spokes.get_segments()) == 64
    radii = sorted(c.get_radius() for c in grid_circles(ax))
    assert radii == pytest.approx(list(1.0 + 3.0 * np.arange(17)))
    assert "polar grid 64 x 16, 1-49 m" in [t.get_text() for t in ax.get_legend().get_texts()]

    ax = bev_of(render(view, grid_overlay=CartesianGrid(n_x=32, n_y=16)))
    (lines,) = grid_lines(ax)
    assert len(lines.get_segments()) == 33 + 17 and not grid_circles(ax)
    assert "Cartesian grid 32 x 16" in [t.get_text() for t in ax.get_legend().get_texts()]

    ax = bev_of(render(view, grid_overlay=CartesianGrid(n_x=192, n_y=192)))  # 0.53 m cells: every 2nd line
    (lines,) = grid_lines(ax)
    xs = sorted({round(float(s[0, 0]), 6) for s in lines.get_segments() if s[0, 0] == s[1, 0]})
    assert len(lines.get_segments()) == 2 * 97 and len(xs) == 97 and xs[0] == pytest.approx(-51.2)
    assert "Cartesian grid 192 x 192, 1 line in 2 drawn" in [t.get_text() for t in ax.get_legend().get_texts()]

    assert not grid_lines(bev_of(render(view))) and not grid_circles(bev_of(render(view)))
    with pytest.raises(TypeError, match="grid_overlay"):
        render(view, grid_overlay=True)  # the old bool: a clear error, not the default grid


def test_overlay_grid_is_the_models():
    assert vis.overlay_grid() == PolarGrid()
    assert vis.overlay_grid(get_preset("tiny-polar")) == PolarGrid(n_azimuth=128, n_radius=32)
    assert vis.overlay_grid(get_preset("tiny-cartesian")) == CartesianGrid(n_x=64, n_y=64)


@pytest.fixture
def spy(monkeypatch):
    """Records the grid each `render_views` call of the CLI draws (then draws as usual)."""
    seen, real = [], vis.render_views

    def render_views(*args, **kw):
        seen.append(kw.get("grid_overlay"))
        return real(*args, **kw)

    monkeypatch.setattr(vis, "render_views", render_views)
    monkeypatch.setenv("POLARBEV_PROGRESS", "0")
    return seen


def synth_token() -> str:
    _, records = select_records(dataroot=DATA_SAMPLES, version="v1.0-synth", scene=SCENE)
    return records[0].token


def test_cli_draws_the_checkpoint_models_grid(spy, data_samples_infos, tmp_path, capsys):
    from tiny_checkpoints import tiny_checkpoint

    threads = torch.get_num_threads()
    try:
        ckpt = tiny_checkpoint(preset="tiny-polar", infos=data_samples_infos, work=tmp_path / "ckpt", steps=3)
        common = ["visualize", "--dataroot", str(DATA_SAMPLES), "--sample", synth_token(), "--grid-overlay"]
        assert main([*common, "--checkpoint", str(ckpt), "--batch-size", "1", "--out", str(tmp_path / "a")]) == 0
        assert main([*common, "--results", str(tmp_path / "a" / "results_nusc.json"), "--out",
                     str(tmp_path / "b")]) == 0
        assert main([*common[:-1], "--out", str(tmp_path / "c")]) == 0
    finally:
        torch.set_num_threads(threads)
    capsys.readouterr()
    assert spy == [PolarGrid(n_azimuth=128, n_radius=32), PolarGrid(), None]  # the model's, the default, none


def test_a_missing_entry_names_the_scene_not_a_split(tmp_path):
    path = tmp_path / "empty.json"
    path.write_text(json.dumps({"meta": META, "results": {}}))
    tables, records = select_records(dataroot=DATA_SAMPLES, version="v1.0-synth", scene=SCENE)
    with pytest.raises(UserError) as exc:
        load_views(records=records, tables=tables, results=path, score_thr=0.3, label=f"scene {SCENE}")
    msg = str(exc.value)
    assert f"of the drawn scene {SCENE} has no entry" in msg and "split" not in msg
    assert all("split" not in line for line in exc.value.lines())
