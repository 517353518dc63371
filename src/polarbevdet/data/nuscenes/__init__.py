"""The nuScenes tables, read and checked (the reference path): tables → key frames → `SampleRecord`s.

- `tables` (the 13 JSON tables, strictly parsed, indexed by token), `table_schema` (every field's type and rule),
  `dataroot` (where a dataroot and its version are), `splits` (the official and custom scene splits);
- `selection` (the key frames of each sample: its LIDAR_TOP and the rig's cameras, as the devkit picks them),
  `annotations` (GT boxes: category mapping, attributes, the devkit's velocity rule), `attributes` (the one
  attribute-from-motion rule), `samples` (one `SampleRecord` per key frame, GT in the key frame's ego frame).
The fast path of `prepare-data` (`data.nuscenes.fast`) reads the same tables at the text level and must give
exactly what this path gives (`prepare-data --reference` runs this one; tests compare their info files byte for
byte).
"""
