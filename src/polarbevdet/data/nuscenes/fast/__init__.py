"""The fast path of `prepare-data`: the nuScenes tables read at the text level, chunked and in two processes.

`table_text` (strings and keys located with numpy, msgspec for the schema), `annotation_parse` (sample_annotation
decoded by chunks), `annotation_join` (each chunk joined to sample / instance / attribute), `annotation_columns`
(the GT columns, prev/next links, velocities), `key_frames` (sample_data and ego_pose: the key frames). Anything
unusual falls back to the reference path (`data.nuscenes`), which decides; the info files are byte-identical
either way (docs/info_format.md).
"""
