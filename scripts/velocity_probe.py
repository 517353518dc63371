"""Velocity probe: can the BEV half of a temporal model learn velocity from history when its input is perfect?

    python scripts/velocity_probe.py --work /tmp/learn [--preset tiny-temporal-polar] [--steps 2500]
        [--no-history] [--velocity-weight 1.0] [--radius-channel] [--set section.field=value ...] [--seed 0]
        [--out FILE.json]

The image half (encoder, depth, view transformer) is replaced by a *clean* BEV map: channel k (k < 10) is the
head's own Gaussian heatmap target of class k in the current BEV frame (the rest zero), i.e. every object sits
exactly at its box centre and nothing else is there. This map goes through the preset's BEV half exactly as in
the detector (`BEVDetector.bev_stages`: pre-processing, SAE, temporal fusion with the explicit memory and
ego-motion alignment, BEV encoder) into the CenterHead and its loss, trained with AdamW (lr 2e-3, wd 1e-2,
batch 4) on the learn_synthetic training world (--work/train_world, seed 11), its samples streamed as `polarbev
train` streams them (`SequenceBatchSampler` with the tiny-cpu recipe's sequence split and interleaved stream
groups, one memory per group, reset at each sequence start) in the detector's BEV frame with its GT filters
(`data.dataset.bev_frame`), and scored on the held-out world (seed 22), every scene in time order.

What it isolates: the data layer, poses, alignment and memory are the real ones; only perception is perfect.
If the fusion + encoder + head can read velocity from the displacement of an object between aligned frames, the
held-out velocity L1 with history (`loss_vel`) falls well below that of a zero prediction (`zero_vel`, same
weights) while the `--no-history` twin (history refilled from the current frame: no motion cue) stays at it.
`--radius-channel` writes the cell-centre radius / r_max into the last input channel (a polar conv does not
know r, and v_θ = r·dθ/dt needs it). docs/results.md §3.3 gives the measured table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from polarbevdet.data.loading.augment import sample_bda
from polarbevdet.data.loading.dataset import SampleKey, bev_frame
from polarbevdet.data.infofiles.records import SampleRecord
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sequence_sampler import SequenceBatchSampler, training_batches
from polarbevdet.engine.config import get_recipe
from polarbevdet.errors import UserError
from polarbevdet.model.config import apply_overrides
from polarbevdet.model.presets import get_preset
from polarbevdet.model.detector import build_model
from polarbevdet.utils.atomic import write_json_atomic

VERSION = "v1.0-synth"
BATCH = 4
# boxes (M, 9) BEV, labels (M,), global_T_bev (4, 4), µs, start of a sequence
Frame = tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, bool]


def load_world(root: Path) -> list[SampleRecord]:
    return load_samples(root, VERSION, check_files=False)


def frames(recs: list[SampleRecord], keys: list[SampleKey], cfg, seed: int) -> list[Frame]:
    """The training view of each key's sample (`data.dataset.bev_frame`: the detector's BEV frame and GT filters;
    a BEV augmentation drawn as `DetectionDataset` draws it when the preset has one)."""
    out = []
    for k in keys:
        rng = np.random.default_rng((seed, k.epoch, k.index))
        f = bev_frame(recs[k.index], cfg, sample_bda(rng, cfg=cfg.augment, train=True))
        out.append((torch.from_numpy(f.boxes.astype(np.float32)), torch.from_numpy(f.labels),
                    torch.from_numpy(f.global_T_bev), int(recs[k.index].timestamp), bool(k.sequence_start)))
    return out


class Probe:
    def __init__(self, preset: str, *, overrides: list[str], history: bool, radius_channel: bool) -> None:
        cfg = apply_overrides(get_preset(preset), overrides)
        cfg.aux2d.enabled = False  # an image-feature branch: nothing to train here
        self.cfg = cfg
        self.model = build_model(cfg)
        self.head = self.model.head
        self.history = history
        self.radius_channel = radius_channel
        self.channels = cfg.depth.context_channels  # the view transformer's output width

    def clean_map(self, boxes: list[torch.Tensor], labels: list[torch.Tensor]) -> torch.Tensor:
        heat = self.head.build_targets(boxes, labels).heatmap  # B, K, rows, cols
        b, k, rows, cols = heat.shape
        x = torch.cat([heat, heat.new_zeros(b, self.channels - k, rows, cols)], dim=1)  # B, C, rows, cols
        if self.radius_channel:
            x[:, -1] = ((torch.arange(rows, dtype=x.dtype) + 0.5) / rows).view(1, rows, 1)
        return x

    def losses(self, items: list[Frame], memory, *, zero_reference: bool = False):
        """(the head's loss terms, the next memory); `zero_reference` adds `zero_vel`: the head's own loss_vel of
        an all-zero prediction (same targets, weights and normaliser)."""
        boxes = [f[0] for f in items]
        labels = [f[1] for f in items]
        g = torch.stack([f[2] for f in items])  # B, 4, 4
        stamps = torch.tensor([f[3] for f in items])  # B
        starts = torch.tensor([f[4] for f in items])  # B
        bev, memory = self.model.bev_stages(self.clean_map(boxes, labels), global_T_bev=g, timestamps=stamps,
                                            sequence_start=starts, memory=memory, use_history=self.history)
        preds = self.head(bev)
        losses = self.head.loss(preds, boxes, labels)
        if zero_reference:
            zeros = {k: torch.zeros_like(v) for k, v in preds.items()}
            losses["zero_vel"] = self.head.loss(zeros, boxes, labels)["loss_vel"]
        return losses, memory.detached()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="learn_synthetic's --work (train_world, heldout_world)")
    ap.add_argument("--preset", default="tiny-temporal-polar")
    ap.add_argument("--steps", type=int, default=2500)
    ap.add_argument("--no-history", action="store_true")
    ap.add_argument("--velocity-weight", type=float, default=1.0, help="multiplies loss_vel in the objective")
    ap.add_argument("--radius-channel", action="store_true")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="model config override, e.g. temporal.history_frames=8 (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    for world in ("train_world", "heldout_world"):
        if not (args.work / world / VERSION).is_dir():
            ap.error(f"--work {args.work}: no {world}/{VERSION}/ (run scripts/learn_synthetic.py --work with it first)")
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    try:
        probe = Probe(args.preset, overrides=args.overrides, history=not args.no_history,
                      radius_channel=args.radius_channel)
    except UserError as exc:  # an unknown preset or a bad --set: one line, exit 2
        ap.error(str(exc))
    train, held = load_world(args.work / "train_world"), load_world(args.work / "heldout_world")
    params = [p for n, p in probe.model.named_parameters()
              if n.startswith(("bev_preprocess", "sae", "temporal", "bev_encoder", "head"))]
    opt = torch.optim.AdamW(params, lr=2e-3, weight_decay=1e-2)
    # as `polarbev train` streams a temporal model's samples: the tiny-cpu recipe's sequence split and interleaved
    # stream groups (one memory per group), batch 4
    recipe = get_recipe("tiny-cpu")
    groups = recipe.stream_groups
    sampler = training_batches(train, batch_size=BATCH, groups=groups, seed=args.seed, epochs=None,
                               seq_split_num=recipe.seq_split_num)
    memories, t0 = [None] * groups, time.perf_counter()
    probe.model.train()
    for step, keys in enumerate(sampler, start=1):
        g = (step - 1) % groups
        losses, memories[g] = probe.losses(frames(train, keys, probe.cfg, args.seed), memories[g])
        objective = sum(v * (args.velocity_weight if k == "loss_vel" else 1.0) for k, v in losses.items())
        opt.zero_grad(set_to_none=True)
        objective.backward()
        opt.step()
        if step % 250 == 0:
            print(f"step {step}: loss_vel {losses['loss_vel'].detach().item():.3f}  loss_heatmap "
                  f"{losses['loss_heatmap'].detach().item():.3f}  ({time.perf_counter() - t0:.0f} s)", flush=True)
        if step >= args.steps:
            break
    probe.model.eval()
    sums: dict[str, float] = {}
    n, memory = 0, None
    with torch.no_grad():  # every held-out scene in time order, one slot (the authors' test setting)
        for keys in SequenceBatchSampler(held, batch_size=1, train=False):
            items = frames(held, keys, probe.cfg, args.seed)
            losses, memory = probe.losses(items, memory, zero_reference=True)
            for k, v in losses.items():
                sums[k] = sums.get(k, 0.0) + float(v)
            n += 1
    held_out = {k: v / n for k, v in sums.items()}
    report = {"preset": args.preset, "overrides": args.overrides, "history": not args.no_history, "velocity_weight": args.velocity_weight,
              "radius_channel": args.radius_channel, "steps": args.steps, "held_out": held_out,
              "vel_over_zero": held_out["loss_vel"] / held_out["zero_vel"]}
    print(json.dumps(report, indent=1))
    if args.out:
        write_json_atomic(args.out, report, indent=1)


if __name__ == "__main__":
    main()
