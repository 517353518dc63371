"""The package list in pyproject.toml covers every sub-package (a non-editable install would miss one)."""

from __future__ import annotations

import ast
import re

from conftest import REPO


def _declared_packages() -> set[str]:
    text = (REPO / "pyproject.toml").read_text()
    match = re.search(r"^packages = (\[.*?\])$", text, flags=re.M)
    assert match, "pyproject.toml must list [tool.setuptools] packages"
    return set(ast.literal_eval(match.group(1)))


def test_every_subpackage_is_declared() -> None:
    src = REPO / "src"
    found = {".".join(p.parent.relative_to(src).parts) for p in (src / "polarbevdet").rglob("__init__.py")}
    found.add("polarbevdet_cli")
    assert found == _declared_packages()


def test_resources_are_package_data() -> None:
    text = (REPO / "pyproject.toml").read_text()
    assert '"polarbevdet.resources" = ["*.json"]' in text
    for name in ("splits.json", "detection_cvpr_2019.json", "camera_calibrations.json"):
        assert (REPO / "src/polarbevdet/resources" / name).is_file()
