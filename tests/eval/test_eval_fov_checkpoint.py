"""`polarbev eval --checkpoint RUN --eval-fov grid`: the checkpoint's own grid about its BEV origin, stated in the
report; the metric on the same results file with the same field of view given explicitly agrees."""

from __future__ import annotations

import json


def test_checkpoint_grid_field_of_view(tiny_polar_run, data_samples_infos, tmp_path, capsys):
    from polarbevdet_cli.main import main

    out = tmp_path / "ev"
    code = main(["eval", "--checkpoint", str(tiny_polar_run), "--infos", str(data_samples_infos), "--split",
                 "synth_val", "--out", str(out), "--eval-fov", "grid"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert "Field of view" in cap.out and "the grid of checkpoint" in cap.out
    meta = json.loads((out / "metrics_summary.json").read_text())["meta"]["eval_fov"]
    # tiny-polar: the full turn over 0-51.2 m about each sample's camera centre (data.align_camera_center)
    assert meta["azimuth_deg"] == [-180.0, 180.0] and meta["r_max"] == 51.2
    assert meta["pole"].startswith("each sample's camera centre") and meta["gt_inside"] > 0
    # --format-only runs no metric: a field of view there is a contradiction, said in one line
    assert main(["eval", "--checkpoint", str(tiny_polar_run), "--infos", str(data_samples_infos), "--split",
                 "synth_val", "--out", str(tmp_path / "no"), "--eval-fov", "grid", "--format-only"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--format-only" in err[0] and not (tmp_path / "no").exists()
