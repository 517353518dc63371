"""Loading for training and inference: info records → augmented, batched tensors.

`sensor_io` (camera JPEGs, LiDAR sweeps), `augment` (image augmentation and BDA as matrices), `depth_target`
(LiDAR depth per feature cell), `decoded_cache` (warped images and depth maps kept when their augmentation
repeats), `dataset` (`DetectionDataset`: a sample's BEV frame, images, geometry, GT, depth), `batch` (`Batch`,
`CameraGeometry`), `samplers` and `sequence_sampler` (the order of training and inference batches).
"""
