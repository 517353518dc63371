"""Batch samplers: every sample once per epoch, ranks partition each step, resumable at any position, and
the epoch reaches DataLoader workers through the keys (persistent workers included)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from polarbevdet.data.loading.dataset import SampleKey
from polarbevdet.data.loading.samplers import InferenceBatchSampler, ShuffledBatchSampler


def _flat(batches):
    return [k.index for b in batches for k in b]


def test_every_sample_once_per_epoch_and_epochs_differ():
    s = ShuffledBatchSampler(num_samples=23, batch_size=4, seed=3, epochs=3, drop_last=False)
    for e in range(3):
        got = _flat(s.epoch_batches(e))
        assert len(got) == 24 and set(got) == set(range(23))  # one sample repeats to fill the last batch
        assert all(k.epoch == e for b in s.epoch_batches(e) for k in b)
    assert _flat(s.epoch_batches(0)) != _flat(s.epoch_batches(1))
    dropped = ShuffledBatchSampler(num_samples=23, batch_size=4, seed=3, epochs=1)
    got = _flat(dropped.epoch_batches(0))
    assert len(got) == 20 == len(set(got))


@pytest.mark.parametrize("world", [2, 3])
def test_ranks_partition_each_step_into_the_single_process_order(world):
    single = ShuffledBatchSampler(num_samples=30, batch_size=1, seed=5, epochs=2)
    ranks = [ShuffledBatchSampler(num_samples=30, batch_size=1, seed=5, epochs=2, rank=r, world_size=world)
             for r in range(world)]
    per_rank = [list(r) for r in ranks]
    assert len({len(p) for p in per_rank}) == 1
    interleaved = [k for step in zip(*per_rank) for b in step for k in b]
    flat_single = [k for b in single for k in b]
    n = len(interleaved) // 2  # per epoch the same prefix of the permutation
    assert [k.index for k in interleaved[:n]] == [k.index for k in flat_single[:n]]
    for e in range(2):
        seen = [k.index for p in per_rank for b in p for k in b if k.epoch == e]
        assert len(seen) == len(set(seen))  # no sample on two ranks in one epoch


def test_resume_position_continues_exactly():
    full = list(ShuffledBatchSampler(num_samples=17, batch_size=2, seed=1, epochs=3))
    for start in range(len(full)):
        e, b = divmod(start, 8)
        rest = list(ShuffledBatchSampler(num_samples=17, batch_size=2, seed=1, epochs=3, start_epoch=e, start_batch=b))
        assert rest == full[start:]


def test_inference_sampler_visits_everything_once_in_chunks():
    parts = [list(InferenceBatchSampler(order=range(10), batch_size=3, rank=r, world_size=3)) for r in range(3)]
    flat = [k.index for p in parts for b in p for k in b]
    assert flat == list(range(10))


class _EchoDataset(torch.utils.data.Dataset):
    """Returns what an augmentation draw keyed like DetectionDataset's would give."""

    def __init__(self):
        self.epoch = 0

    def set_epoch(self, e):  # the pattern that does NOT reach persistent workers
        self.epoch = e

    def __len__(self):
        return 8

    def __getitem__(self, key):
        key = SampleKey(*key) if isinstance(key, tuple) else SampleKey(key, self.epoch, True)
        return float(np.random.default_rng((0, key.epoch, key.index)).random())


def test_epoch_reaches_persistent_workers_through_the_keys():
    ds = _EchoDataset()
    sampler = ShuffledBatchSampler(num_samples=8, batch_size=4, seed=0, epochs=2, shuffle=False)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=sampler, num_workers=1, persistent_workers=True,
                                         collate_fn=list)
    got = [v for b in loader for v in b]
    want = [float(np.random.default_rng((0, e, i)).random()) for e in range(2) for i in range(8)]
    assert got == want and got[:8] != got[8:]
    # the old pattern: set_epoch on the main-process copy never reaches the persistent worker
    plain = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=1, persistent_workers=True, collate_fn=list)
    first = [v for b in plain for v in b]
    ds.set_epoch(1)
    second = [v for b in plain for v in b]
    assert first == second  # (why keys carry the epoch)
