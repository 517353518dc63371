"""The info files: one versioned, pickle-free, memory-mapped `.npz` per split (docs/info_format.md).

`records` (`SampleRecord`, `CameraRecord`, `GTBoxes`: what a sample is), `info_columns` (the columnar form of a
split), `infos` (write / read an info file; `InfoSet` builds records lazily), `prepare` (`prepare-data`: tables →
info files, by the fast path or, with `reference=True`, the reference one).
"""
