"""Detection heads: the polar / Cartesian CenterPoint-style BEV head and the 2D auxiliary image head.

Modules (docs/heads.md):
- `box_coder`  polar and Cartesian box parameterisations (`PolarBoxCoder`, `CartesianBoxCoder`), exact inverses
- `heatmap`    Gaussian heatmap targets (radius from the footprint in cells, periodic in azimuth)
- `losses`     Gaussian focal, quality focal, GIoU and box utilities
- `center_head` `CenterHead`: forward / loss / decode
- `decode`     top-k decoding to BEV boxes (`Detections`)
- `nms`        exact rotated-rectangle BEV IoU and (scale-)NMS in plain PyTorch
- `targets2d`, `matching`, `aux2d`  the training-only 2D auxiliary head (box projection: `geometry.projection`)
Import the modules themselves (`from polarbevdet.model.heads.center_head import CenterHead`).
"""
