"""Checkpoints with spread-out outputs for the deployment tests, made in seconds without training.

A freshly initialised (or 3-step) model scores every cell about sigmoid(−2.19) ≈ 0.1006: hundreds of boxes within
1e-4 of each other and of the score threshold, whose order float rounding decides. Parity tests need outputs that
tell a wrong graph from float rounding, so `noisy_checkpoint` perturbs every weight and BatchNorm statistic with
deterministic noise (the final heatmap conv amplified: scores spread over (0, 1) with no plateau of equal scores
that float rounding would order; the DCN offset predictor too: offsets of a few pixels, so the deformable sampling
is exercised) and saves it in the format of `polarbev train`
(`engine.checkpoint.save_checkpoint`; `eval --checkpoint` and `export` read it like any other).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

_MADE: dict[tuple, Path] = {}


@torch.no_grad()
def perturb(model: nn.Module, seed: int = 0, scale: float = 0.5, gain: float | None = None) -> nn.Module:
    """Deterministic multiplicative / additive noise on every parameter and BatchNorm statistic (in place)."""
    gen = torch.Generator().manual_seed(seed)
    noise = lambda t: torch.randn(t.shape, generator=gen, dtype=torch.float32).to(t.dtype)  # noqa: E731
    for name, p in model.named_parameters():
        spread = float(p.float().std()) if p.numel() > 1 else 0.0
        p.add_(noise(p) * scale * max(spread, 0.05))
        if name.endswith("conv_offset.weight"):  # zero-initialised: give the DCN real offsets
            p.copy_(noise(p) * 0.05)
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.running_mean.copy_(noise(m.running_mean) * 0.2)
            m.running_var.copy_(torch.rand(m.running_var.shape, generator=gen) * 1.5 + 0.5)
    head = getattr(model, "head", None)
    if head is not None:  # peaked heatmaps: the kept boxes' scores far apart compared with float rounding
        final = head.branches["heatmap"][-1]
        final.weight.mul_(HEATMAP_GAIN if gain is None else gain)
        final.bias.add_(-1.0)
    return model


HEATMAP_GAIN = 12.0  # the final heatmap conv × this: logits spread over several units instead of a 1e-4 plateau


def noisy_checkpoint(*, preset: str, work: Path, sets: tuple[str, ...] = (), seed: int = 0,
                     gain: float | None = None) -> Path:
    """A checkpoint file of `preset` (with `sets` overrides, `image_encoder.pretrained=none`) and noisy weights."""
    from polarbevdet.checkpoint import save_checkpoint
    from polarbevdet.model.config import apply_overrides, config_to_json
    from polarbevdet.model.presets import get_preset
    from polarbevdet.model.detector import build_model

    key = (preset, tuple(sets), seed, str(work), gain)
    if key in _MADE and _MADE[key].is_file():
        return _MADE[key]
    cfg = apply_overrides(get_preset(preset), ["image_encoder.pretrained=none", *sets])
    torch.manual_seed(seed)
    model = perturb(build_model(cfg).eval(), seed=seed, gain=gain)
    tag = "-".join([preset, *(s.replace("=", "_").replace(",", "_") for s in sets), str(seed), str(gain)])
    path = Path(work) / f"noisy-{tag}" / "checkpoints" / "step_0000001.pt"
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, {"preset": preset, "model_config": config_to_json(cfg), "train_config": None, "step": 1,
                           "epoch": 0, "model": model.state_dict(), "ema": None})
    _MADE[key] = path
    return path
