"""Read a `torch.save` file without running what it names: tensors, storages and plain containers only.

Foreign checkpoints (the authors' mmcv files: `{meta, state_dict[, optimizer]}`) may hold objects in `meta` that
`torch.load(weights_only=True)` refuses (an mmcv `ConfigDict`, numpy scalars of a hook's message). `load_torch_file`
tries `torch.load(weights_only=True)` first; when that refuses a global, a restricted unpickler reads the file's zip
archive itself:

- tensors and storages are rebuilt by this module from the archive's raw bytes (`data/<key>` records, the storage
  type naming the dtype), never by a function the file names;
- `collections.OrderedDict`, `set`, `frozenset`, `torch.Size`, torch dtypes and `_codecs.encode` (protocol-2 bytes)
  are the only real globals, each with a fixed, harmless meaning;
- any other global becomes an `InertObject` placeholder class named after it: an object the pickle rebuilds from a
  class (NEWOBJ, `copyreg._reconstructor`, numpy's array / scalar / dtype builders) becomes inert data (its
  arguments, state, items and list items kept as plain values);
- a *call* of any other global (REDUCE of `os.system`, `builtins.eval`, `subprocess.Popen`, ...) is refused: a
  `UnsafePickle` error names the global. Nothing the file names is ever imported or called.

`load_torch_file(path) -> LoadedFile(obj, restricted)`; errors are one-line `UserError`s naming the file.
"""

from __future__ import annotations

import io
import pickle
import zipfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from polarbevdet.errors import UserError

_DTYPES: dict[str, torch.dtype] = {
    "float32": torch.float32, "float": torch.float32, "float64": torch.float64, "double": torch.float64,
    "float16": torch.float16, "half": torch.float16, "bfloat16": torch.bfloat16, "int64": torch.int64,
    "long": torch.int64, "int32": torch.int32, "int": torch.int32, "int16": torch.int16, "short": torch.int16,
    "int8": torch.int8, "uint8": torch.uint8, "bool": torch.bool, "complex64": torch.complex64,
    "complex128": torch.complex128,
}
_STORAGES: dict[str, torch.dtype] = {  # legacy typed storage classes -> element dtype
    "FloatStorage": torch.float32, "DoubleStorage": torch.float64, "HalfStorage": torch.float16,
    "BFloat16Storage": torch.bfloat16, "LongStorage": torch.int64, "IntStorage": torch.int32,
    "ShortStorage": torch.int16, "CharStorage": torch.int8, "ByteStorage": torch.uint8, "BoolStorage": torch.bool,
    "ComplexFloatStorage": torch.complex64, "ComplexDoubleStorage": torch.complex128, "UntypedStorage": torch.uint8,
}
_DATA_BUILDERS = {  # globals whose call only rebuilds data: kept inert (never called)
    "numpy.core.multiarray._reconstruct", "numpy._core.multiarray._reconstruct", "numpy.core.multiarray.scalar",
    "numpy._core.multiarray.scalar", "numpy.dtype", "numpy.ndarray", "copyreg._reconstructor", "torch.device",
}


class UnsafePickle(Exception):
    """The file asks to call a global that is not one of the few data builders."""


class InertObject:
    """A stand-in for an object of a class the file names (never imported): what the pickle gave it, as data."""

    qualname = "?"

    def __new__(cls, *args: Any, **kwargs: Any) -> "InertObject":
        obj = object.__new__(cls)
        obj.args, obj.kwargs, obj.state, obj.items, obj.list_items = list(args), dict(kwargs), None, {}, []
        return obj

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def __setitem__(self, key: Any, value: Any) -> None:
        self.items[key] = value

    def append(self, value: Any) -> None:
        self.list_items.append(value)

    def extend(self, values: Any) -> None:
        self.list_items.extend(values)

    def __repr__(self) -> str:
        return f"<inert {self.qualname}>"


class _InertMeta(type):
    """Calling a placeholder class (REDUCE, INST) is a function call of the named global: refused."""

    def __call__(cls, *args: Any, **kwargs: Any) -> Any:
        raise UnsafePickle(cls.qualname)


def _placeholder(qualname: str) -> type:
    return _InertMeta(qualname.rsplit(".", 1)[-1], (InertObject,), {"qualname": qualname})


def _inert_call(qualname: str):
    """A data builder's stand-in: records its arguments as an inert object (numpy scalars, `_reconstructor`)."""
    cls = _placeholder(qualname)

    def build(*args: Any, **kwargs: Any) -> InertObject:
        return InertObject.__new__(cls, *args, **kwargs)

    return build


@dataclass
class _Storage:
    dtype: torch.dtype
    flat: torch.Tensor  # (numel,) of dtype


class _StorageType:
    def __init__(self, dtype: torch.dtype) -> None:
        self.dtype = dtype


def _codecs_encode(text: Any, encoding: str = "latin1") -> bytes:
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafePickle("_codecs.encode")
    return text.encode("latin1")


def _rebuild(storage: Any, offset: int, size: Any, stride: Any, *_rest: Any) -> torch.Tensor:
    if not isinstance(storage, _Storage):
        raise UnsafePickle("torch._utils._rebuild_tensor_v2 (without a storage of the archive)")
    size, stride, offset = tuple(int(s) for s in size), tuple(int(s) for s in stride), int(offset)
    last = offset + sum((s - 1) * st for s, st in zip(size, stride))  # the view's last element
    empty = any(s == 0 for s in size)
    if len(size) != len(stride) or offset < 0 or min(stride, default=0) < 0 or \
            (not empty and last >= storage.flat.numel()):
        raise UnsafePickle("torch._utils._rebuild_tensor_v2 (a view outside its storage)")
    return storage.flat.as_strided(size, stride, offset)


def _rebuild_v3(storage: Any, offset: int, size: Any, stride: Any, requires_grad: Any, hooks: Any, dtype: Any,
                *_rest: Any) -> torch.Tensor:
    return _rebuild(storage, offset, size, stride)


def _rebuild_parameter(data: Any, *_rest: Any) -> Any:
    if not isinstance(data, torch.Tensor):
        raise UnsafePickle("torch._utils._rebuild_parameter (not a tensor)")
    return data


def _rebuild_from_type(func: Any, _new_type: Any, args: Any, _state: Any) -> Any:
    """torch's `_rebuild_from_type_v2(func, type, args, state)`: only for our own tensor rebuilders."""
    if func not in (_rebuild, _rebuild_v3, _rebuild_parameter):
        raise UnsafePickle("torch._tensor._rebuild_from_type_v2 (with a function that does not rebuild a tensor)")
    return func(*args)


def _size(dims: Any = ()) -> tuple[int, ...]:
    return tuple(int(d) for d in dims)


_REAL: dict[str, Any] = {
    "collections.OrderedDict": OrderedDict,
    "builtins.set": set, "builtins.frozenset": frozenset, "__builtin__.set": set,
    "_codecs.encode": _codecs_encode, "torch.Size": _size,
    "torch._utils._rebuild_tensor": _rebuild, "torch._utils._rebuild_tensor_v2": _rebuild,
    "torch._utils._rebuild_tensor_v3": _rebuild_v3, "torch._utils._rebuild_parameter": _rebuild_parameter,
    "torch._utils._rebuild_parameter_with_state": _rebuild_parameter,
    "torch._tensor._rebuild_from_type_v2": _rebuild_from_type,
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, data: bytes, records: dict[str, bytes], big_endian: bool) -> None:
        super().__init__(io.BytesIO(data))
        self.records = records
        self.big_endian = big_endian
        self.storages: dict[str, _Storage] = {}
        self.inert: set[str] = set()

    def find_class(self, module: str, name: str) -> Any:
        qualname = f"{module}.{name}"
        if qualname in _REAL:
            return _REAL[qualname]
        if module in ("torch", "torch.storage") and name in _STORAGES:
            return _StorageType(_STORAGES[name])
        if module == "torch" and name in _DTYPES:
            return _DTYPES[name]
        self.inert.add(qualname)
        if qualname in _DATA_BUILDERS:
            return _inert_call(qualname)
        return _placeholder(qualname)

    def persistent_load(self, pid: Any) -> Any:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise UnsafePickle(f"a persistent id {type(pid).__name__} that is not a tensor storage")
        _, kind, key, _location, numel = pid
        if not isinstance(kind, _StorageType):
            raise UnsafePickle("a storage of an unknown type")
        key = str(key)
        if key not in self.storages:
            if key not in self.records:
                raise UnsafePickle(f"storage record data/{key}, which the archive does not hold")
            raw = bytearray(self.records[key])
            flat = torch.frombuffer(raw, dtype=kind.dtype) if raw else torch.empty(0, dtype=kind.dtype)
            if self.big_endian and flat.element_size() > 1:
                raise UnsafePickle("a big-endian archive (not supported)")
            if flat.numel() < int(numel):
                raise UnsafePickle(f"storage record data/{key} shorter than its {numel} elements")
            self.storages[key] = _Storage(kind.dtype, flat)
        return self.storages[key]


@dataclass
class LoadedFile:
    obj: Any
    restricted: bool  # read by the restricted unpickler (torch's weights_only loader refused a global)
    inert: list[str] = field(default_factory=list)  # the globals kept as inert data


def _first_line(exc: BaseException) -> str:
    text = (str(exc).strip().splitlines() or [""])[0]
    return f"{type(exc).__name__}: {text[:160]}" if text else type(exc).__name__


def _read_archive(path: Path) -> tuple[bytes, dict[str, bytes], bool]:
    """(data.pkl, {storage key: bytes}, big endian) of a torch zip archive."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
            pkl = [n for n in names if n.count("/") == 1 and n.endswith("/data.pkl")]
            if len(pkl) != 1:
                raise UserError(f"{path}: not a torch checkpoint archive (no single <name>/data.pkl)")
            prefix = pkl[0][: -len("data.pkl")]
            data = archive.read(pkl[0])
            records = {n[len(prefix) + 5:]: archive.read(n) for n in names if n.startswith(prefix + "data/")}
            order = archive.read(prefix + "byteorder").decode().strip() if prefix + "byteorder" in names else "little"
    except (zipfile.BadZipFile, KeyError, OSError) as exc:
        raise UserError(f"{path}: not a readable torch checkpoint archive ({_first_line(exc)})") from None
    return data, records, order == "big"


def load_torch_file(path: str | Path) -> LoadedFile:
    """The object of a `torch.save` file, read without executing anything it names (module docstring)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder; expected a checkpoint file")
    if not path.is_file():
        raise UserError(f"{path}: checkpoint not found")
    try:
        return LoadedFile(obj=torch.load(path, map_location="cpu", weights_only=True), restricted=False)
    except pickle.UnpicklingError as exc:  # e.g. a global the weights-only loader does not allow: read it ourselves
        refused = exc
    except Exception as exc:  # noqa: BLE001 - anything else: not a torch file
        raise UserError(f"{path}: not a readable torch checkpoint ({_first_line(exc)})") from None
    if not zipfile.is_zipfile(path):
        raise UserError(f"{path}: not a readable torch checkpoint ({_first_line(refused)})")
    data, records, big_endian = _read_archive(path)
    unpickler = _RestrictedUnpickler(data, records, big_endian)
    try:
        obj = unpickler.load()
    except UnsafePickle as exc:
        raise UserError(f"{path}: refused: the pickle calls {exc} (only tensors, storages and plain data are read; "
                        "nothing a checkpoint names is imported or called)") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, RuntimeError, KeyError) as exc:
        raise UserError(f"{path}: not a readable torch checkpoint ({_first_line(exc)})") from None
    return LoadedFile(obj=obj, restricted=True, inert=sorted(unpickler.inert))


__all__ = ["InertObject", "LoadedFile", "UnsafePickle", "load_torch_file"]
