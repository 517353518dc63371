"""The nuScenes detection metric, identical to nuscenes-devkit 1.2.0 and vectorised (docs/metric.md).

Modules: `config` (DetectionConfig, detection_cvpr_2019), `split` (which samples), `results` (load and
validate a results file), `gt` (GT, racks and ego poses from the tables), `boxes` (flat box arrays, yaw),
`filters` (range / points / bike racks), `fov` (`--eval-fov`: a polar field of view of the key ego frame),
`accumulate` (matching and curves), `metrics` (AP, TP errors, NDS, metrics_summary.json), `distance` (AP by ego
distance), `evaluate` (the pipeline), `report` (files and printout). Importing this package imports nothing;
none of its modules imports torch.
"""
