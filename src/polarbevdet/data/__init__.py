"""The data layer: from a nuScenes dataroot to the tensors a model trains on, in four jobs (docs/architecture.md).

    nuScenes tables ──data.nuscenes (reference)──┐
                    ──data.nuscenes.fast────────┴─► SampleRecord columns ─data.infofiles─► infos_<split>.npz
    infos_<split>.npz ─data.infofiles.infos (lazy InfoSet)─► data.loading (dataset, batches, samplers) ─► Batch

- `data.nuscenes`: the tables read and checked, key frames selected, GT in the ego frame (the reference path);
- `data.nuscenes.fast`: the same from the table text, chunked and in two processes (prepare-data's default);
- `data.infofiles`: the info-file format, its records and `prepare-data`;
- `data.loading`: sensor files, augmentation, the dataset, batches and samplers.
`data.classes` is the vocabulary all of them share (detection classes, camera channels).
"""
