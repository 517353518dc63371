"""The authors' state dicts <-> ours: unnesting, EMA buffers, renaming with shapes, the bias fold, the fixed tensors.

Pure functions on tensors (no files: `polarbevdet.official_conversion` reads and writes them). The names come from
`model.official_keys` (`official_key`, `official_state_dict_spec`); see docs/model.md "Parameter keys".

- `unnest(obj, source)`: the state dict inside a loaded file: mmcv's `{meta, state_dict[, optimizer]}`, a
  `{"model": ...}` dict or a bare state dict; a `module.` prefix on every key (DataParallel / DDP) is removed.
- `select_weights(state, expected, ema_buffers=)`: mmdet's EMA hook keeps an `ema_<key with . as _>` buffer per
  parameter. The authors' released files hold the EMA weights under the regular keys (their
  `tools/swap_ema_and_non_ema.py`; their issue #8), so regular keys win and `ema_*` buffers are ignored (noted);
  `ema_buffers=True` takes the buffers instead (a training checkpoint before the swap); a file of `ema_*` buffers
  only (EMA-only) is read through them (noted).
- `from_official(theirs, template, cfg)`: every key of ours taken from its counterpart, shapes checked (a mismatch
  is one line naming the first differing keys and shapes); then
  * **the fold**: their temporal 1×1 convs (`history_keyframe_{time,cat}_conv.0`) have a bias b that ours lack;
    a BatchNorm follows, so BN(Wx + b) = γ(Wx − (μ − b))/σ + β: b is folded into our running mean (μ − b), which
    gives the same output in eval mode (in training mode the batch mean removes b anyway);
  * **the fixed tensors**: their `log_inv_gaussians` (D × D) and `bin_centers` (D) are compared with ours, computed
    from the config (`model.stereo.suppression_table`, `stereo_bin_centres`): a mismatch is an error naming the
    config field that would fix it.
- `to_official(ours, cfg)`: the reverse (their keys, bias 0 + our running mean, the fixed tensors computed), so that
  ours -> theirs -> ours is the identity and their code can load our weights.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import torch

from polarbevdet.errors import UserError
from polarbevdet.model.official_keys import official_key, official_state_dict_spec

_DN = "img_view_transformer.depth_net"
FIXED_TENSORS = (f"{_DN}.log_inv_gaussians", f"{_DN}.bin_centers")
# their conv bias -> (our BatchNorm after it): the bias is folded into the BN's running mean
FOLDS: dict[str, str] = {
    "history_keyframe_time_conv.0.bias": "temporal.frame_conv.1",
    "history_keyframe_cat_conv.0.bias": "temporal.fuse_conv.1",
}
EMA_PREFIX = "ema_"
SHOWN = 3  # keys named per kind of mismatch


@dataclass
class Conversion:
    """The result of `from_official`: our state dict and what was done to get it."""

    state: dict[str, torch.Tensor]
    renamed: int  # keys taken from a counterpart
    folded: list[str] = field(default_factory=list)  # their biases folded into our running means
    checked: list[str] = field(default_factory=list)  # their fixed tensors found equal to ours
    notes: list[str] = field(default_factory=list)


def _shape(t: Any) -> str:
    return "[" + ", ".join(str(int(d)) for d in getattr(t, "shape", ())) + "]"


def _first(keys: list[str], describe=lambda k: k) -> str:
    return ", ".join(describe(k) for k in keys[:SHOWN]) + (", ..." if len(keys) > SHOWN else "")


# ------------------------------------------------------------------------------------------ reading
def unnest(obj: Any, *, source: str) -> dict[str, torch.Tensor]:
    """The {key: tensor} state dict of a loaded checkpoint object (module docstring)."""
    if isinstance(obj, Mapping) and obj.get("format") == "polarbevdet-checkpoint":
        raise UserError(f"{source}: is a polarbev checkpoint already (convert-official --to-official writes the "
                        "authors' layout from it)")
    state, nested = obj, False
    for key in ("state_dict", "model"):
        if isinstance(state, Mapping) and isinstance(state.get(key), Mapping):
            state, nested = state[key], True
            break
    if not isinstance(state, Mapping) or not state or (
            not nested and not any(isinstance(v, torch.Tensor) for v in state.values())):
        raise UserError(f"{source}: holds no state dict (expected mmcv's {{meta, state_dict}} or a dict of tensors)")
    bad = [str(k) for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise UserError(f"{source}: its state dict has {len(bad)} entr(ies) that are not tensors ({_first(bad)})")
    out = dict(state)
    for prefix in ("module.",):  # DataParallel / DistributedDataParallel
        if all(k.startswith(prefix) for k in out):
            out = {k[len(prefix):]: v for k, v in out.items()}
    return out


def ema_name(key: str) -> str:
    """mmdet's EMA buffer of a parameter: `ema_` + the key with dots as underscores."""
    return EMA_PREFIX + key.replace(".", "_")


def select_weights(state: Mapping[str, torch.Tensor], expected: Iterable[str], *, ema_buffers: bool = False
                   ) -> tuple[dict[str, torch.Tensor], list[str]]:
    """(the weights under their regular keys, notes): regular keys or the `ema_*` buffers (module docstring)."""
    ema = {k for k in state if k.startswith(EMA_PREFIX)}
    regular = {k: v for k, v in state.items() if k not in ema}
    if not ema:
        if ema_buffers:
            raise UserError("--ema-buffers: the file has no ema_* buffers (its weights are taken as they are)")
        return regular, []
    if regular and not ema_buffers:
        return regular, [f"{len(ema)} ema_* buffer(s) ignored: the regular keys are used (the authors' released "
                         "files hold the EMA weights there; a training checkpoint of theirs: --ema-buffers)"]
    by_name = {ema_name(k): k for k in expected}
    out, used = dict(regular), 0
    for name in sorted(ema):
        if name in by_name:
            out[by_name[name]] = state[name]
            used += 1
    what = "EMA-only file" if not regular else "--ema-buffers"
    return out, [f"{what}: {used} weight(s) taken from ema_* buffers, {len(out) - used} from regular keys"]


# ---------------------------------------------------------------------------------------- conversion
def fold_bias(running_mean: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """The running mean that makes BN(Wx) equal BN(Wx + bias) in eval mode: μ − b."""
    return running_mean - bias.to(running_mean.dtype)


def fixed_tensors(cfg) -> dict[str, torch.Tensor]:
    """Their two fixed tensors as our config computes them (float32): log_inv_gaussians (D, D), bin_centers (D,)."""
    from polarbevdet.model.stereo import stereo_bin_centres, suppression_table

    d = cfg.depth.num_bins
    centres = stereo_bin_centres(cfg.depth.bins(), cfg.depth.target_rounding)
    return {FIXED_TENSORS[0]: suppression_table(d, cfg.stereo.sigma),
            FIXED_TENSORS[1]: torch.tensor(centres, dtype=torch.float32)}


def _check_fixed(theirs: Mapping[str, torch.Tensor], cfg, source: str) -> list[str]:
    ours = fixed_tensors(cfg)
    fix = {FIXED_TENSORS[0]: "stereo.sigma / the depth bins", FIXED_TENSORS[1]: "depth.target_rounding=floor and "
           "the depth bins (start, stop, step)"}
    checked = []
    for key, mine in ours.items():
        got = theirs[key].to(torch.float32)
        if tuple(got.shape) != tuple(mine.shape):
            raise UserError(f"{source}: {key} is {_shape(got)}, ours (from the config) {_shape(mine)}: set {fix[key]}")
        diff = float((got - mine).abs().max()) if got.numel() else 0.0
        if not torch.allclose(got, mine, rtol=1e-4, atol=1e-4):
            raise UserError(f"{source}: {key} differs from ours (computed from the config) by up to {diff:.3g}: set "
                            f"{fix[key]} to the authors' values")
        checked.append(key)
    return checked


def from_official(theirs: Mapping[str, torch.Tensor], template: Mapping[str, torch.Tensor], cfg, *,
                  source: str, preset: str) -> Conversion:
    """Their state dict -> ours (the keys and dtypes of `template`, our model's state dict); module docstring."""
    num_convs = cfg.head.num_convs
    names = {k: official_key(k, num_convs=num_convs) for k in template}
    stereo = any(k.startswith("stereo.") for k in template)
    optional = set(FIXED_TENSORS) if stereo else set()  # checked below when present
    folds = {b: bn for b, bn in FOLDS.items() if f"{bn}.running_mean" in template}
    missing = [k for k, t in names.items() if t is None or t not in theirs]
    consumed = {t for t in names.values() if t is not None} | set(folds) | optional
    unexpected = sorted(k for k in theirs if k not in consumed)
    shapes = [k for k, t in names.items() if k not in missing and tuple(theirs[t].shape) != tuple(template[k].shape)]
    shapes += [b for b in folds if b in theirs and tuple(theirs[b].shape) != tuple(template[folds[b] + ".running_mean"].shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} of our key(s) without theirs ("
                         + _first(missing, lambda k: f"{names[k] or k} for {k} {_shape(template[k])}") + ")")
        if unexpected:
            parts.append(f"{len(unexpected)} of theirs unused (" + _first(unexpected, lambda k: f"{k} {_shape(theirs[k])}")
                         + ")")
        if shapes:
            def describe(k: str) -> str:
                if k in folds:
                    return f"{k}: theirs {_shape(theirs[k])}, ours {_shape(template[folds[k] + '.running_mean'])}"
                return f"{names[k]}: theirs {_shape(theirs[names[k]])}, ours {_shape(template[k])}"
            parts.append(f"{len(shapes)} of another shape ({_first(shapes, describe)})")
        raise UserError(f"{source}: does not fit preset {preset}: " + "; ".join(parts))
    state = {k: theirs[t].detach().to(template[k].dtype).clone() for k, t in names.items()}
    conv = Conversion(state=state, renamed=len(state))
    for bias_key, bn in folds.items():
        if bias_key in theirs:
            state[f"{bn}.running_mean"] = fold_bias(state[f"{bn}.running_mean"], theirs[bias_key])
            conv.folded.append(bias_key)
    if stereo:
        present = [k for k in FIXED_TENSORS if k in theirs]
        if present:
            conv.checked = _check_fixed(theirs, cfg, source)
        else:
            conv.notes.append("the file has no log_inv_gaussians / bin_centers: nothing to check them against")
    return conv


def to_official(ours: Mapping[str, torch.Tensor], cfg) -> dict[str, torch.Tensor]:
    """Our state dict -> theirs (their keys and layout, `official_state_dict_spec(cfg)` order where known)."""
    num_convs = cfg.head.num_convs
    out: dict[str, torch.Tensor] = {}
    for k, v in ours.items():
        t = official_key(k, num_convs=num_convs)
        if t is None:
            raise UserError(f"our key {k} has no counterpart in the authors' layout")
        out[t] = v.detach().clone()
    for bias_key, bn in FOLDS.items():
        if f"{bn}.running_mean" in ours:  # bias 0: their BN then sees exactly our pre-BN values
            out[bias_key] = torch.zeros_like(ours[f"{bn}.running_mean"])
    if any(k.startswith("stereo.") for k in ours):
        out.update(fixed_tensors(cfg))
    try:  # the authors' key order (their module definitions), where the backbone is one of theirs
        order = {k: i for i, k in enumerate(official_state_dict_spec(cfg, stereo=cfg.stereo.enabled))}
    except KeyError:  # e.g. arch "tiny": our order
        order = {k: i for i, k in enumerate(out)}
    return dict(sorted(out.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0])))


__all__ = ["Conversion", "EMA_PREFIX", "FIXED_TENSORS", "FOLDS", "ema_name", "fixed_tensors", "fold_bias",
           "from_official", "select_weights", "to_official", "unnest"]
