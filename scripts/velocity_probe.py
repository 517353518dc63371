"""Velocity probe: can the BEV half of a temporal model learn velocity from history when its input is perfect?

    python scripts/velocity_probe.py --work /tmp/learn [--preset tiny-temporal-polar] [--steps 2500]
        [--no-history] [--velocity-weight 1.0] [--radius-channel] [--seed 0] [--out FILE.json]

The image half (encoder, depth, view transformer) is replaced by a *clean* BEV map: channel k (k < 10) is the
head's own Gaussian heatmap target of class k in the current BEV frame (the rest zero), i.e. every object sits
exactly at its box centre and nothing else is there. This map goes through the preset's BEV half exactly as in
the detector (`BEVDetector.bev_stages`: pre-processing, SAE, temporal fusion with the explicit memory and
ego-motion alignment, BEV encoder) into the CenterHead and its loss, trained with AdamW (lr 2e-3, wd 1e-2,
batch 4) on the learn_synthetic training world (--work/train_world, seed 11), every batch slot streaming whole
scenes in time order (memory reset at each scene start), and scored on the held-out world (seed 22).

What it isolates: the data layer, poses, alignment and memory are the real ones; only perception is perfect.
If the fusion + encoder + head can read velocity from the displacement of an object between aligned frames, the
held-out velocity L1 with history (`loss_vel`) falls well below that of a zero prediction (`zero_vel`, same
weights) while the `--no-history` twin (history refilled from the current frame: no motion cue) stays at it.
`--radius-channel` writes the cell-centre radius / r_max into the last input channel (a polar conv does not
know r, and v_θ = r·dθ/dt needs it). docs/temporal.md gives the measured table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from polarbevdet.data.augment import BDAParams, bev_T_ego_matrix, camera_center, transform_boxes
from polarbevdet.data.dataset import gt_boxes_ego
from polarbevdet.data.samples import load_samples
from polarbevdet.model.config import get_preset
from polarbevdet.model.detector import build_model
from polarbevdet.utils.atomic import write_json_atomic

VERSION = "v1.0-synth"
BATCH = 4
Frame = tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]  # boxes (M, 9) BEV, labels (M,), global_T_bev, µs


def scene_frames(root: Path) -> list[list[Frame]]:
    """Every scene of a world in time order; boxes in the camera-centred BEV frame of the detector (no BDA)."""
    scenes: dict[str, list] = {}
    for rec in load_samples(root, VERSION, check_files=False):
        scenes.setdefault(rec.scene_token, []).append(rec)
    out = []
    for recs in scenes.values():
        frames = []
        for rec in sorted(recs, key=lambda r: r.timestamp):
            keyego_T_cams = np.stack([c.keyego_T_cam(rec.global_T_ego) for c in rec.cameras])
            bev_T_ego = bev_T_ego_matrix(BDAParams(), camera_center(keyego_T_cams))
            boxes, labels, _ = gt_boxes_ego(rec)
            boxes = transform_boxes(boxes, bev_T_ego)
            boxes[np.isnan(boxes[:, 7]), 7:9] = 0.0
            frames.append((torch.from_numpy(boxes.astype(np.float32)), torch.from_numpy(np.asarray(labels)),
                           torch.from_numpy(rec.global_T_ego @ np.linalg.inv(bev_T_ego)), int(rec.timestamp)))
        out.append(frames)
    return out


def slot_stream(scenes: list[list[Frame]], rng: np.random.Generator):
    """Batches of BATCH (frame, sequence_start): slot b streams its share of the scenes in time order."""
    slots: list[list[tuple[Frame, bool]]] = [[] for _ in range(BATCH)]
    for i, s in enumerate(rng.permutation(len(scenes))):
        slots[i % BATCH].extend((f, j == 0) for j, f in enumerate(scenes[s]))
    for k in range(min(len(s) for s in slots)):
        yield [s[k] for s in slots]


class Probe:
    def __init__(self, preset: str, *, history: bool, radius_channel: bool) -> None:
        cfg = get_preset(preset)
        cfg.aux2d.enabled = False  # an image-feature branch: nothing to train here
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

    def losses(self, items, memory):
        boxes = [f[0] for f, _ in items]
        labels = [f[1] for f, _ in items]
        g = torch.stack([f[2] for f, _ in items])  # B, 4, 4
        stamps = torch.tensor([f[3] for f, _ in items])  # B
        starts = torch.tensor([s for _, s in items])  # B
        bev, memory = self.model.bev_stages(self.clean_map(boxes, labels), global_T_bev=g, timestamps=stamps,
                                            sequence_start=starts, memory=memory, use_history=self.history)
        return self.head.loss(self.head(bev), boxes, labels), memory.detached()

    def zero_velocity_loss(self, items) -> torch.Tensor:
        """loss_vel of a prediction of zero velocity everywhere (same weights and normaliser as the head's)."""
        t = self.head.build_targets([f[0] for f, _ in items], [f[1] for f, _ in items])
        return self.head.reg_weight * t.regression[:, 8:10].abs().sum() / (t.batch.numel() + 1e-4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="learn_synthetic's --work (train_world, heldout_world)")
    ap.add_argument("--preset", default="tiny-temporal-polar")
    ap.add_argument("--steps", type=int, default=2500)
    ap.add_argument("--no-history", action="store_true")
    ap.add_argument("--velocity-weight", type=float, default=1.0, help="multiplies loss_vel in the objective")
    ap.add_argument("--radius-channel", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    for world in ("train_world", "heldout_world"):
        if not (args.work / world / VERSION).is_dir():
            ap.error(f"--work {args.work}: no {world}/{VERSION}/ (run scripts/learn_synthetic.py --work with it first)")
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    probe = Probe(args.preset, history=not args.no_history, radius_channel=args.radius_channel)
    train, held = scene_frames(args.work / "train_world"), scene_frames(args.work / "heldout_world")
    params = [p for n, p in probe.model.named_parameters()
              if n.startswith(("bev_preprocess", "sae", "temporal", "bev_encoder", "head"))]
    opt = torch.optim.AdamW(params, lr=2e-3, weight_decay=1e-2)
    rng = np.random.default_rng(args.seed)
    step, memory, t0 = 0, None, time.perf_counter()
    probe.model.train()
    while step < args.steps:
        for items in slot_stream(train, rng):
            losses, memory = probe.losses(items, memory)
            objective = sum(v * (args.velocity_weight if k == "loss_vel" else 1.0) for k, v in losses.items())
            opt.zero_grad(set_to_none=True)
            objective.backward()
            opt.step()
            step += 1
            if step % 250 == 0:
                print(f"step {step}: loss_vel {losses['loss_vel'].detach().item():.3f}  loss_heatmap "
                      f"{losses['loss_heatmap'].detach().item():.3f}  ({time.perf_counter() - t0:.0f} s)", flush=True)
            if step >= args.steps:
                break
    probe.model.eval()
    sums: dict[str, float] = {}
    n, memory = 0, None
    with torch.no_grad():
        for items in slot_stream(held, np.random.default_rng(1)):
            losses, memory = probe.losses(items, memory)
            for k, v in {**losses, "zero_vel": probe.zero_velocity_loss(items)}.items():
                sums[k] = sums.get(k, 0.0) + float(v)
            n += 1
    held_out = {k: v / n for k, v in sums.items()}
    report = {"preset": args.preset, "history": not args.no_history, "velocity_weight": args.velocity_weight,
              "radius_channel": args.radius_channel, "steps": args.steps, "held_out": held_out,
              "vel_over_zero": held_out["loss_vel"] / held_out["zero_vel"]}
    print(json.dumps(report, indent=1))
    if args.out:
        write_json_atomic(args.out, report, indent=1)


if __name__ == "__main__":
    main()
