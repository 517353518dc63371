"""Layering of the whole package: imports only run down the layers (issue 24), no import cycle in the lower
packages, not even one closed through a function-level import, and no private name imported across modules.

The layers, lowest first (an arrow is allowed only downwards; `LAYER_RULES` lists what each may not import):
    errors, utils  <  geometry  <  data  <  model  <  checkpoint  <  inference  <  engine / analysis / deploy  <  cli
    eval (the metric) and synthetic (the generator) sit beside model: they use data and geometry only, and eval
    never imports torch (the `polarbev eval --results` path stays light).
Function-level imports count like top-level ones: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import REPO

SRC = REPO / "src"
PACKAGES = ("polarbevdet.data", "polarbevdet.eval", "polarbevdet.synthetic", "polarbevdet.utils",
            "polarbevdet.geometry", "polarbevdet.checkpoint")  # cycle-free as a whole

_ABOVE_DATA = ("polarbevdet.model", "polarbevdet.engine", "polarbevdet.eval", "polarbevdet.inference",
               "polarbevdet.analysis", "polarbevdet.deploy", "polarbevdet.synthetic", "polarbevdet.checkpoint")
LAYER_RULES: dict[str, tuple[str, ...]] = {
    "polarbevdet.utils": ("polarbevdet.data", "polarbevdet.geometry") + _ABOVE_DATA,
    "polarbevdet.geometry": ("polarbevdet.data",) + _ABOVE_DATA,
    "polarbevdet.data": _ABOVE_DATA,
    "polarbevdet.eval": ("torch",) + tuple(m for m in _ABOVE_DATA if m != "polarbevdet.eval"),
    "polarbevdet.synthetic": tuple(m for m in _ABOVE_DATA if m != "polarbevdet.synthetic"),
    "polarbevdet.model": ("polarbevdet.engine", "polarbevdet.eval", "polarbevdet.inference", "polarbevdet.analysis",
                          "polarbevdet.deploy", "polarbevdet.synthetic", "polarbevdet.checkpoint"),
    "polarbevdet.checkpoint": ("polarbevdet.engine", "polarbevdet.inference", "polarbevdet.analysis",
                               "polarbevdet.deploy"),
    "polarbevdet.inference": ("polarbevdet.engine", "polarbevdet.analysis", "polarbevdet.deploy"),
    "polarbevdet.analysis": ("polarbevdet.engine", "polarbevdet.deploy"),
    "polarbevdet.deploy": ("polarbevdet.engine", "polarbevdet.analysis"),
    "polarbevdet.engine": ("polarbevdet.analysis", "polarbevdet.deploy"),
    "polarbevdet": ("polarbevdet_cli",),  # the library never imports the command-line layer
}


def _module_name(path: Path) -> str:
    parts = path.relative_to(SRC).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> list[tuple[str, list[str]]]:
    """(imported module, names) of every import outside `if TYPE_CHECKING:` blocks, at any level."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for child in node.body for n in ast.walk(child)}
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out.extend((a.name, []) for a in node.names)
    return out


def _graph() -> tuple[dict[str, set[str]], list[str]]:
    modules = {_module_name(p): p for p in SRC.glob("polarbevdet/**/*.py")}
    graph: dict[str, set[str]] = {}
    private: list[str] = []
    for name, path in modules.items():
        deps = set()
        for target, names in _imports(path):
            if target in modules:
                deps.add(target)
                private += [f"{name} imports {target}.{n}" for n in names if n.startswith("_") and not n.startswith("__")]
            for n in names:  # `from pkg import module`
                if f"{target}.{n}" in modules:
                    deps.add(f"{target}.{n}")
        graph[name] = deps
    return graph, private


def test_no_import_cycle_in_the_data_eval_synthetic_utils_packages():
    graph, _ = _graph()
    inside = {m for m in graph if m.startswith(PACKAGES)}
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m] & inside):
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(inside):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def _all_imports() -> dict[str, list[str]]:
    """module -> every module it imports (including `from pkg import module` targets)."""
    out = {}
    for path in SRC.glob("polarbevdet/**/*.py"):
        targets = []
        for target, names in _imports(path):
            targets.append(target)
            targets += [f"{target}.{n}" for n in names]
        out[_module_name(path)] = targets
    return out


def _inside(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def layer_violations(imports: dict[str, list[str]]) -> list[str]:
    return sorted({f"{m} imports {t}" for m, targets in imports.items() for t in targets
                   for layer, forbidden in LAYER_RULES.items() if _inside(m, layer)
                   for f in forbidden if _inside(t, f)})


def test_imports_run_down_the_layers():
    assert layer_violations(_all_imports()) == []


def test_the_layer_rules_catch_upward_imports():
    """The check is not vacuous: upward imports are reported, downward ones are not."""
    probe = {"polarbevdet.data.loading.dataset": ["polarbevdet.model.detector", "polarbevdet.geometry.grids"],
             "polarbevdet.eval.metrics": ["torch", "numpy"],
             "polarbevdet.inference.predict": ["polarbevdet.engine.loop", "polarbevdet.checkpoint"],
             "polarbevdet.model.detector": ["polarbevdet_cli.main", "polarbevdet.data.loading.batch"]}
    assert layer_violations(probe) == [
        "polarbevdet.data.loading.dataset imports polarbevdet.model.detector",
        "polarbevdet.eval.metrics imports torch",
        "polarbevdet.inference.predict imports polarbevdet.engine.loop",
        "polarbevdet.model.detector imports polarbevdet_cli.main"]


def test_no_private_name_is_imported_across_modules():
    _, private = _graph()
    assert private == []
