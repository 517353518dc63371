"""Ground-truth annotations of the 10 detection classes, per sample, straight from the nuScenes tables.

One pass over `sample_annotation` (1.2 M records on trainval) collects the annotations of the requested
samples; everything after that is vectorised numpy. This is the single place that turns the tables into GT
boxes: the metric (`polarbevdet.eval.gt`) uses the global boxes as they are, the data layer rotates them
into the ego frame.

Rules (spec `nuscenes_detection_eval.md` §2, as nuscenes-devkit 1.2.0 `load_gt` / `NuScenes.box_velocity`):
- category of an annotation = category of its instance; mapped to a detection class with
  `CATEGORY_TO_DETECTION`, anything else dropped, except `static_object.bicycle_rack`, kept apart as racks;
- attribute: 0 tokens -> '', 1 token -> that attribute's name (must be one of the 8), >= 2 -> error;
- velocity: finite difference over the annotation's own prev/next (centred if both exist, limit 3.0 s;
  one-sided limit 1.5 s; strictly larger time difference -> NaN; neither -> NaN), x and y only;
- order: within a sample, the order of the `sample_annotation` table (the devkit's `sample['anns']`).

Fast path (module `polarbevdet.data.nuscenes.fast.annotation_columns`, used by `prepare-data`): a well-formed
`sample_annotation` table is decoded into slotted structs under a strict schema and turned into columns for
the whole table (prev/next linked through sorted numeric keys of the hex tokens, velocities by the same
`devkit_velocity` below); anything the schema or the checks do not accept sends the caller to the general path
above, which gives the same boxes and the one-line errors. `load_annotations_flat(..., columns=)` then only
selects (`columns.select`); this module does not import that one.

Imports numpy only (no torch): the metric must start fast.
"""

from __future__ import annotations

from dataclasses import dataclass
from operator import itemgetter
from typing import Any, Sequence

import numpy as np

from polarbevdet.data.classes import ATTRIBUTE_SET, BICYCLE_RACK_CATEGORY, CATEGORY_TO_DETECTION
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.errors import UserError

# devkit `box_velocity(max_time_diff=1.5)`; doubled for a centred difference.
VELOCITY_MAX_TIME_DIFF = 1.5

RACK = "__rack__"  # `instance_classes` value of a bicycle rack
_SAMPLE_TOKEN = itemgetter("sample_token")


@dataclass
class SampleAnnotations:
    """The annotations of one sample: 10 detection classes only, in `sample_annotation` table order."""

    tokens: list[str]  # N  sample_annotation tokens
    instance_tokens: list[str]  # N
    detection_names: list[str]  # N  one of DETECTION_CLASSES
    translation: np.ndarray  # N, 3  global box centre (m)
    size_wlh: np.ndarray  # N, 3  nuScenes order w, l, h (m)
    rotation: np.ndarray  # N, 4  (w, x, y, z) global
    velocity: np.ndarray  # N, 2  global vx, vy (m/s), devkit box_velocity rule; NaN where it gives NaN
    attribute_names: list[str]  # N  '' if none
    num_lidar_pts: np.ndarray  # N int64
    num_radar_pts: np.ndarray  # N int64
    visibility_tokens: list[str]  # N
    rack_translation: np.ndarray  # R, 3  every bicycle rack annotated in this sample
    rack_size_wlh: np.ndarray  # R, 3
    rack_rotation: np.ndarray  # R, 4

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def num_pts(self) -> np.ndarray:
        """lidar + radar points (the devkit's `num_pts`, used by the point filter)."""
        return self.num_lidar_pts + self.num_radar_pts


@dataclass
class FlatAnnotations:
    """`SampleAnnotations` of many samples concatenated, sample-major (table order within a sample)."""

    sample_tokens: list[str]  # S  the requested samples (duplicates removed)
    sample: np.ndarray  # N int64  index into sample_tokens (non-decreasing)
    tokens: list[str]
    instance_tokens: list[str]
    detection_names: list[str]
    translation: np.ndarray  # N, 3
    size_wlh: np.ndarray  # N, 3
    rotation: np.ndarray  # N, 4
    velocity: np.ndarray  # N, 2
    attribute_names: list[str]
    num_lidar_pts: np.ndarray  # N int64
    num_radar_pts: np.ndarray  # N int64
    visibility_tokens: list[str]
    rack_sample: np.ndarray  # R int64 (non-decreasing)
    rack_translation: np.ndarray  # R, 3
    rack_size_wlh: np.ndarray  # R, 3
    rack_rotation: np.ndarray  # R, 4


def _missing_field(table: str, rec: Any, field: str) -> UserError:
    token = rec.get("token", "?") if isinstance(rec, dict) else "?"
    return UserError(f"table {table}: record {token} has no field '{field}'")


def _float_array(records: list[dict], field: str, width: int, table: str = "sample_annotation") -> np.ndarray:
    """records[i][field] as an (n, width) float64 array; one-line error naming the first bad record."""
    if not records:
        return np.zeros((0, width), dtype=np.float64)
    try:
        arr = np.array([r[field] for r in records], dtype=np.float64)
        if arr.shape == (len(records), width):
            return arr
    except KeyError:
        bad = next(r for r in records if field not in r)
        raise _missing_field(table, bad, field) from None
    except (TypeError, ValueError):
        pass
    for r in records:
        v = r[field]
        ok = isinstance(v, list) and len(v) == width
        ok = ok and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
        if not ok:
            raise UserError(f"table {table}: record {r.get('token', '?')} field '{field}' = {v!r}: "
                            f"expected a list of {width} numbers")
    raise UserError(f"table {table}: field '{field}': expected lists of {width} numbers")  # pragma: no cover


def _int_array(records: list[dict], field: str, table: str = "sample_annotation") -> np.ndarray:
    try:
        return np.array([r[field] for r in records], dtype=np.int64).reshape(len(records))
    except KeyError:
        bad = next(r for r in records if field not in r)
        raise _missing_field(table, bad, field) from None
    except (TypeError, ValueError):
        bad = next(r for r in records if not isinstance(r[field], int) or isinstance(r[field], bool))
        raise UserError(f"table {table}: record {bad.get('token', '?')} field '{field}' = {bad[field]!r}: "
                        "expected an integer") from None


def instance_classes(tables: NuScenesTables) -> dict[str, str | None]:
    """instance token -> detection class, `RACK`, or None (dropped category)."""
    cat_name: dict[str, str] = {}
    for c in tables.table("category"):
        cat_name[tables.field("category", c, "token")] = tables.field("category", c, "name")
    out: dict[str, str | None] = {}
    for inst in tables.table("instance"):
        ctok = tables.field("instance", inst, "category_token")
        name = cat_name.get(ctok) if isinstance(ctok, str) else None
        if name is None:
            tables.follow("instance", inst, "category_token", "category")  # raises the one-line error
        if name == BICYCLE_RACK_CATEGORY:
            out[inst["token"]] = RACK
        else:
            out[inst["token"]] = CATEGORY_TO_DETECTION.get(name)
    return out


def _attribute_name(tables: NuScenesTables, rec: dict, attr_names: dict[str, str]) -> str:
    toks = rec.get("attribute_tokens")
    if toks is None:
        raise _missing_field("sample_annotation", rec, "attribute_tokens")
    if not isinstance(toks, list):
        raise UserError(f"table sample_annotation: record {rec['token']} field 'attribute_tokens' = {toks!r}: "
                        "expected a list")
    if not toks:
        return ""
    if len(toks) > 1:
        raise UserError(f"table sample_annotation: record {rec['token']} field 'attribute_tokens' has "
                        f"{len(toks)} entries; a GT annotation has at most one attribute")
    name = attr_names.get(toks[0]) if isinstance(toks[0], str) else None
    if name is None:
        tables.get("attribute", toks[0], source=("sample_annotation", rec["token"], "attribute_tokens"))
        raise UserError(f"table attribute: record {toks[0]} has no field 'name'")  # pragma: no cover
    if name not in ATTRIBUTE_SET:
        raise UserError(f"table attribute: record {toks[0]} name {name!r} is not one of the 8 nuScenes "
                        f"attribute names (used by sample_annotation {rec['token']})")
    return name


def _attribute_names(tables: NuScenesTables, recs: list[dict], attr_names: dict[str, str]) -> list[str]:
    try:  # fast path: 0 or 1 known attribute per annotation
        toks = [r["attribute_tokens"] for r in recs]
        if set(map(type, toks)) <= {list} and set(map(len, toks)) <= {0, 1}:
            names = [attr_names.get(t[0]) if t else "" for t in toks]
            if set(names) <= ATTRIBUTE_SET | {""}:
                return names
    except (KeyError, TypeError):
        pass
    return [_attribute_name(tables, r, attr_names) for r in recs]


def _velocities(tables: NuScenesTables, recs: list[dict], trans: np.ndarray) -> np.ndarray:
    """devkit `NuScenes.box_velocity(token)[:2]` for each record, vectorised. Shape n, 2."""
    n = len(recs)
    if n == 0:
        return np.zeros((0, 2), dtype=np.float64)
    sa = tables.table("sample_annotation")
    sa_index = tables.index("sample_annotation")
    sample_index = tables.index("sample")
    samples = tables.table("sample")

    def neighbour(rec: dict, field: str) -> int:
        tok = rec.get(field)
        if tok is None:
            raise _missing_field("sample_annotation", rec, field)
        if tok == "":
            return -1
        pos = sa_index.get(tok) if isinstance(tok, str) else None
        if pos is None:
            tables.get("sample_annotation", tok, source=("sample_annotation", rec["token"], field))
        return pos

    def timestamp(rec: dict) -> int:
        stok = rec["sample_token"]
        pos = sample_index.get(stok) if isinstance(stok, str) else None
        if pos is None:
            tables.get("sample", stok, source=("sample_annotation", rec.get("token", "?"), "sample_token"))
        ts = samples[pos].get("timestamp")
        if not isinstance(ts, int) or isinstance(ts, bool):
            raise UserError(f"table sample: record {stok} field 'timestamp' = {ts!r}: expected an integer (µs)")
        return ts

    def positions(field: str) -> np.ndarray:
        try:  # fast path: plain dict lookups; -1 = none, -2 = dangling (the slow path names it)
            pos = [sa_index.get(t, -2) if t else -1 for t in (r[field] for r in recs)]
            arr = np.array(pos, dtype=np.int64)
            if not (arr == -2).any():
                return arr
        except (KeyError, TypeError):
            pass
        return np.fromiter((neighbour(r, field) for r in recs), dtype=np.int64, count=n)

    def timestamps(records: list[dict]) -> np.ndarray:
        try:
            return np.array([ts_of[r["sample_token"]] for r in records], dtype=np.int64)
        except (KeyError, TypeError):
            return np.array([timestamp(r) for r in records], dtype=np.int64)

    ts_of = {rec.get("token"): rec.get("timestamp") for rec in samples}
    if not set(map(type, ts_of.values())) <= {int}:
        bad = next(rec for rec in samples if type(rec.get("timestamp")) is not int)
        raise UserError(f"table sample: record {bad.get('token', '?')} field 'timestamp' = "
                        f"{bad.get('timestamp')!r}: expected an integer (µs)")
    prev, nxt = positions("prev"), positions("next")
    has_prev, has_next = prev >= 0, nxt >= 0

    # Neighbour records: their translations and sample timestamps.
    need = np.sort(np.concatenate([prev[has_prev], nxt[has_next]]))  # unique (np.unique would import numpy.ma)
    need = need[np.concatenate([[True], need[1:] != need[:-1]])] if need.size else need
    need_recs = [sa[i] for i in need.tolist()]
    need_trans = _float_array(need_recs, "translation", 3)
    need_ts = timestamps(need_recs)
    own_ts = timestamps(recs)

    def lookup(pos: np.ndarray, has: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = trans.copy()
        ts = own_ts.copy()
        if has.any():
            j = np.searchsorted(need, pos[has])
            t[has] = need_trans[j]
            ts[has] = need_ts[j]
        return t, ts

    first_t, first_ts = lookup(prev, has_prev)
    last_t, last_ts = lookup(nxt, has_next)
    return devkit_velocity(first_t, first_ts, last_t, last_ts, has_prev=has_prev, has_next=has_next)


def devkit_velocity(first_center: np.ndarray, first_time_us: np.ndarray, last_center: np.ndarray,
                    last_time_us: np.ndarray, *, has_prev: np.ndarray, has_next: np.ndarray) -> np.ndarray:
    """The devkit's `box_velocity(token)[:2]` of N annotations (spec §2.4). Shape N, 2.

    first = the previous annotation (prev) if there is one, else the annotation itself; last = next, else itself;
    centres (N, 3) in m (or only their x, y: (N, 2)), times (N,) the µs timestamps of their samples. Centred
    difference when both neighbours exist (time limit 3.0 s), one-sided otherwise (1.5 s); a strictly larger time
    difference, or no neighbour, is NaN.
    """
    vel = last_center[:, :2] - first_center[:, :2]  # N, 2  the position difference, divided in place below
    # 1e-6 * timestamp in float64, each converted before subtracting (as the devkit does).
    time_diff = last_time_us.astype(np.float64)
    time_diff *= 1e-6
    first_s = first_time_us.astype(np.float64)
    first_s *= 1e-6
    time_diff -= first_s
    del first_s
    too_long = np.where(has_prev & has_next, time_diff > 2.0 * VELOCITY_MAX_TIME_DIFF,
                        time_diff > VELOCITY_MAX_TIME_DIFF)
    with np.errstate(divide="ignore", invalid="ignore"):
        vel /= time_diff[:, None]
    vel[(~has_prev & ~has_next) | too_long] = np.nan
    return vel


def load_annotations_flat(tables: NuScenesTables, sample_tokens: Sequence[str], *,
                          columns: Any = None) -> FlatAnnotations:
    """The annotations of all requested samples as flat arrays, sample-major (see `load_annotations`).

    `columns`: the `annotation_columns.AnnotationColumns` of the same tables; the result is then selected from
    them (`columns.select`: identical, without reading table `sample_annotation` here)."""
    want: dict[str, int] = {}
    for tok in sample_tokens:
        tables.get("sample", tok)  # unknown sample -> one-line error
        want.setdefault(tok, len(want))
    order_tokens = list(want)
    if columns is not None:
        return columns.select(tables, order_tokens)
    inst_class = instance_classes(tables)
    attr_names = {a["token"]: a.get("name") for a in tables.table("attribute") if isinstance(a, dict)}

    det_recs: list[dict] = []
    det_sidx: list[int] = []
    det_names: list[str] = []
    rack_recs: list[dict] = []
    rack_sidx: list[int] = []
    sa = tables.table("sample_annotation")
    try:  # C-level passes: sample of every record, then the class of the selected ones
        sidx = list(map(want.get, map(_SAMPLE_TOKEN, sa)))
    except (KeyError, TypeError):
        bad = next(r for r in sa if not isinstance(r, dict) or not isinstance(r.get("sample_token"), str))
        raise _missing_field("sample_annotation", bad, "sample_token") from None
    picked = [i for i, s in enumerate(sidx) if s is not None]
    unknown = object()
    for i in picked:
        rec = sa[i]
        itok = rec.get("instance_token")
        cls = inst_class.get(itok, unknown) if isinstance(itok, str) else unknown
        if cls is unknown:
            if itok is None:
                raise _missing_field("sample_annotation", rec, "instance_token")
            tables.follow("sample_annotation", rec, "instance_token", "instance")  # raises
        if cls is None:
            continue
        if cls == RACK:
            rack_recs.append(rec)
            rack_sidx.append(sidx[i])
        else:
            det_recs.append(rec)
            det_sidx.append(sidx[i])
            det_names.append(cls)

    trans = _float_array(det_recs, "translation", 3)
    size = _float_array(det_recs, "size", 3)
    rot = _float_array(det_recs, "rotation", 4)
    vel = _velocities(tables, det_recs, trans)
    n_lidar = _int_array(det_recs, "num_lidar_pts")
    n_radar = _int_array(det_recs, "num_radar_pts")
    attrs = _attribute_names(tables, det_recs, attr_names)
    ann_tokens = [r["token"] for r in det_recs]
    inst_tokens = [r["instance_token"] for r in det_recs]
    vis = [r.get("visibility_token", "") or "" for r in det_recs]
    r_trans = _float_array(rack_recs, "translation", 3)
    r_size = _float_array(rack_recs, "size", 3)
    r_rot = _float_array(rack_recs, "rotation", 4)

    # Group by sample, keeping table order within a sample (stable sort).
    d_sidx = np.asarray(det_sidx, dtype=np.int64)
    d = np.argsort(d_sidx, kind="stable")
    k_sidx = np.asarray(rack_sidx, dtype=np.int64)
    k = np.argsort(k_sidx, kind="stable")
    dl = d.tolist()
    return FlatAnnotations(
        sample_tokens=order_tokens, sample=d_sidx[d], tokens=[ann_tokens[i] for i in dl],
        instance_tokens=[inst_tokens[i] for i in dl], detection_names=[det_names[i] for i in dl],
        translation=trans[d], size_wlh=size[d], rotation=rot[d], velocity=vel[d],
        attribute_names=[attrs[i] for i in dl], num_lidar_pts=n_lidar[d], num_radar_pts=n_radar[d],
        visibility_tokens=[vis[i] for i in dl], rack_sample=k_sidx[k], rack_translation=r_trans[k],
        rack_size_wlh=r_size[k], rack_rotation=r_rot[k],
    )


def load_annotations(tables: NuScenesTables, sample_tokens: Sequence[str]) -> dict[str, SampleAnnotations]:
    """GT annotations (10 detection classes) and bicycle racks of each requested sample.

    Returns a dict keyed by sample token in the order of `sample_tokens`. Dangling references and
    malformed fields raise a one-line `UserError` naming the table, token and field.
    """
    f = load_annotations_flat(tables, sample_tokens)
    n_samples = len(f.sample_tokens)
    d_bounds = np.searchsorted(f.sample, np.arange(n_samples + 1))
    k_bounds = np.searchsorted(f.rack_sample, np.arange(n_samples + 1))

    out: dict[str, SampleAnnotations] = {}
    for s, tok in enumerate(f.sample_tokens):
        a, b = int(d_bounds[s]), int(d_bounds[s + 1])
        ka, kb = int(k_bounds[s]), int(k_bounds[s + 1])
        out[tok] = SampleAnnotations(
            tokens=f.tokens[a:b],
            instance_tokens=f.instance_tokens[a:b],
            detection_names=f.detection_names[a:b],
            translation=f.translation[a:b].copy(),
            size_wlh=f.size_wlh[a:b].copy(),
            rotation=f.rotation[a:b].copy(),
            velocity=f.velocity[a:b].copy(),
            attribute_names=f.attribute_names[a:b],
            num_lidar_pts=f.num_lidar_pts[a:b].copy(),
            num_radar_pts=f.num_radar_pts[a:b].copy(),
            visibility_tokens=f.visibility_tokens[a:b],
            rack_translation=f.rack_translation[ka:kb].copy(),
            rack_size_wlh=f.rack_size_wlh[ka:kb].copy(),
            rack_rotation=f.rack_rotation[ka:kb].copy(),
        )
    return out
