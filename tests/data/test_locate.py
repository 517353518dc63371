"""The one `--infos` rule (data/infofiles/locate.py), shared by train, eval, revolve-test, distance-breakdown,
visualize, export and evaluation during training."""

from __future__ import annotations

import pytest

from conftest import DATA_SAMPLES
from polarbevdet.data.infofiles.locate import info_file_split, locate_info_file
from polarbevdet.errors import UserError

V = "v1.0-synth"


def test_folder_and_file_rules(data_samples_infos):
    folder = data_samples_infos
    assert locate_info_file(folder, "train") == folder / "infos_train.npz"
    # synth_val has val's scene list (data_samples/v1.0-synth/splits.json): the same file
    assert locate_info_file(folder, "synth_val", dataroot=DATA_SAMPLES, version=V) == folder / "infos_val.npz"
    assert locate_info_file(folder, None, default_split="train") == folder / "infos_train.npz"
    val = folder / "infos_val.npz"
    assert info_file_split(val) == "val"
    assert locate_info_file(val, None) == val and locate_info_file(val, "val") == val
    assert locate_info_file(val, "synth_val", dataroot=DATA_SAMPLES, version=V) == val  # the same scenes
    with pytest.raises(UserError, match="holds split 'val', not --split train"):
        locate_info_file(val, "train", dataroot=DATA_SAMPLES, version=V)  # never ignored
    with pytest.raises(UserError, match=r"no info file for split 'mini_val' \(there: infos_train.npz, infos_val.npz\)"):
        locate_info_file(folder, "mini_val", dataroot=DATA_SAMPLES, version=V)
    with pytest.raises(UserError, match="a folder needs --split"):
        locate_info_file(folder, None)
    with pytest.raises(UserError, match="not found .*prepare-data"):
        locate_info_file(folder / "nope", "train")
