"""Building what a training run needs: data (infos → dataset → batch sampler → DataLoader), the seeded model,
mixed precision, and the comparison of stored and requested configs."""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from polarbevdet.data.loading.dataset import DetectionDataset, collate
from polarbevdet.data.loading.samplers import ShuffledBatchSampler
from polarbevdet.engine.config import TrainConfig, sampler_epochs
from polarbevdet.engine.distributed import DistContext
from polarbevdet.errors import UserError


@dataclass
class TrainData:
    dataset: DetectionDataset
    train_cfg: TrainConfig
    ctx: DistContext
    temporal: bool
    infos_name: str = "the info file"  # for messages
    records: Any = None  # the InfoSet the dataset was built from (its meta names the split)

    def __post_init__(self) -> None:
        cfg = self.train_cfg
        if self.temporal and cfg.stream_groups > 1 and cfg.accumulate > 1:
            raise UserError(f"train.stream_groups={cfg.stream_groups} with train.accumulate={cfg.accumulate}: a "
                            "temporal model's interleaved stream groups need accumulate=1 (one group per step)")

    def check_batches(self) -> None:
        """One-line errors, before anything is written, when the samples give no training batch."""
        cfg = self.train_cfg
        n, per_step = len(self.dataset), cfg.batch_size * self.ctx.world_size
        if not self.temporal and n < per_step:  # (a temporal sampler fills its slots by streaming sequences)
            biggest = max(1, n // self.ctx.world_size)
            raise UserError(f"--batch-size {cfg.batch_size}: the {n} sample(s) of {self.infos_name} are fewer than one "
                            f"step of {self.ctx.world_size} process(es) x {cfg.batch_size}; pass --batch-size "
                            f"{biggest} or less, or more samples")
        try:
            self.batches_per_epoch  # noqa: B018 - builds the sampler once: its refusals come before any write
        except ValueError as exc:
            raise UserError(f"{self.infos_name}: no training batches ({exc})") from None

    @property
    def stream_groups(self) -> int:
        """Temporal memories the loop keeps (one per interleaved stream group; 1 for single-frame models)."""
        return self.train_cfg.stream_groups if self.temporal else 1

    def batch_sampler(self, *, start_micro: int = 0):
        """This rank's batches from micro-batch `start_micro` (its position in the whole run) on, for as many
        epochs as the run's length needs (`engine.config.sampler_epochs`)."""
        start_epoch, in_epoch = divmod(int(start_micro), self.batches_per_epoch)
        start_batch, skip = divmod(in_epoch, self.stream_groups)
        epochs = max(start_epoch + 1, sampler_epochs(self.train_cfg, self.batches_per_epoch))
        return self._sampler(epochs=epochs, start_epoch=start_epoch, start_batch=start_batch, skip=skip)

    @functools.cached_property
    def batches_per_epoch(self) -> int:
        return self._sampler(epochs=1).batches_per_epoch

    def _sampler(self, *, epochs: int, start_epoch: int = 0, start_batch: int = 0, skip: int = 0):
        common = dict(seed=self.train_cfg.seed, epochs=epochs, start_epoch=start_epoch,
                      start_batch=start_batch, rank=self.ctx.rank, world_size=self.ctx.world_size)
        if self.temporal:
            from polarbevdet.data.loading.sequence_sampler import training_batches

            return training_batches(self.dataset.samples, batch_size=self.train_cfg.batch_size,
                                    groups=self.stream_groups, skip=skip, seq_split_num=self.train_cfg.seq_split_num,
                                    **common)
        return ShuffledBatchSampler(num_samples=len(self.dataset), batch_size=self.train_cfg.batch_size, **common)

    def loader(self, *, start_micro: int, workers: int, prefetch_factor: int, seed: int):
        from polarbevdet.utils.signals import ignore_stop_signals

        kwargs: dict[str, Any] = {}
        if workers > 0:  # workers leave SIGINT / SIGTERM to the main process (utils.signals)
            kwargs.update(prefetch_factor=prefetch_factor, persistent_workers=False, worker_init_fn=ignore_stop_signals)
        return torch.utils.data.DataLoader(
            self.dataset, batch_sampler=self.batch_sampler(start_micro=start_micro), collate_fn=collate,
            num_workers=workers, pin_memory=self.ctx.device.type == "cuda",
            generator=torch.Generator().manual_seed(seed), **kwargs)


def is_temporal_config(model_cfg) -> bool:
    temporal = getattr(model_cfg, "temporal", None)
    return temporal is not None and int(getattr(temporal, "history_frames", 0)) > 0


def build_train_data(*, model_cfg, train_cfg: TrainConfig, infos: Path, dataroot: Path,
                     ctx: DistContext, check: bool = True) -> TrainData:
    from polarbevdet.data.infofiles.infos import load_infos

    records = load_infos(infos)
    if len(records) == 0:
        raise UserError(f"{infos}: holds no samples; nothing to train on")
    if not Path(dataroot).is_dir():
        raise UserError(f"--dataroot {dataroot}: not a folder")
    # LiDAR is read only for the depth targets: a run without depth supervision needs no LiDAR files
    dataset = DetectionDataset(records, dataroot=dataroot, cfg=model_cfg, train=True, seed=train_cfg.seed,
                               cache_mib=train_cfg.data_cache_mib, with_depth=model_cfg.depth.loss_weight > 0)
    data = TrainData(dataset=dataset, train_cfg=train_cfg, ctx=ctx, temporal=is_temporal_config(model_cfg),
                     infos_name=Path(infos).name, records=records)
    if check:  # (train --dry-run reports a data set too small for the batch instead)
        data.check_batches()
    return data


def build_train_model(model_cfg, *, preset: str, train_cfg: TrainConfig, ctx: DistContext, weights_given: bool):
    """The model on its device, initialised from `train_cfg.seed` (identical on every rank). `weights_given`: a
    checkpoint to resume or `--init-from` will overwrite every weight, so the ImageNet file is not read; a
    `--resume` without a checkpoint yet loads it as a fresh start does."""
    from polarbevdet.model.detector import build_model

    cfg = model_cfg
    if weights_given and cfg.image_encoder.pretrained is not None:  # the checkpoint holds the weights
        cfg = dataclasses.replace(cfg, image_encoder=dataclasses.replace(cfg.image_encoder, pretrained=None))
    torch.manual_seed(train_cfg.seed)
    model = build_model(cfg).to(ctx.device)
    if train_cfg.sync_bn:
        if ctx.device.type != "cuda":
            raise UserError("train.sync_bn=true needs CUDA (SyncBatchNorm has no CPU implementation)")
        if ctx.distributed:
            model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    return model


def check_pretrained(preset: str, model_cfg, *, explicit_none: bool) -> None:
    """Presets with a ResNet image encoder (the paper's and the generalisation baselines) start from ImageNet
    weights (a local file); training one without them must be on purpose."""
    if model_cfg.image_encoder.arch == "tiny" or model_cfg.image_encoder.pretrained is not None or explicit_none:
        return
    raise UserError(f"preset {preset} starts from ImageNet weights: pass a local torchvision "
                    f"{model_cfg.image_encoder.arch} state dict with --set image_encoder.pretrained=FILE, or "
                    "--set image_encoder.pretrained=none to train from scratch on purpose")


def amp_setup(mode: str, device: torch.device, *, fp16_scale: str = "dynamic",
              scale_schedule=None) -> tuple[torch.dtype | None, torch.amp.GradScaler | None]:
    """(autocast dtype or None, loss scaler or None) for `train.amp` on `device`. fp16 gets a GradScaler: dynamic,
    or with `fp16_scale="authors"` a static one that the step sets from `scale_schedule`
    (`engine.schedule.Fp16ScaleSchedule`: it starts at the schedule's step-0 scale and never grows or backs off)."""
    if mode == "off" or (mode == "auto" and device.type != "cuda"):
        return None, None
    if device.type != "cuda":
        if mode == "fp16":
            raise UserError("train.amp=fp16 needs CUDA (half-precision convolutions have no CPU kernels here); use "
                            "train.amp=bf16 or off on the CPU")
        return torch.bfloat16, None
    if mode == "bf16" or (mode == "auto" and torch.cuda.is_bf16_supported()):
        return torch.bfloat16, None
    if fp16_scale == "authors":
        # the step sets the scale with update(new_scale) after every step, which overrides growth and back-off
        return torch.float16, torch.amp.GradScaler("cuda", init_scale=scale_schedule.scale_at(0),
                                                   growth_interval=2 ** 31 - 1)
    return torch.float16, torch.amp.GradScaler("cuda")


def config_difference(a: Any, b: Any, *, ignore: tuple[str, ...] = (), prefix: str = "") -> str | None:
    """The dotted key of the first field where two config dataclasses differ (None when equal)."""
    for f in dataclasses.fields(a):
        if not prefix and f.name in ignore:
            continue
        va, vb = getattr(a, f.name), getattr(b, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(va) and dataclasses.is_dataclass(vb):
            sub = config_difference(va, vb, prefix=key + ".")
            if sub:
                return sub
        elif va != vb:
            return f"{key} ({va!r} vs {vb!r})"
    return None
