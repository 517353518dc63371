"""Batch samplers for single-frame training and for inference: lists of `SampleKey`, deterministic, resumable.

A batch sampler here yields whole batches (lists of `polarbevdet.data.loading.dataset.SampleKey`) for a span of
epochs, starting at any (epoch, batch) position, so that a resumed run sees exactly the batches an
uninterrupted run would have seen. The key carries the epoch, so the dataset's augmentation draw
(`default_rng((seed, epoch, index))`) is right in every DataLoader worker, persistent or not.

`ShuffledBatchSampler` (training): the order of epoch e is `default_rng((seed, ORDER_STREAM, e))`'s
permutation of all samples; with `world_size` ranks the permutation is padded by wrapping around to a
multiple of `world_size · batch_size` (as torch's DistributedSampler pads) and rank r takes batch slots
r, r + world, ... of each global step, so the ranks of one step together hold one contiguous slice of
the permutation (that is what makes 2 ranks × batch b equal 1 rank × batch b with 2 accumulation steps).
With `drop_last` (default) a trailing partial global step is dropped instead of padded.

`InferenceBatchSampler`: every sample exactly once, in the given order, sharded into contiguous chunks
per rank (as the authors' test sampler), the last batch possibly short.
"""

from __future__ import annotations

import math
from typing import Iterator, Sequence

import numpy as np

from polarbevdet.data.loading.dataset import SampleKey

ORDER_STREAM = 0x5EED  # separates the order stream from the augmentation streams (seed, epoch, index)


class ShuffledBatchSampler:
    def __init__(self, *, num_samples: int, batch_size: int, seed: int, epochs: int, start_epoch: int = 0,
                 start_batch: int = 0, rank: int = 0, world_size: int = 1, shuffle: bool = True,
                 drop_last: bool = True) -> None:
        if num_samples <= 0:
            raise ValueError("ShuffledBatchSampler needs at least one sample")
        if batch_size <= 0 or world_size <= 0 or not 0 <= rank < world_size:
            raise ValueError(f"batch_size={batch_size}, rank={rank}, world_size={world_size}: invalid")
        self.num_samples = int(num_samples)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.epochs = int(epochs)
        self.start_epoch = int(start_epoch)
        self.start_batch = int(start_batch)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.shuffle = bool(shuffle)
        self.drop_last = bool(drop_last)
        if self.batches_per_epoch == 0:
            raise ValueError(f"{num_samples} samples are fewer than one step of {world_size} x {batch_size}")

    @property
    def samples_per_step(self) -> int:
        return self.batch_size * self.world_size

    @property
    def batches_per_epoch(self) -> int:
        """Batches (= optimiser micro-steps) per epoch on each rank."""
        if self.drop_last:
            return self.num_samples // self.samples_per_step
        return math.ceil(self.num_samples / self.samples_per_step)

    def epoch_order(self, epoch: int) -> np.ndarray:
        """The global sample order of `epoch` (before sharding), int64."""
        if not self.shuffle:
            return np.arange(self.num_samples, dtype=np.int64)
        return np.random.default_rng((self.seed, ORDER_STREAM, int(epoch))).permutation(self.num_samples)

    def epoch_batches(self, epoch: int) -> list[list[SampleKey]]:
        """This rank's batches of `epoch`."""
        order = self.epoch_order(epoch)
        total = self.batches_per_epoch * self.samples_per_step
        if total > len(order):  # pad by wrapping around (drop_last=False only)
            order = np.concatenate([order, order[: total - len(order)]])
        order = order[:total].reshape(self.batches_per_epoch, self.world_size, self.batch_size)  # steps, ranks, b
        return [[SampleKey(int(i), int(epoch), True) for i in step[self.rank]] for step in order]

    def __iter__(self) -> Iterator[list[SampleKey]]:
        for epoch in range(self.start_epoch, self.epochs):
            batches = self.epoch_batches(epoch)
            first = self.start_batch if epoch == self.start_epoch else 0
            yield from batches[first:]

    def __len__(self) -> int:
        left = (self.epochs - self.start_epoch) * self.batches_per_epoch - self.start_batch
        return max(0, left)


class InferenceBatchSampler:
    def __init__(self, *, order: Sequence[int], batch_size: int, rank: int = 0, world_size: int = 1) -> None:
        if batch_size <= 0 or world_size <= 0 or not 0 <= rank < world_size:
            raise ValueError(f"batch_size={batch_size}, rank={rank}, world_size={world_size}: invalid")
        order = [int(i) for i in order]
        per_rank = math.ceil(len(order) / world_size) if order else 0
        self.indices = order[rank * per_rank:(rank + 1) * per_rank]
        self.batch_size = int(batch_size)

    def __iter__(self) -> Iterator[list[SampleKey]]:
        for start in range(0, len(self.indices), self.batch_size):
            yield [SampleKey(i, 0, True) for i in self.indices[start:start + self.batch_size]]

    def __len__(self) -> int:
        return math.ceil(len(self.indices) / self.batch_size)
