"""Declared dependencies match use: runtime = what src/ and cli/ import; test-only references in the test extra."""

from __future__ import annotations

import ast
import re
import sys
from pathlib import Path

import pytest

from conftest import REPO

IMPORT_TO_DIST = {"PIL": "pillow"}  # import name -> distribution name, where they differ
OPTIONAL = {"torchvision"}  # imported inside try/except ImportError as an optional fast path, never required
FIRST_PARTY = {"polarbevdet", "polarbevdet_cli", "conftest"}


def third_party_imports(root: Path, skip: tuple[str, ...] = ()) -> set[str]:
    found: set[str] = set()
    local = {p.stem for p in root.rglob("*.py")}  # tests import their helpers by module name
    for path in root.rglob("*.py"):
        if any(part in skip for part in path.relative_to(root).parts):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for n in names:
                top = n.split(".")[0]
                if top not in sys.stdlib_module_names and top not in FIRST_PARTY and top not in local:
                    found.add(IMPORT_TO_DIST.get(top, top).lower())
    return found


def declared() -> tuple[set[str], set[str], set[str]]:
    """(runtime, test extra, deploy extra) distribution names of pyproject.toml."""
    text = (REPO / "pyproject.toml").read_text()
    deps = re.search(r"^dependencies = \[(.*?)^\]", text, flags=re.M | re.S).group(1)
    test = re.search(r"^test = \[(.*?)\]", text, flags=re.M).group(1)
    deploy = re.search(r"^deploy = \[(.*?)\]", text, flags=re.M).group(1)

    def names(block: str) -> set[str]:
        return {re.split(r"[<>=!~ \[]", s)[0].lower() for s in re.findall(r'"([^"]+)"', block)}

    return names(deps), names(test), names(deploy)


@pytest.mark.skipif(sys.version_info < (3, 10), reason="sys.stdlib_module_names")
def test_runtime_dependencies_are_what_the_package_imports():
    runtime, _, deploy = declared()
    used = third_party_imports(REPO / "src") | third_party_imports(REPO / "cli")
    # the deploy extra (onnx, onnxruntime) is imported inside polarbevdet.deploy only, which names the extra when it
    # is missing (tests/deploy/test_deploy_cli.py)
    assert used - OPTIONAL - deploy == runtime, {"imported, not declared": used - OPTIONAL - deploy - runtime,
                                                 "declared, not imported": runtime - used}
    assert deploy <= used | {"onnxruntime"}, "the deploy extra names packages nothing imports"
    assert not OPTIONAL & runtime and not deploy & runtime


def test_deploy_extra_is_imported_by_the_deploy_package_only():
    for root in (REPO / "src", REPO / "cli"):
        for path in root.rglob("*.py"):
            if path.is_relative_to(REPO / "src/polarbevdet/deploy"):
                continue
            found = third_party_imports_of(path)
            assert not found & {"onnx", "onnxruntime"}, (path, found)


def third_party_imports_of(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


def test_test_only_references_are_in_the_test_extra():
    runtime, test, deploy = declared()
    used_by_tests = third_party_imports(REPO / "tests", skip=("devkit",))  # devkit oracles run in their own env
    assert "pytest" in test
    assert used_by_tests - OPTIONAL - runtime - deploy <= test, used_by_tests - OPTIONAL - runtime - deploy - test
    assert not test & runtime
