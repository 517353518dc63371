"""Shared test fixtures: paths to ../shared and the nuscenes-devkit oracle environment.

The test tree mirrors the package (`tests/data`, `tests/model/heads`, `tests/engine`, ...); helpers shared by
several test modules live in `tests/helpers/` (put on `sys.path` here), oracle scripts in `tests/devkit/`.
"""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("POLARBEV_SHARED", REPO.parent / "shared"))
FIXTURES = SHARED / "fixtures"
REAL_A = FIXTURES / "nuscenes-real-a"
REAL_B = FIXTURES / "nuscenes-real-b"
REALGT_MINIVAL = FIXTURES / "nuscenes-realgt-minival"
DATA_SAMPLES = REPO / "data_samples"
DEVKIT_SCRIPTS = Path(__file__).resolve().parent / "devkit"  # oracle scripts run in the devkit environment
HELPERS = Path(__file__).resolve().parent / "helpers"  # shared test helpers (metric_tables, metric_cases, ...)
if str(HELPERS) not in sys.path:
    sys.path.insert(0, str(HELPERS))

# A shell starts a background job (`pytest ... &` without job control) with SIGINT ignored, and Python then keeps it
# ignored, in this process and in every child: the Ctrl-C tests would see nothing. They test our handling of Ctrl-C,
# so the suite starts from Python's own default whatever the launcher did.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


def _require(path: Path) -> Path:
    if not path.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{path} is missing: CI must have ../shared beside the clone")
        pytest.skip(f"{path} not available")
    return path


@pytest.fixture(scope="session")
def real_a() -> Path:
    return _require(REAL_A)


@pytest.fixture(scope="session")
def real_b() -> Path:
    return _require(REAL_B)


@pytest.fixture(scope="session")
def realgt_minival() -> Path:
    return _require(REALGT_MINIVAL)


@pytest.fixture(scope="session")
def devkit_python() -> str:
    """Python of the second environment with nuscenes-devkit==1.2.0 (numpy < 2), made by .ci/run.

    Oracle scripts run there as subprocesses (tests/devkit/*.py). Locally the tests skip when the
    environment is absent; in CI (CI set) its absence is a failure, so these tests always run there.
    """
    exe = os.environ.get("POLARBEV_DEVKIT_PYTHON", "")
    if not exe or not Path(exe).exists():
        if os.environ.get("CI"):
            pytest.fail("POLARBEV_DEVKIT_PYTHON is not set to the devkit environment (see .ci/run)")
        pytest.skip("nuscenes-devkit environment not available (set POLARBEV_DEVKIT_PYTHON)")
    return exe


@pytest.fixture(scope="session")
def data_samples_infos(tmp_path_factory) -> Path:
    """prepare-data of the embedded data_samples/ (infos_train.npz, infos_val.npz), made once per session."""
    from polarbevdet_cli.main import main

    if not DATA_SAMPLES.is_dir():
        pytest.fail(f"{DATA_SAMPLES} is missing")
    out = tmp_path_factory.mktemp("data_samples_infos") / "infos"
    assert main(["prepare-data", "--dataroot", str(DATA_SAMPLES), "--out", str(out)]) == 0
    return out


# A tiny, fast training configuration for engine tests (seconds per run on one CPU thread). Its runs of a few
# steps keep the recipe's whole 100-step warm-up (warmup_max_fraction=1): a tiny lr that leaves a freshly
# initialised model's many low-score boxes, which the inference and analysis tests need to compare outputs.
FAST_TRAIN_SET = ["data.image_size=64,160", "train.log_every=1", "train.checkpoint_every=2", "train.workers=0",
                  "train.threads=1", "aux2d.mid_channels=16", "train.optim.warmup_max_fraction=1"]


@pytest.fixture(scope="session")
def tiny_polar_run(data_samples_infos, tmp_path_factory) -> Path:
    """A 4-step tiny-polar run on data_samples (checkpoints at steps 2 and 4), made once per session; read-only
    (copy it before changing anything in it)."""
    import torch

    from polarbevdet_cli.main import main

    n = torch.get_num_threads()
    run = tmp_path_factory.mktemp("tiny_polar_run") / "run"
    sets = [a for item in FAST_TRAIN_SET for a in ("--set", item)]
    assert main(["train", "--preset", "tiny-polar", "--infos", str(data_samples_infos), "--dataroot",
                 str(DATA_SAMPLES), "--run-dir", str(run), "--max-steps", "4", "--batch-size", "2", *sets]) == 0
    torch.set_num_threads(n)
    return run
