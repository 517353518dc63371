"""`export.json`: everything a runtime needs beside `model.onnx` (docs/deploy.md "export.json").

    format "polarbevdet-onnx-export", schema, model_file, preset, checkpoint {path, step, weights},
    opset, batch, cameras, with_depth, inputs / outputs [{name, shape, dtype, doc}] in graph order,
    temporal {history_frames, stereo, memory: [[input, output], ...], protocol} or null,
    fixed_geometry {sample_token, pix_T_cam, post_T_img, bev_T_cam} or null,
    grid {kind, ...PolarGrid / CartesianGrid fields (polar: theta_min, theta_max in radians)},
    classes [10 names], image {size, mean, std},
    decoding {box_coder, score_threshold, top_k, post_center_range, nms {...} or null},
    model_config (the checkpoint's, `model.config.config_to_dict`), versions {...}, verification {...}, created

Reading (`read_spec`) is strict (`utils.strict_json`) and needs neither torch nor onnx: a runtime reads it with
numpy only. Every problem is one `UserError` line naming the file and the field.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from polarbevdet.errors import UserError
from polarbevdet.geometry.grids import CartesianGrid, PolarGrid

SPEC_FORMAT = "polarbevdet-onnx-export"
SPEC_SCHEMA = 1
SPEC_NAME = "export.json"
MODEL_NAME = "model.onnx"
DTYPES = ("float32", "float64", "int64", "bool")
REQUIRED = ("format", "schema", "model_file", "preset", "opset", "batch", "cameras", "inputs", "outputs", "temporal",
            "fixed_geometry", "grid", "classes", "image", "decoding", "model_config")


@dataclass(frozen=True)
class ExportSpec:
    """export.json, read and checked. `path` is the file it came from."""

    path: Path
    doc: dict[str, Any]

    @property
    def model_path(self) -> Path:
        return self.path.parent / str(self.doc["model_file"])

    @property
    def batch(self) -> int:
        return int(self.doc["batch"])

    @property
    def cameras(self) -> int:
        return int(self.doc["cameras"])

    @property
    def inputs(self) -> list[dict[str, Any]]:
        return list(self.doc["inputs"])

    @property
    def outputs(self) -> list[dict[str, Any]]:
        return list(self.doc["outputs"])

    @property
    def temporal(self) -> dict[str, Any] | None:
        return self.doc["temporal"]

    @property
    def memory_pairs(self) -> list[tuple[str, str]]:
        """(input name, output name) of every memory tensor: output of frame t -> input of frame t + 1."""
        return [] if self.temporal is None else [(a, b) for a, b in self.temporal["memory"]]

    @property
    def fixed_geometry(self) -> dict[str, Any] | None:
        return self.doc["fixed_geometry"]

    @property
    def decoding(self) -> dict[str, Any]:
        return self.doc["decoding"]

    @property
    def classes(self) -> list[str]:
        return list(self.doc["classes"])

    def grid(self) -> PolarGrid | CartesianGrid:
        """The BEV grid of the head's maps."""
        g = dict(self.doc["grid"])
        kind = g.pop("kind")
        try:  # an export.json written before partial azimuth ranges has no theta_min / theta_max: the full turn
            return PolarGrid(**g) if kind == "polar" else CartesianGrid(**g)
        except (TypeError, ValueError) as exc:
            raise UserError(f"{self.path}: grid: {exc}") from None

    def source(self) -> dict[str, Any]:
        """What a report records of the graph it scored."""
        return {"path": str(self.model_path), "preset": self.doc["preset"], "checkpoint": self.doc.get("checkpoint"),
                "opset": self.doc["opset"], "fixed_geometry": self.fixed_geometry is not None}


def grid_dict(grid: PolarGrid | CartesianGrid) -> dict[str, Any]:
    """A grid as export.json holds it (kind + its dataclass fields)."""
    from dataclasses import asdict

    return {"kind": grid.kind, **asdict(grid)}


def write_spec(path: str | os.PathLike, doc: dict[str, Any]) -> None:
    """Write export.json (atomically), after checking it reads back."""
    from polarbevdet.utils.atomic import write_json_atomic

    doc = {"format": SPEC_FORMAT, "schema": SPEC_SCHEMA, **doc}
    check_spec(doc, source=str(path))
    write_json_atomic(path, doc, indent=2)


def read_spec(path: str | os.PathLike) -> ExportSpec:
    """export.json of an export folder, `model.onnx` (its export.json beside it) or export.json itself."""
    from polarbevdet.utils import strict_json

    p = Path(path)
    spec_path = p / SPEC_NAME if p.is_dir() else (p if p.name == SPEC_NAME else p.parent / SPEC_NAME)
    if not spec_path.is_file():
        raise UserError(f"{path}: no {SPEC_NAME} beside it (write both with `polarbev export --out DIR`)")
    doc = strict_json.load(spec_path, what=SPEC_NAME)
    check_spec(doc, source=str(spec_path))
    spec = ExportSpec(path=spec_path, doc=doc)
    if not spec.model_path.is_file():
        raise UserError(f"{spec_path}: its model file {spec.model_path.name} is missing")
    if p.is_file() and p.name != SPEC_NAME and p.resolve() != spec.model_path.resolve():
        raise UserError(f"{path}: {spec_path} describes {spec.model_path.name}, not {p.name}")
    return spec


def check_spec(doc: Any, *, source: str) -> None:
    """Structure and types of an export.json document; one UserError line per first problem."""
    if not isinstance(doc, dict) or doc.get("format") != SPEC_FORMAT:
        raise UserError(f"{source}: not a polarbevdet export description (no '{SPEC_FORMAT}' format key)")
    schema = doc.get("schema")
    if not isinstance(schema, int) or isinstance(schema, bool) or schema > SPEC_SCHEMA or schema < 1:
        raise UserError(f"{source}: schema {schema!r}: this polarbevdet reads schema {SPEC_SCHEMA}")
    missing = [k for k in REQUIRED if k not in doc]
    if missing:
        raise UserError(f"{source}: missing {', '.join(missing)}")
    for key in ("opset", "batch", "cameras"):
        v = doc[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise UserError(f"{source}: {key}: expected a positive integer, got {v!r}")
    names = set()
    for side in ("inputs", "outputs"):
        if not isinstance(doc[side], list) or not doc[side]:
            raise UserError(f"{source}: {side}: expected a non-empty list")
        for i, t in enumerate(doc[side]):
            ok = (isinstance(t, dict) and isinstance(t.get("name"), str) and t.get("dtype") in DTYPES
                  and isinstance(t.get("shape"), list)
                  and all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in t["shape"]))
            if not ok:
                raise UserError(f"{source}: {side}[{i}]: expected {{name, shape [ints], dtype in {', '.join(DTYPES)}}}")
            if t["name"] in names:
                raise UserError(f"{source}: {side}[{i}]: the name {t['name']!r} is used twice")
            names.add(t["name"])
    inputs = {t["name"] for t in doc["inputs"]}
    outputs = {t["name"] for t in doc["outputs"]}
    for name in ("images", "pix_T_cam", "post_T_img", "bev_T_cam"):
        if name not in inputs:
            raise UserError(f"{source}: inputs: no {name!r}")
    for name in ("heatmap", "reg", "height", "dim", "rot", "vel"):
        if name not in outputs:
            raise UserError(f"{source}: outputs: no {name!r}")
    temporal = doc["temporal"]
    if temporal is not None:
        pairs = temporal.get("memory") if isinstance(temporal, dict) else None
        if not isinstance(pairs, list) or not all(isinstance(p, list) and len(p) == 2 and p[0] in inputs
                                                  and p[1] in outputs for p in pairs):
            raise UserError(f"{source}: temporal.memory: expected [[input, output], ...] naming graph tensors")
    grid = doc["grid"]
    if not isinstance(grid, dict) or grid.get("kind") not in ("polar", "cartesian"):
        raise UserError(f"{source}: grid: expected {{kind: polar | cartesian, ...}}")
    if not isinstance(doc["classes"], list) or not all(isinstance(c, str) for c in doc["classes"]):
        raise UserError(f"{source}: classes: expected a list of class names")
    dec = doc["decoding"]
    keys = ("box_coder", "score_threshold", "top_k", "post_center_range", "nms")
    if not isinstance(dec, dict) or any(k not in dec for k in keys):
        raise UserError(f"{source}: decoding: expected the keys {', '.join(keys)}")
    if not isinstance(doc["model_config"], dict):
        raise UserError(f"{source}: model_config: expected an object")
