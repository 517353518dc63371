"""A byte-bounded least-recently-used cache of decoded, warped camera images and depth targets.

Decoding six JPEGs, warping them and projecting the LiDAR sweep into six depth maps costs a data worker about
as much CPU per sample as the tiny presets' training step. When the augmentation of a sample repeats (the test
resize, or `augment.image_aug=false` in training) the result is the same array every epoch, so a cache keyed on
(file, augmentation) returns it without the work; the values are the ones the work would produce, bit for bit,
so training with or without the cache (and resuming with an empty one) gives identical weights.

Each DataLoader worker holds its own cache (the dataset is copied into the worker; the engine keeps one loader,
hence one set of workers, for a whole run). Keys whose augmentation never repeats simply age out; the bound is on
the bytes of the stored arrays.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Callable, Hashable

import numpy as np


class DecodedCache:
    def __init__(self, *, max_bytes: int) -> None:
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self.bytes = 0
        self.hits = 0
        self.misses = 0
        self._items: OrderedDict[Hashable, np.ndarray] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def get_or_make(self, key: Hashable, make: Callable[[], np.ndarray]) -> np.ndarray:
        """The stored array of `key`, or `make()` stored (read-only) and returned. Callers must not write to it."""
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
            self.hits += 1
            return hit
        self.misses += 1
        value = np.asarray(make())
        if value.nbytes > self.max_bytes:
            return value  # larger than the whole cache: never stored
        value.setflags(write=False)
        self._items[key] = value
        self.bytes += value.nbytes
        while self.bytes > self.max_bytes:
            _, old = self._items.popitem(last=False)
            self.bytes -= old.nbytes
        return value
