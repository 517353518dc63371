"""Shared pieces of the tests of the authors' conventions: a small official model, real frames, their-layout files.

- `SMALL_OFFICIAL`: overrides that shrink `paper-r50-polar-official` (temporal + stereo, every official switch) to a
  model of 1.4 M parameters with the authors' naming (the tiny ResNet with the conv7 stem has mmdet-ResNet names);
- `real_frames(cfg, root)`: the real-a key frame as a two-frame sequence, the second 0.47 s later with the ego 2 m on
  and turned by 3° (real images and calibration, a synthetic motion: the fixtures hold one key frame each);
- `their_state(cfg)`: random tensors of the authors' key list and shapes (`official_state_dict_spec`), their fixed
  tensors as their code computes them (`their_fixed_tensors`, written from `DepthNetSOLOFusion`).
"""

from __future__ import annotations

import dataclasses

import torch

SMALL_OFFICIAL = (
    "image_encoder.pretrained=none", "image_encoder.arch=tiny", "image_encoder.with_checkpoint=false",
    "image_neck.channels_per_level=16", "depth.mid_channels=32", "depth.context_channels=16", "depth.num_res_blocks=1",
    "depth.step=2.0", "temporal.history_frames=2", "temporal.frame_channels=16", "temporal.fused_channels=32",
    "stereo.neck_channels_per_level=8", "stereo.neck_mid_channels=16", "stereo.channels=16", "stereo.groups=4",
    "bev_encoder.neck_mid_channels=32", "bev_encoder.out_channels=32", "head.share_channels=16",
    "head.head_channels=16", "aux2d.mid_channels=32", "sae.mid_channels=16", "data.image_size=64,192",
    "grid.n_azimuth=64", "grid.n_radius=16",
)


def small_official_cfg(*extra: str, base: str = "paper-r50-polar-official"):
    from polarbevdet.model.config import apply_overrides
    from polarbevdet.model.presets import get_preset

    return apply_overrides(get_preset(base), [*SMALL_OFFICIAL, *extra])


def their_fixed_tensors(num_bins: int, sigma: float, start: float, stop: float, step: float, eps: float = 1e-5):
    """`log_inv_gaussians` and `bin_centers` as the authors' DepthNetSOLOFusion builds them (scipy's
    gaussian_filter1d of the one-hot rows, mode constant, over its maximum; log(1 − g + eps); −1000 on the diagonal;
    arange(start, stop, step) + step/2), float32."""
    import numpy as np
    from scipy.ndimage import gaussian_filter1d

    g = gaussian_filter1d(np.eye(num_bins, dtype=np.float32), sigma, mode="constant", cval=0)
    g = torch.from_numpy(g / g.max())
    table = torch.log(1 - g + eps)
    table[torch.arange(num_bins), torch.arange(num_bins)] = -1000
    centres = torch.arange(start, stop, step, dtype=torch.float32) + step / 2
    return table, centres


def their_state(cfg, *, seed: int = 0) -> dict[str, torch.Tensor]:
    """A state dict in the authors' layout for `cfg` (random values, BN variances positive, counters integers)."""
    from polarbevdet.model.official_keys import official_state_dict_spec

    gen = torch.Generator().manual_seed(seed)
    out = {}
    for key, shape in official_state_dict_spec(cfg).items():
        if key.endswith("num_batches_tracked"):
            out[key] = torch.tensor(1000)
        elif key.endswith("running_var"):
            out[key] = torch.rand(shape, generator=gen) + 0.5
        else:
            out[key] = torch.randn(shape, generator=gen) * 0.2
    dn = "img_view_transformer.depth_net"
    if f"{dn}.log_inv_gaussians" in out:
        d = cfg.depth
        out[f"{dn}.log_inv_gaussians"], out[f"{dn}.bin_centers"] = their_fixed_tensors(
            d.num_bins, cfg.stereo.sigma, d.start, d.stop, d.step)
    return out


def real_frames(cfg, root, *, turn_rad: float = 0.0524, forward_m: float = 2.0, dt_us: int = 470_000) -> list:
    """The real-a key frame as frame 0 (a sequence start) and frame 1 (the same images, the ego moved): batches of 1."""
    from polarbevdet.data.loading.dataset import DetectionDataset, SampleKey, collate
    from polarbevdet.data.nuscenes.samples import load_samples

    ds = DetectionDataset(load_samples(root, "v1.0-mini"), dataroot=root, cfg=cfg, train=False, with_depth=False)
    first = collate([ds[SampleKey(index=0, epoch=0, sequence_start=True)]])
    motion = torch.eye(4, dtype=torch.float64)
    c, s = torch.cos(torch.tensor(turn_rad, dtype=torch.float64)), torch.sin(torch.tensor(turn_rad, dtype=torch.float64))
    motion[0, 0], motion[0, 1], motion[1, 0], motion[1, 1], motion[0, 3] = c, -s, s, c, forward_m
    second = dataclasses.replace(first, global_T_bev=first.global_T_bev @ motion, timestamps=first.timestamps + dt_us,
                                 sequence_start=torch.zeros(1, dtype=torch.bool))
    return [first, second]


@torch.no_grad()
def run_frames(model, frames) -> list:
    """The model's outputs over `frames`, the memory carried (temporal models)."""
    outs, memory = [], None
    for batch in frames:
        out = model(batch, memory=memory) if model.is_temporal else model(batch)
        memory = out.memory
        outs.append(out)
    return outs
