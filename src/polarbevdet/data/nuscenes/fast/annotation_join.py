"""Join the decoded `sample_annotation` columns to the small tables, by the numeric keys of their hex tokens.

Part of the fast path of `prepare-data` (`annotation_parse` decodes a chunk of the table into columns; here each
chunk is joined where it was decoded, so two processes share the joins; `annotation_columns` links prev/next and
builds the result). `AnnotationJoin.from_tables` reads tables `sample`, `instance`, `category` and `attribute`
(the general path's rules: `annotations.instance_classes`); `apply` gives a chunk its sample rows, detection labels
and attribute codes. Anything unusual (a token that is not 32 lowercase hex digits, a dangling reference, an
attribute outside the detection attributes, a timestamp that is not an int) gives None, and the caller takes the
general path, which names the problem.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from polarbevdet.data.nuscenes.fast.table_text import NIBBLE, hex_keys
from polarbevdet.data.nuscenes.annotations import RACK, instance_classes
from polarbevdet.data.classes import ATTRIBUTE_SET, DETECTION_CLASSES
from polarbevdet.data.infofiles.info_columns import bytes_array
from polarbevdet.data.nuscenes.tables import NuScenesTables
from polarbevdet.errors import UserError

RACK_LABEL = -2  # label of a bicycle rack
DROPPED_LABEL = -1  # label of an annotation of a category outside the detection classes


class KeyIndex:
    """Positions of tokens among unique ones, by binary search on their numeric keys (`hex_keys`: (N, 2) uint64)
    sorted by upper half (numpy's vectorised sort: tens of ms for a million). `unique`: no two upper halves are
    equal (then no key repeats; equal upper halves of distinct tokens never occur in real data: callers take the
    general path, which decides)."""

    def __init__(self, keys: np.ndarray) -> None:
        keys = np.asarray(keys, dtype=np.uint64).reshape(-1, 2)
        self.order = np.argsort(keys[:, 0])
        self.hi, self.lo = keys[self.order, 0], keys[self.order, 1]
        self.unique = bool((self.hi[1:] != self.hi[:-1]).all())

    def find(self, q: np.ndarray) -> np.ndarray:
        """Position of each query key (N, 2), -1 where it is absent."""
        q = np.asarray(q, dtype=np.uint64).reshape(-1, 2)
        if not self.hi.size:
            return np.full(len(q), -1, dtype=np.int64)
        qo = np.argsort(q[:, 0])  # sorted queries: a much faster search
        j = np.empty(len(q), dtype=np.int64)
        j[qo] = np.minimum(np.searchsorted(self.hi, q[qo, 0]), self.hi.size - 1)
        hit = (self.hi[j] == q[:, 0]) & (self.lo[j] == q[:, 1])
        return np.where(hit, self.order[j], -1)

    def find_runs(self, q: np.ndarray) -> np.ndarray:
        """`find` for queries that come in runs of equal keys (annotations grouped by sample)."""
        if not len(q):
            return np.zeros(0, dtype=np.int64)
        starts = np.flatnonzero(np.concatenate([[True], (q[1:] != q[:-1]).any(axis=1)]))
        return np.repeat(self.find(q[starts]), np.diff(np.append(starts, len(q))))


def unique_upper(*keys: np.ndarray) -> bool:
    """No two of these (N, 2) `hex_keys` together share their upper half (`KeyIndex.unique`, without an index)."""
    hi = np.concatenate([np.asarray(k, dtype=np.uint64).reshape(-1, 2)[:, 0] for k in keys])
    hi.sort()
    return bool((hi[1:] != hi[:-1]).all())


def _keys_of(index: KeyIndex) -> np.ndarray:
    """The (N, 2) keys of `index` in their original order."""
    keys = np.empty((len(index.order), 2), dtype=np.uint64)
    keys[index.order, 0], keys[index.order, 1] = index.hi, index.lo
    return keys


def hex_tokens(strings: list[Any]) -> np.ndarray | None:
    """Table tokens as 'S32' if every one is a string of 32 lowercase hex digits, else None."""
    if not all(type(s) is str for s in strings):
        return None
    try:
        arr = bytes_array(strings) if strings else np.zeros(0, dtype="S32")
    except UserError:
        return None
    if arr.dtype != np.dtype("S32") and arr.size:
        return None
    return arr if (NIBBLE[arr.view(np.uint8)] < 16).all() else None  # a shorter one's padding (0) fails too


@dataclass
class AnnotationJoin:
    """The small tables as sorted numeric keys: what a decoded chunk of `sample_annotation` is joined to."""

    samples: KeyIndex
    sample_timestamp: np.ndarray  # S int64  µs, table order
    instances: KeyIndex
    instance_label: np.ndarray  # I int64  DETECTION_CLASSES index, RACK_LABEL or DROPPED_LABEL, table order
    attributes: KeyIndex
    attribute_names: list[str]  # table order; code k + 1 in `apply`'s `attribute` column (0: none)

    @classmethod
    def from_tables(cls, tables: NuScenesTables) -> "AnnotationJoin | None":
        """The join of these tables, or None when the fast path does not apply (module docstring)."""
        try:
            samples = tables.table("sample")
            sample_tokens = hex_tokens([s.get("token") for s in samples])
            stamps = [s.get("timestamp") for s in samples]
            inst_class = instance_classes(tables)
            attr_names = {a.get("token"): a.get("name") for a in tables.table("attribute")}
        except UserError:
            return None
        inst_tokens = hex_tokens(list(inst_class))
        attr_tokens = hex_tokens(list(attr_names))
        if sample_tokens is None or inst_tokens is None or attr_tokens is None or not set(map(type, stamps)) <= {int}:
            return None
        code = {c: i for i, c in enumerate(DETECTION_CLASSES)}
        code[RACK], code[None] = RACK_LABEL, DROPPED_LABEL
        sample_index = KeyIndex(hex_keys(sample_tokens))
        if not sample_index.unique:  # a repeated sample token: the general path names it
            return None
        return cls(samples=sample_index, sample_timestamp=np.asarray(stamps, dtype=np.int64).reshape(-1),
                   instances=KeyIndex(hex_keys(inst_tokens)),
                   instance_label=np.array([code[c] for c in inst_class.values()], dtype=np.int64),
                   attributes=KeyIndex(hex_keys(attr_tokens)), attribute_names=list(attr_names.values()))

    def to_columns(self) -> dict[str, Any]:
        """The join as named arrays and strings (the wire format of `utils.forked`; `from_columns` inverts it)."""
        return {"sample_keys": _keys_of(self.samples), "sample_timestamp": self.sample_timestamp,
                "instance_keys": _keys_of(self.instances), "instance_label": self.instance_label,
                "attribute_keys": _keys_of(self.attributes), "attribute_names": list(self.attribute_names)}

    @classmethod
    def from_columns(cls, c: dict[str, Any]) -> "AnnotationJoin":
        return cls(samples=KeyIndex(c["sample_keys"]), sample_timestamp=np.asarray(c["sample_timestamp"]),
                   instances=KeyIndex(c["instance_keys"]), instance_label=np.asarray(c["instance_label"]),
                   attributes=KeyIndex(c["attribute_keys"]), attribute_names=list(c["attribute_names"]))

    def apply(self, part: dict[str, Any]) -> dict[str, Any] | None:
        """A decoded chunk (`annotation_parse.decode_part`) joined: `sample_row` (int64, into table sample),
        `instance_row` (int64, into table instance), `label` (int8: `instance_label`) and `attribute` (int8: 0 none,
        k + 1 = `attribute_names[k]`) in place of its sample, instance and attribute keys, and only the rows of a
        detection class or a bicycle rack (the others leave only their `dropped_token_key`, for the uniqueness of
        tokens); None for a dangling reference or a non-detection attribute."""
        rows = self.samples.find_runs(part.pop("sample_token_key"))
        inst = self.instances.find(part.pop("instance_token_key"))
        if (rows < 0).any() or (inst < 0).any():
            return None
        has_attr, attr_key = part.pop("has_attribute"), part.pop("attribute_key")
        attr_pos = self.attributes.find(attr_key[has_attr])
        if (attr_pos < 0).any():
            return None
        if not {self.attribute_names[i] for i in np.unique(attr_pos).tolist()} <= ATTRIBUTE_SET:
            return None
        attribute = np.zeros(len(rows), dtype=np.int8)
        attribute[has_attr] = attr_pos + 1
        label = self.instance_label[inst].astype(np.int8)
        part.update(sample_row=rows, label=label, attribute=attribute, instance_row=inst)
        dropped = label == DROPPED_LABEL
        part["dropped_token_key"] = part["token_key"][dropped]
        if dropped.any():
            keep = np.flatnonzero(~dropped)
            for name, v in part.items():
                if isinstance(v, np.ndarray) and name != "dropped_token_key":
                    part[name] = v[keep]
        return part
