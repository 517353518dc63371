"""Sequence batch sampler: each batch slot streams whole sequences in time order, so temporal history is valid.

A temporal model keeps one memory entry per batch slot (`model.temporal.TemporalMemory`), so batch position b
of consecutive batches must hold consecutive frames of one sequence, and a new sequence must say so
(`SampleKey.sequence_start`, which resets that slot's memory). Batches are lists of
`polarbevdet.data.loading.dataset.SampleKey(index, epoch, sequence_start)`.

Sequences (`find_sequences`): the samples of one scene ordered by timestamp and cut wherever the `prev`/`next`
links of two consecutive samples do not point at each other (a sample missing from the split, or a scene
split by the data), using only `SampleRecord.scene_token`, `timestamp`, `token`, `prev`, `next` (read
column-wise from an `InfoSet`). Scenes are ordered by their first timestamp.

Training (`train=True`), epoch e, everything drawn from `default_rng((seed, SEQUENCE_STREAM, e))`:
1. every sequence of length L is cut into min(seq_split_num, L) pieces at distinct random points (the
   authors' `seq_split_num`, a new split every epoch);
2. the pieces are shuffled and concatenated into one stream of the N samples;
3. the stream is cut into S = world_size · batch_size contiguous chunks whose lengths differ by at most one
   (⌈N/S⌉ or ⌊N/S⌋); global slot s = rank · batch_size + b streams chunk s, and its first sample always starts
   a sequence. A piece cut by a chunk boundary becomes two sequences, each whole on its own slot and rank
   (at most S − 1 extra cuts per epoch, e.g. 31 against ~1700 pieces on nuScenes trainval at 4 x 8);
4. end of the epoch: every slot runs for the same ⌈N/S⌉ steps on every rank (DDP needs equal step counts).
   A slot whose chunk is one sample short gets one padding sample in the last step: the sample at stream
   position s mod N, as a one-frame sequence (sequence_start = True). So every sample is visited once per
   epoch, plus at most S − 1 padding repeats (as torch's DistributedSampler pads), none when S divides N.
Because the chunks depend only on S, world_size = 2 with batch b gives exactly the slots of world_size = 1 with
batch 2b (rank r holds slots r·b .. r·b + b − 1).

Evaluation (`train=False`): no shuffle, no split, no padding. Whole sequences in scene order are dealt to the
ranks in contiguous blocks of about N / world_size samples (the authors' test sampler shards contiguously),
and on each rank to the slot with the fewest samples so far; slots are then ordered by decreasing length.
Every sample is visited exactly once, each scene in time order. Slots run out from the end of the batch, so
the last batches of a rank shrink and batch position b is always slot b: carry `memory.select(slice(0, n))`
to a batch of n. With batch_size 1 (the authors' test setting) this is simply every scene in time order.

Resuming: the plan of an epoch is a pure function of (seed, epoch, world_size, batch_size); iteration runs
from (start_epoch, start_batch) to the end of epoch `epochs − 1` (`epochs=None`: forever).
"""

from __future__ import annotations

import math
from itertools import count
from typing import Iterator, Sequence

import numpy as np

from polarbevdet.data.loading.dataset import SampleKey
from polarbevdet.data.infofiles.records import SampleRecord

SEQUENCE_STREAM = 0x5E9  # separates the sequence-plan stream from the augmentation streams (seed, epoch, index)


def _columns(samples) -> tuple[list[str], np.ndarray, list[str], list[str], list[str]]:
    """(scene_token, timestamp, token, prev, next) per sample; an InfoSet is read column-wise."""
    arrays = getattr(samples, "arrays", None)
    if isinstance(arrays, dict) and "scene_token" in arrays:
        dec = lambda name: [t.decode("utf-8") for t in arrays[name].tolist()]  # noqa: E731
        return (dec("scene_token"), np.asarray(arrays["timestamp"], dtype=np.int64), dec("sample_token"),
                dec("prev"), dec("next"))
    recs: Sequence[SampleRecord] = samples
    return ([r.scene_token for r in recs], np.array([r.timestamp for r in recs], dtype=np.int64).reshape(-1),
            [r.token for r in recs], [r.prev for r in recs], [r.next for r in recs])


def find_sequences(samples) -> list[np.ndarray]:
    """Maximal runs of linked samples of one scene in time order (int64 index arrays), scenes by first time."""
    scenes, stamps, tokens, prev, nxt = _columns(samples)
    by_scene: dict[str, list[int]] = {}
    for i, scene in enumerate(scenes):
        by_scene.setdefault(scene, []).append(i)
    sequences: list[np.ndarray] = []
    for members in by_scene.values():
        members.sort(key=lambda i: (int(stamps[i]), i))
        run = [members[0]]
        for a, b in zip(members, members[1:]):
            if nxt[a] == tokens[b] and prev[b] == tokens[a]:
                run.append(b)
            else:
                sequences.append(np.asarray(run, dtype=np.int64))
                run = [b]
        sequences.append(np.asarray(run, dtype=np.int64))
    sequences.sort(key=lambda seq: (int(stamps[seq[0]]), int(seq[0])))
    return sequences


class SequenceBatchSampler:
    def __init__(
        self,
        samples,
        *,
        batch_size: int,
        train: bool = True,
        seed: int = 0,
        seq_split_num: int = 1,
        rank: int = 0,
        world_size: int = 1,
        epochs: int | None = 1,
        start_epoch: int = 0,
        start_batch: int = 0,
    ) -> None:
        """`samples`: an `InfoSet` or a sequence of `SampleRecord` (the dataset's, same order)."""
        if batch_size <= 0 or world_size <= 0 or not 0 <= rank < world_size:
            raise ValueError(f"batch_size={batch_size}, rank={rank}, world_size={world_size}: invalid")
        if seq_split_num < 1:
            raise ValueError(f"seq_split_num={seq_split_num}: expected at least 1")
        if start_epoch < 0 or start_batch < 0 or (epochs is not None and epochs < start_epoch):
            raise ValueError(f"start_epoch={start_epoch}, start_batch={start_batch}, epochs={epochs}: invalid")
        self.sequences = find_sequences(samples)
        self.num_samples = int(sum(len(s) for s in self.sequences))
        if self.num_samples == 0:
            raise ValueError("SequenceBatchSampler needs at least one sample")
        self.batch_size = int(batch_size)
        self.train = bool(train)
        self.seed = int(seed)
        self.seq_split_num = int(seq_split_num)
        self.rank = int(rank)
        self.world_size = int(world_size)
        self.epochs = None if epochs is None else int(epochs)
        self.start_epoch = int(start_epoch)
        self.start_batch = int(start_batch)
        self._eval_streams: list[list[int]] | None = None

    @property
    def num_slots(self) -> int:
        """S = world_size · batch_size: slots over all ranks."""
        return self.world_size * self.batch_size

    @property
    def batches_per_epoch(self) -> int:
        """Training: ⌈N / S⌉ on every rank. Evaluation: this rank's longest slot."""
        if self.train:
            return math.ceil(self.num_samples / self.num_slots)
        return max((len(s) for s in self._eval_slots()), default=0)

    # ------------------------------------------------------------------------------------------ plans
    def pieces(self, epoch: int) -> list[np.ndarray]:
        """Training: the sequences of `epoch` cut into their pieces, shuffled (the order of the stream)."""
        rng = np.random.default_rng((self.seed, SEQUENCE_STREAM, int(epoch)))
        pieces: list[np.ndarray] = []
        for seq in self.sequences:
            k = min(self.seq_split_num, len(seq)) - 1  # number of cuts
            cuts = np.sort(rng.choice(np.arange(1, len(seq)), size=k, replace=False)) if k > 0 else []
            pieces.extend(np.split(seq, cuts))
        return [pieces[i] for i in rng.permutation(len(pieces))]

    def slot_streams(self, epoch: int) -> list[list[SampleKey]]:
        """This rank's `batch_size` slot streams of `epoch`, each a list of keys in time order."""
        if not self.train:
            return [[SampleKey(i, int(epoch), k == 0 or not linked) for k, (i, linked) in enumerate(slot)]
                    for slot in self._eval_slots()]
        pieces = self.pieces(epoch)
        stream = np.concatenate(pieces)  # N  sample indices
        starts = np.zeros(len(stream), dtype=bool)  # N  first sample of a piece
        starts[np.cumsum([0] + [len(p) for p in pieces[:-1]])] = True
        n, s_total = len(stream), self.num_slots
        length = math.ceil(n / s_total)
        n_long = n - (length - 1) * s_total  # chunks of `length`; the others are one shorter
        streams = []
        for b in range(self.batch_size):
            s = self.rank * self.batch_size + b  # global slot
            lo = s * length if s < n_long else n_long * length + (s - n_long) * (length - 1)
            hi = lo + (length if s < n_long else length - 1)
            keys = [SampleKey(int(stream[j]), int(epoch), bool(starts[j]) or j == lo) for j in range(lo, hi)]
            if len(keys) < length:  # one padding sample: a one-frame sequence
                keys.append(SampleKey(int(stream[s % n]), int(epoch), True))
            streams.append(keys)
        return streams

    def epoch_batches(self, epoch: int) -> list[list[SampleKey]]:
        """This rank's batches of `epoch`: batch k holds step k of every slot still running (slot b at b)."""
        streams = self.slot_streams(epoch)
        steps = max((len(s) for s in streams), default=0)
        return [[s[k] for s in streams if k < len(s)] for k in range(steps)]

    def _eval_slots(self) -> list[list[tuple[int, bool]]]:
        """Evaluation: this rank's slots as (index, continues the previous one) pairs, longest slot first."""
        if self._eval_streams is not None:
            return self._eval_streams
        n, w = self.num_samples, self.world_size
        mine, before = [], 0
        for seq in self.sequences:  # contiguous blocks of whole sequences, by cumulative sample count
            if min(w - 1, (before * w) // n) == self.rank:
                mine.append(seq)
            before += len(seq)
        slots: list[list[tuple[int, bool]]] = [[] for _ in range(self.batch_size)]
        for seq in mine:
            slot = min(range(self.batch_size), key=lambda b: (len(slots[b]), b))
            slots[slot].extend((int(i), k > 0) for k, i in enumerate(seq))
        slots.sort(key=len, reverse=True)  # stable: slots run out from the end of the batch
        self._eval_streams = [s for s in slots if s]
        return self._eval_streams

    # ------------------------------------------------------------------------------------- iteration
    def _epochs(self) -> Iterator[int]:
        return iter(range(self.start_epoch, self.epochs)) if self.epochs is not None else count(self.start_epoch)

    def __iter__(self) -> Iterator[list[SampleKey]]:
        for epoch in self._epochs():
            batches = self.epoch_batches(epoch)
            first = self.start_batch if epoch == self.start_epoch else 0
            yield from batches[first:]

    def __len__(self) -> int:
        if self.epochs is None:
            raise TypeError("an endless SequenceBatchSampler (epochs=None) has no length")
        left = (self.epochs - self.start_epoch) * self.batches_per_epoch - self.start_batch
        return max(0, left)


class InterleavedStreams:
    """Training batches of `groups` interleaved stream groups (`TrainConfig.stream_groups`).

    A `SequenceBatchSampler` of batch_size · groups slots (`base`) whose every batch is handed out as `groups`
    consecutive batches of `batch_size`: group j is slots j·batch_size .. (j + 1)·batch_size − 1. Each group's slots
    advance one frame every `groups` steps, so consecutive steps hold different sequences (at a small batch, the
    streams of one group alone make every step of a window see the same few scenes) while each slot's history
    stays valid: the training loop keeps one temporal memory per group, and step k is group k mod `groups`.
    `skip` drops the first batches (resuming inside a `base` batch). Every sample is still visited once per epoch
    (plus `base`'s padding)."""

    def __init__(self, base: SequenceBatchSampler, *, groups: int, skip: int = 0) -> None:
        if groups < 1 or base.batch_size % groups:
            raise ValueError(f"groups={groups}: expected a divisor of the base batch size {base.batch_size}")
        if not 0 <= skip < groups:
            raise ValueError(f"skip={skip}: expected 0 <= skip < groups={groups}")
        self.base, self.groups, self.skip = base, int(groups), int(skip)
        self.batch_size = base.batch_size // self.groups

    @property
    def batches_per_epoch(self) -> int:
        return self.base.batches_per_epoch * self.groups

    def __iter__(self) -> Iterator[list[SampleKey]]:
        skip, b = self.skip, self.batch_size
        for big in self.base:
            for j in range(skip, self.groups):
                yield big[j * b:(j + 1) * b]
            skip = 0

    def __len__(self) -> int:
        return len(self.base) * self.groups - self.skip


def training_batches(samples, *, batch_size: int, groups: int = 1, skip: int = 0, **kwargs):
    """The training batches of `batch_size` a temporal run streams: a `SequenceBatchSampler` (`kwargs`: seed,
    seq_split_num, rank, world_size, epochs, start_epoch, start_batch, counted in its batches of
    batch_size · groups) or, with `groups` > 1, its `InterleavedStreams`."""
    base = SequenceBatchSampler(samples, batch_size=batch_size * groups, train=True, **kwargs)
    return base if groups == 1 else InterleavedStreams(base, groups=groups, skip=skip)
