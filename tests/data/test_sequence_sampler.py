"""SequenceBatchSampler: slots never cross a sequence boundary unannounced, every sample once per epoch,
equal step counts on 2 ranks, deterministic and resumable; evaluation streams whole scenes in time order."""

from __future__ import annotations

import os
from collections import Counter
from itertools import product
from types import SimpleNamespace

import pytest

from polarbevdet.data.loading.dataset import SampleKey
from polarbevdet.data.infofiles.infos import load_infos, save_infos
from polarbevdet.data.nuscenes.samples import load_samples
from polarbevdet.data.loading.sequence_sampler import InterleavedStreams, SequenceBatchSampler, find_sequences

from conftest import DATA_SAMPLES  # noqa: E402


def _records(lengths=(7, 3, 12, 1, 9, 5, 40), broken=(2, 6), seed=0):
    """Fake records (the fields the sampler reads) of scenes with the given lengths, in a scrambled order; the
    link between frames `broken[1] - 1` and `broken[1]` of scene `broken[0]` is missing (a sample dropped)."""
    import random

    recs = []
    for s, n in enumerate(lengths):
        toks = [f"s{s}f{k}" for k in range(n)]
        for k in range(n):
            cut_before = (s, k) == broken
            cut_after = (s, k + 1) == broken
            recs.append(SimpleNamespace(
                scene_token=f"scene{s}", timestamp=1_000_000 * (s + 1) + 500_000 * k, token=toks[k],
                prev="" if k == 0 else ("gone" if cut_before else toks[k - 1]),
                next="" if k == n - 1 else ("gone" if cut_after else toks[k + 1])))
    random.Random(seed).shuffle(recs)
    return recs


def _successor(recs):
    """index -> index of the next frame of its scene (by the `next` link)."""
    pos = {r.token: i for i, r in enumerate(recs)}
    return {i: pos[r.next] for i, r in enumerate(recs) if r.next in pos}


def test_find_sequences_follows_links_and_time():
    recs = _records()
    seqs = find_sequences(recs)
    assert sorted(len(s) for s in seqs) == sorted([7, 3, 6, 6, 1, 9, 5, 40])  # scene 2 cut where a sample is gone
    for seq in seqs:
        stamps = [recs[i].timestamp for i in seq]
        assert stamps == sorted(stamps) and len({recs[i].scene_token for i in seq}) == 1
    firsts = [recs[s[0]].timestamp for s in seqs]
    assert firsts == sorted(firsts)  # scenes in time order


def _check_epoch(recs, samplers, epoch):
    """Properties of one training epoch over all ranks; returns the visit counter."""
    succ = _successor(recs)
    n = len(recs)
    plans = [s.epoch_batches(epoch) for s in samplers]
    b, w = samplers[0].batch_size, len(samplers)
    steps = {len(p) for p in plans}
    assert steps == {samplers[0].batches_per_epoch}  # equal step counts on every rank (DDP)
    assert all(len(batch) == b for p in plans for batch in p)  # fixed slots, no shrinking
    visits = Counter()
    pads = 0
    for plan in plans:
        for slot in range(b):
            keys = [batch[slot] for batch in plan]
            assert keys[0].sequence_start
            for prev, key in zip(keys, keys[1:]):
                assert isinstance(key, SampleKey) and key.epoch == epoch
                if not key.sequence_start:  # continuing: exactly the next frame of the same sequence
                    assert succ.get(prev.index) == key.index
            visits.update(k.index for k in keys)
    pads = sum(visits.values()) - n
    assert set(visits) == set(range(n))  # every sample visited ...
    assert 0 <= pads < w * b and sum(c - 1 for c in visits.values()) == pads  # ... once, plus < S pads
    if n % (w * b) == 0:
        assert pads == 0
    return visits


@pytest.mark.parametrize("batch_size,world_size,split", list(product([1, 3, 4], [1, 2], [1, 2, 3])))
def test_training_epochs(batch_size, world_size, split):
    recs = _records()
    samplers = [SequenceBatchSampler(recs, batch_size=batch_size, seq_split_num=split, seed=5, rank=r,
                                     world_size=world_size, epochs=3) for r in range(world_size)]
    for epoch in range(3):
        _check_epoch(recs, samplers, epoch)
    # the split and the order change with the epoch; the plan is a pure function of (seed, epoch)
    again = SequenceBatchSampler(recs, batch_size=batch_size, seq_split_num=split, seed=5, world_size=world_size)
    assert again.epoch_batches(1) == samplers[0].epoch_batches(1)
    assert samplers[0].epoch_batches(0) != samplers[0].epoch_batches(1)


def test_padding_is_one_frame_sequences_in_the_last_step():
    recs = _records()  # 77 samples over 2 ranks x 3 slots: 13 steps, 1 pad
    samplers = [SequenceBatchSampler(recs, batch_size=3, rank=r, world_size=2) for r in range(2)]
    assert samplers[0].batches_per_epoch == 13
    visits = _check_epoch(recs, samplers, 0)
    assert sum(visits.values()) == 78
    last = [k for s in samplers for k in s.epoch_batches(0)[-1]]
    pad = [k for k in last if visits[k.index] == 2]  # the repeat sits in the last step, as its own sequence
    assert len(pad) == 1 and pad[0].sequence_start


def test_two_ranks_hold_the_slots_of_one_rank_with_twice_the_batch():
    recs = _records()
    one = SequenceBatchSampler(recs, batch_size=4, seq_split_num=2, seed=1).slot_streams(2)
    two = [s for r in range(2) for s in SequenceBatchSampler(recs, batch_size=2, seq_split_num=2, seed=1, rank=r,
                                                               world_size=2).slot_streams(2)]
    assert one == two


def test_seq_split_num_splits_every_sequence():
    recs = _records()
    n_seq = len(find_sequences(recs))
    long_enough = sum(len(s) >= 2 for s in find_sequences(recs))
    for split in (1, 2):
        sampler = SequenceBatchSampler(recs, batch_size=1, seq_split_num=split, seed=3)
        starts = sum(k.sequence_start for b in sampler.epoch_batches(0) for k in b)
        assert starts == n_seq + (split - 1) * long_enough  # one slot, no padding: starts = pieces
        assert len(sampler.pieces(0)) == starts


def test_resume_mid_epoch_yields_the_same_batches():
    recs = _records()
    full = list(SequenceBatchSampler(recs, batch_size=3, seq_split_num=2, seed=9, rank=1, world_size=2, epochs=3))
    per_epoch = SequenceBatchSampler(recs, batch_size=3, seed=9, world_size=2).batches_per_epoch
    resumed_at = per_epoch + 4  # epoch 1, batch 4
    tail = SequenceBatchSampler(recs, batch_size=3, seq_split_num=2, seed=9, rank=1, world_size=2, epochs=3,
                                start_epoch=1, start_batch=4)
    assert len(tail) == len(full) - resumed_at and list(tail) == full[resumed_at:]
    endless = iter(SequenceBatchSampler(recs, batch_size=3, seq_split_num=2, seed=9, rank=1, world_size=2,
                                        epochs=None))
    assert [next(endless) for _ in range(len(full))] == full
    with pytest.raises(TypeError):
        len(SequenceBatchSampler(recs, batch_size=3, epochs=None))


@pytest.mark.parametrize("groups,world_size", [(2, 1), (3, 1), (2, 2)])
def test_interleaved_stream_groups(groups, world_size):
    """Group j of each step k = j (mod groups) continues its own slots' streams: read every `groups`-th batch, each
    group is a valid sequence plan (never crosses a sequence unannounced, every sample once per epoch over the
    groups and ranks); consecutive batches hold different sequences; resuming inside a base batch (`skip`) yields
    the tail of the full run."""
    recs, b = _records(), 2
    succ = _successor(recs)
    bases = [SequenceBatchSampler(recs, batch_size=b * groups, seq_split_num=2, seed=4, rank=r,
                                  world_size=world_size, epochs=2) for r in range(world_size)]
    inter = [InterleavedStreams(base, groups=groups) for base in bases]
    assert inter[0].batches_per_epoch == groups * bases[0].batches_per_epoch
    visits = Counter()
    for it in inter:
        batches = list(it)
        assert len(batches) == len(it) and all(len(x) == b for x in batches)
        per_epoch = it.batches_per_epoch
        for epoch in range(2):
            plan = batches[epoch * per_epoch:(epoch + 1) * per_epoch]
            for j, slot in product(range(groups), range(b)):
                keys = [x[slot] for x in plan[j::groups]]
                assert keys[0].sequence_start and all(k.epoch == epoch for k in keys)
                for prev, key in zip(keys, keys[1:]):
                    if not key.sequence_start:
                        assert succ.get(prev.index) == key.index
                if epoch == 0:
                    visits.update(k.index for k in keys)
        # neighbouring steps are different groups: no sample of step k continues in step k + 1
        assert all(not ({k.index for k in x} & {k.index for k in y}) for x, y in zip(batches, batches[1:]))
    assert set(visits) == set(range(len(recs))) and sum(visits.values()) - len(recs) < world_size * b * groups
    # resume at micro-batch m = (base batch, skip)
    full = list(inter[-1])
    for m in (1, groups + 1, len(full) - 1):
        big, skip = divmod(m, groups)
        epoch, start = divmod(big, bases[-1].batches_per_epoch)
        base = SequenceBatchSampler(recs, batch_size=b * groups, seq_split_num=2, seed=4, rank=world_size - 1,
                                    world_size=world_size, epochs=2, start_epoch=epoch, start_batch=start)
        tail = InterleavedStreams(base, groups=groups, skip=skip)
        assert len(tail) == len(full) - m and list(tail) == full[m:]
    with pytest.raises(ValueError):
        InterleavedStreams(bases[0], groups=b * groups + 1)
    with pytest.raises(ValueError):
        InterleavedStreams(bases[0], groups=groups, skip=groups)


@pytest.mark.parametrize("batch_size,world_size", [(1, 1), (3, 1), (1, 2), (2, 2), (4, 3)])
def test_evaluation_streams_whole_scenes_once_in_time_order(batch_size, world_size):
    recs = _records()
    seqs = {tuple(int(i) for i in s) for s in find_sequences(recs)}
    succ = _successor(recs)
    seen: list[int] = []
    for rank in range(world_size):
        sampler = SequenceBatchSampler(recs, batch_size=batch_size, train=False, rank=rank, world_size=world_size)
        batches = list(sampler)
        assert len(batches) == len(sampler) == sampler.batches_per_epoch
        sizes = [len(b) for b in batches]
        assert sizes == sorted(sizes, reverse=True) and all(s <= batch_size for s in sizes)  # shrinks at the end
        for slot in range(max(sizes, default=0)):
            keys = [b[slot] for b in batches if len(b) > slot]
            run: list[int] = []
            for k in keys:
                if k.sequence_start and run:
                    assert tuple(run) in seqs  # a whole sequence, never cut
                    run = []
                assert k.sequence_start or succ.get(run[-1]) == k.index
                run.append(k.index)
            assert tuple(run) in seqs
            seen += [k.index for k in keys]
    assert sorted(seen) == list(range(len(recs)))  # every sample exactly once over all ranks


def test_info_set_gives_the_same_plan_as_its_records(tmp_path):
    if not (DATA_SAMPLES / "v1.0-synth").is_dir():
        if os.environ.get("CI"):
            pytest.fail("data_samples/ is missing")
        pytest.skip("data_samples/ not generated yet")
    recs = load_samples(DATA_SAMPLES, "v1.0-synth")
    infos = load_infos(save_infos(tmp_path / "infos.npz", recs))
    a = SequenceBatchSampler(recs, batch_size=2, seq_split_num=2, seed=0)
    b = SequenceBatchSampler(infos, batch_size=2, seq_split_num=2, seed=0)
    assert [s.tolist() for s in a.sequences] == [s.tolist() for s in b.sequences]
    assert len(a.sequences) == len({r.scene_token for r in recs})  # the synthetic scenes are unbroken
    assert a.epoch_batches(0) == b.epoch_batches(0)


def test_bad_arguments():
    recs = _records()
    with pytest.raises(ValueError, match="rank"):
        SequenceBatchSampler(recs, batch_size=2, rank=2, world_size=2)
    with pytest.raises(ValueError, match="seq_split_num"):
        SequenceBatchSampler(recs, batch_size=2, seq_split_num=0)
    with pytest.raises(ValueError, match="at least one sample"):
        SequenceBatchSampler([], batch_size=2)
