"""Which module of a graph does not export: the one-line message of a failed `torch.onnx.export`.

The exporter reports an unsupported operator (`aten::...`) without saying where it is. `failing_module` runs the
graph once eagerly with forward hooks that record the first positional arguments of every submodule, then exports
submodules alone, depth first: a module that fails while none of its children does is the culprit (its qualified
name and class). When no submodule fails, the culprit is the graph's own code (pooling, geometry, memory).
"""

from __future__ import annotations

import io
import warnings

import torch
from torch import nn


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:240]


def _exports(module: nn.Module, args: tuple, opset: int) -> BaseException | None:
    """None when `module(*args)` exports, else the exporter's exception."""
    was = module.training
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            torch.onnx.export(module.eval(), args, io.BytesIO(), dynamo=False, opset_version=opset)
        return None
    except Exception as exc:  # noqa: BLE001 - any failure counts
        return exc
    finally:
        module.train(was)


def _record_inputs(graph: nn.Module, args: tuple) -> tuple[dict[str, tuple], tuple[str, BaseException] | None]:
    """(first positional tensor arguments of every submodule by qualified name, (module, exception) of an eager
    failure or None)."""
    seen: dict[str, tuple] = {}
    stack: list[str] = []
    failed: list[tuple[str, BaseException]] = []
    handles = []

    def tensors_only(values) -> bool:
        return all(torch.is_tensor(v) or (isinstance(v, (list, tuple)) and all(torch.is_tensor(x) for x in v))
                   for v in values)

    for name, module in graph.named_modules():
        if not name:
            continue

        def pre(mod, inputs, name=name):
            stack.append(name)
            if name not in seen and inputs and tensors_only(inputs):
                seen[name] = tuple(x.detach().clone() if torch.is_tensor(x) else [t.detach().clone() for t in x]
                                   for x in inputs)

        def post(mod, inputs, output, name=name):
            stack.pop()

        handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]
    try:
        with torch.no_grad():
            graph(*args)
    except Exception as exc:  # noqa: BLE001 - the innermost module running when it failed
        failed.append((stack[-1] if stack else "", exc))
    finally:
        for h in handles:
            h.remove()
    return seen, (failed[0] if failed else None)


def failing_module(graph: nn.Module, args: tuple, opset: int, exc: BaseException) -> str:
    """'<qualified name> (<class>): <the exporter's first line>' for the export failure `exc` of `graph(*args)`."""
    modules = dict(graph.named_modules())
    seen, eager = _record_inputs(graph, args)
    if eager is not None:
        name, err = eager
        where = f"{name} ({type(modules[name]).__name__})" if name else type(graph).__name__
        return f"{where}: {_first_line(err)}"

    def children(parent: str) -> list[str]:
        depth = parent.count(".") + 1 if parent else 0
        return [n for n in modules if n and n.count(".") == depth and (not parent or n.startswith(parent + "."))]

    def search(parent: str) -> tuple[str, BaseException] | None:
        for child in children(parent):
            if child in seen:  # called with tensors: export it alone
                err = _exports(modules[child], seen[child], opset)
                if err is not None:
                    return search(child) or (child, err)
            else:  # a container whose children the graph calls directly (e.g. the detector itself)
                found = search(child)
                if found is not None:
                    return found
        return None

    found = search("")
    if found is None:
        return (f"{type(graph).__name__} (its own pooling / geometry / memory operations, outside the model's "
                f"modules): {_first_line(exc)}")
    name, err = found
    return f"{name} ({type(modules[name]).__name__}): {_first_line(err)}"
