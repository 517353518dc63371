"""`utils.safe_pickle.load_torch_file`: foreign torch files are read without running anything they name.

- a pickle that calls `os.system` is refused with one line naming the global, and the command does not run;
- an mmcv `ConfigDict` (a class this process does not have) and numpy scalars in `meta` load as inert data, the
  tensors exactly, and nothing named by the file is imported;
- files that `torch.load(weights_only=True)` accepts take that path; views sharing a storage stay views of it.
"""

from __future__ import annotations

import collections
import os
import subprocess
import sys
import types

import numpy as np
import pytest
import torch

from polarbevdet.errors import UserError
from polarbevdet.utils.safe_pickle import InertObject, load_torch_file


class _Command:
    """Pickles as a call of `func(*args)` (what a malicious checkpoint does)."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


def test_a_pickle_that_calls_os_system_is_refused_and_does_not_run(tmp_path):
    marker = tmp_path / "MARKER"
    path = tmp_path / "evil.pth"
    torch.save({"meta": {"hook": _Command(os.system, f"touch {marker}")}, "state_dict": {"w": torch.ones(2)}}, path)
    with pytest.raises(UserError) as err:
        load_torch_file(path)
    msg = str(err.value)
    assert "\n" not in msg and str(path) in msg and "system" in msg and "refused" in msg
    assert not marker.exists()  # nothing ran


@pytest.mark.parametrize("func,args,name", [(eval, ("1 + 1",), "eval"), (getattr, (1, "real"), "getattr"),
                                           (subprocess.Popen, (["true"],), "Popen")])
def test_other_calls_are_refused_too(tmp_path, func, args, name):
    path = tmp_path / "call.pth"
    torch.save({"meta": _Command(func, *args), "state_dict": {}}, path)
    with pytest.raises(UserError, match=f"calls \\S*{name}"):  # protocol 2 names: __builtin__.eval, commands.Popen
        load_torch_file(path)


@pytest.fixture()
def fake_mmcv():
    """A `mmcv.utils.config.ConfigDict` class importable while the file is written, gone when it is read."""
    names = ("mmcv", "mmcv.utils", "mmcv.utils.config")
    saved = {n: sys.modules.get(n) for n in names}
    mod = types.ModuleType("mmcv.utils.config")

    class ConfigDict(dict):
        pass

    ConfigDict.__module__, ConfigDict.__qualname__ = "mmcv.utils.config", "ConfigDict"
    mod.ConfigDict = ConfigDict
    for n in names[:-1]:
        sys.modules[n] = types.ModuleType(n)
    sys.modules["mmcv.utils.config"] = mod
    yield ConfigDict
    for n, m in saved.items():
        if m is None:
            sys.modules.pop(n, None)
        else:
            sys.modules[n] = m


def test_a_config_dict_in_meta_loads_as_inert_data(tmp_path, fake_mmcv):
    gen = torch.Generator().manual_seed(0)
    base = torch.randn(4, 6, generator=gen)
    state = collections.OrderedDict(w=base, row=base[2], t=base.t(), h=torch.randn(3, generator=gen).half(),
                                    n=torch.tensor(7), p=torch.nn.Parameter(torch.zeros(2)))
    meta = {"config": fake_mmcv(model=fake_mmcv(type="PolarBEVDet", depth=[1, 2])), "best": np.float64(0.53),
            "iter": 21096, "env": "torch 1.13", "blob": b"\x00\xff"}
    path = tmp_path / "mmcv.pth"
    torch.save({"meta": meta, "state_dict": state}, path)
    for n in ("mmcv.utils.config", "mmcv.utils", "mmcv"):  # the reader does not have mmcv
        sys.modules.pop(n)
    loaded = load_torch_file(path)
    assert loaded.restricted and "mmcv.utils.config.ConfigDict" in loaded.inert
    assert "mmcv" not in sys.modules  # nothing the file names was imported
    config = loaded.obj["meta"]["config"]
    assert isinstance(config, InertObject) and config.qualname == "mmcv.utils.config.ConfigDict"
    assert config.items["model"].items == {"type": "PolarBEVDet", "depth": [1, 2]}  # its content, as plain data
    assert isinstance(loaded.obj["meta"]["best"], InertObject)  # a numpy scalar: inert, not rebuilt
    assert loaded.obj["meta"]["iter"] == 21096 and loaded.obj["meta"]["blob"] == b"\x00\xff"
    got = loaded.obj["state_dict"]
    assert list(got) == list(state)
    for k, v in state.items():
        assert got[k].dtype == v.dtype and torch.equal(got[k], v.detach()), k
    assert got["row"].untyped_storage().data_ptr() == got["w"].untyped_storage().data_ptr()  # still a view
    assert got["t"].stride() == (1, 6)


def test_plain_files_take_the_weights_only_path(tmp_path):
    path = tmp_path / "plain.pth"
    torch.save({"meta": {"iter": 3}, "state_dict": {"w": torch.arange(4.0)}}, path)
    loaded = load_torch_file(path)
    assert not loaded.restricted and torch.equal(loaded.obj["state_dict"]["w"], torch.arange(4.0))


def test_bad_files_are_one_line_errors(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_torch_file(tmp_path / "missing.pth")
    with pytest.raises(UserError, match="is a folder"):
        load_torch_file(tmp_path)
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(UserError, match="not a readable torch checkpoint"):
        load_torch_file(junk)
    good = tmp_path / "good.pth"
    torch.save({"meta": {"x": _Command(os.system, "true")}, "state_dict": {"w": torch.ones(3)}}, good)
    torn = tmp_path / "torn.pth"
    torn.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(UserError) as err:
        load_torch_file(torn)
    assert "\n" not in str(err.value) and str(torn) in str(err.value)
