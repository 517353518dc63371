"""`OnnxDetector`: an exported graph in ONNX Runtime, with its export.json and the memory protocol.

    det = OnnxDetector("out/export/model.onnx")          # or the export folder, or its export.json
    memory = None
    for frame in scene:                                  # dicts of numpy arrays named as det.spec.inputs
        maps, memory = det.run(frame, memory)            # maps: heatmap, reg, height, dim, rot, vel [, depth]
        detections = decode_maps(maps, det.grid, det.decoding)

Memory protocol (temporal graphs, docs/deploy.md): every `next_<name>` output of frame t is the `<name>` input of
frame t + 1 (`spec.memory_pairs`); a frame whose `sequence_start` is true ignores its memory inputs (the graph
refills the history from the frame itself), so the first frame of a scene may pass `memory=None` (zeros are fed)
— it must then say `sequence_start = True`. Single-frame graphs have no memory (`run` returns None for it).

The session is checked against export.json when it opens (names, shapes, element types of every input and output);
a frame is checked before it runs (a missing input, a wrong shape or dtype is one `UserError` line). Only onnxruntime
and numpy are imported.
"""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np

from polarbevdet.deploy.decode_numpy import DecodeSpec
from polarbevdet.deploy.extra import require
from polarbevdet.deploy.spec import ExportSpec, read_spec
from polarbevdet.errors import UserError

_ORT_TYPES = {"float32": "tensor(float)", "float64": "tensor(double)", "int64": "tensor(int64)",
              "bool": "tensor(bool)"}


def session_options(threads: int | None = None, *, profile_prefix: str | None = None):
    """ONNX Runtime session options: all graph optimisations, `threads` intra-op threads (None: ORT's default,
    one per physical core), sequential execution; `profile_prefix` turns ORT's per-node profiler on."""
    ort = require("onnxruntime", command="ONNX Runtime inference")
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3  # errors only: no per-node warnings on stderr
    if threads is not None:
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
    if profile_prefix is not None:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    return so


class OnnxDetector:
    """An ONNX Runtime session of an exported detector (module docstring)."""

    def __init__(self, path: str | os.PathLike, *, threads: int | None = None, providers: list[str] | None = None,
                 profile_prefix: str | None = None) -> None:
        ort = require("onnxruntime", command="ONNX Runtime inference")
        self.spec: ExportSpec = read_spec(path)
        try:
            self.session = ort.InferenceSession(str(self.spec.model_path),
                                                session_options(threads, profile_prefix=profile_prefix),
                                                providers=providers or ["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - a corrupt or foreign file is bad input
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise UserError(f"{self.spec.model_path}: ONNX Runtime cannot load it ({first[:200]})") from None
        self._check_session()
        self.grid = self.spec.grid()
        self.decoding = DecodeSpec.from_dict(self.spec.decoding)
        self._inputs = {t["name"]: t for t in self.spec.inputs}
        self._output_names = [t["name"] for t in self.spec.outputs]

    @property
    def is_temporal(self) -> bool:
        return self.spec.temporal is not None

    @property
    def batch(self) -> int:
        return self.spec.batch

    def _check_session(self) -> None:
        got = {"inputs": self.session.get_inputs(), "outputs": self.session.get_outputs()}
        for side in ("inputs", "outputs"):
            want = getattr(self.spec, side)
            have = got[side]
            if [t["name"] for t in want] != [t.name for t in have]:
                raise UserError(f"{self.spec.model_path}: its {side} {[t.name for t in have]} are not those of "
                                f"{self.spec.path.name} {[t['name'] for t in want]}")
            for w, h in zip(want, have):
                if list(h.shape) != list(w["shape"]) or h.type != _ORT_TYPES[w["dtype"]]:
                    raise UserError(f"{self.spec.model_path}: {side[:-1]} {w['name']} is {h.type} {list(h.shape)}, "
                                    f"{self.spec.path.name} says {w['dtype']} {w['shape']}")

    def empty_memory(self) -> dict[str, np.ndarray]:
        """Zeros for every memory input (valid only with sequence_start true)."""
        return {name: np.zeros(self._inputs[name]["shape"], dtype=self._inputs[name]["dtype"])
                for name, _ in self.spec.memory_pairs}

    def feed(self, frame: Mapping[str, np.ndarray], memory: Mapping[str, np.ndarray] | None) -> dict[str, np.ndarray]:
        """The checked input dict of one run: the frame's tensors and the memory (zeros when None)."""
        feed = dict(frame)
        if self.is_temporal:
            if memory is None:
                start = np.asarray(frame.get("sequence_start", False))
                if not bool(np.all(start)):
                    raise UserError("temporal ONNX graph: no memory given for a frame that does not start a sequence "
                                    "(pass the previous run's memory, or sequence_start = true)")
                memory = self.empty_memory()
            feed.update(memory)
        for name, t in self._inputs.items():
            if name not in feed:
                raise UserError(f"ONNX graph input {name!r} ({t['dtype']} {t['shape']}) is missing")
            arr = np.asarray(feed[name])
            if list(arr.shape) != t["shape"] or arr.dtype != np.dtype(t["dtype"]):
                raise UserError(f"ONNX graph input {name!r}: expected {t['dtype']} {t['shape']}, got {arr.dtype} "
                                f"{list(arr.shape)}")
            feed[name] = np.ascontiguousarray(arr)
        extra = sorted(set(feed) - set(self._inputs))
        if extra:
            raise UserError(f"ONNX graph: unknown input(s) {', '.join(extra)}")
        return feed

    def run(self, frame: Mapping[str, np.ndarray], memory: Mapping[str, np.ndarray] | None = None
            ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray] | None]:
        """One frame -> (the graph's non-memory outputs by name, the memory for the next frame or None)."""
        values = self.session.run(self._output_names, self.feed(frame, memory))
        out = dict(zip(self._output_names, values))
        if not self.is_temporal:
            return out, None
        next_memory = {name: out.pop(output) for name, output in self.spec.memory_pairs}
        return out, next_memory

    def end_profiling(self) -> str:
        """Stop ORT's profiler (sessions made with `profile_prefix`); the path of its JSON trace."""
        return self.session.end_profiling()
