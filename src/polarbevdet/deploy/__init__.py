"""Deployment: the detector as one ONNX graph, ONNX Runtime inference, and a numpy decoder (docs/deploy.md).

    export.py         checkpoint -> DIR/model.onnx + DIR/export.json (`polarbev export`), verified in ONNX Runtime
    export_errors.py  the module that does not export, named in one line
    graph.py          `ExportGraph`: the detector as a function of explicit tensors (images, geometry, memory)
    graph_ops.py      trace-friendly float64 geometry: 3x3 / affine inverses, atan2, BEV cell indices
    pooling.py        the splat as ScatterElements(reduction="add") + MatMul; fixed-geometry cells as constants
    graph_temporal.py the temporal fusion and the temporal stereo with explicit memory tensors
    spec.py           export.json: what the graph takes and returns, the grid, classes, decoding constants
    decode_numpy.py   top-k + box decoding (polar / Cartesian), numpy only
    nms_numpy.py      rotated BEV IoU and the authors' scale-NMS, numpy only
    onnx_runtime.py   `OnnxDetector`: an ONNX Runtime session, its spec, and the memory protocol
    frames.py         a model `Batch` as the graph's numpy inputs; padding to the graph's batch
    predict_onnx.py   `eval --onnx`: infos -> ONNX Runtime -> numpy decoding -> results_nusc.json -> metric

`decode_numpy`, `nms_numpy` and `onnx_runtime` import neither torch nor the model: a runtime needs onnxruntime
and numpy only. Everything that needs onnx / onnxruntime imports them through `extra.require`, which names the
`deploy` extra in one line when they are missing.
"""
