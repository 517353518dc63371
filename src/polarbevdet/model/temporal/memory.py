"""`TemporalMemory`: the explicit history of a temporal model, one entry per batch slot and history frame.

Nothing is hidden in the model: the detector takes a memory and returns the next one
(`BEVDetector.forward(batch, memory=...) -> DetectorOutput.memory`). A memory is an immutable value; every
operation returns a new one and never writes into the tensors of the old.

Per batch slot b and history entry k (k = 0 the newest, i.e. the previous frame; k = T - 1 the oldest):
    maps[b, k]          (C, rows, cols)  the BEV map of that frame, detached, laid in *its own* BEV frame
                                          ("direct" alignment; "recursive" stores maps already aligned to the
                                          newest entry's frame, as the authors)
    global_T_bev[b, k]  (4, 4) float64   BEV frame of the map -> global (BDA included, not rigid)
    timestamps[b, k]    int64 µs         when that frame was taken
    valid[b, k]         bool             a genuine past frame; False for the warm-up copies of a sequence's
                                          first frame that fill the history after a reset (the fusion uses them
                                          as the authors do; the flag makes the state inspectable)

`reset(where, ...)` refills the slots where `where` is true with T copies of the current frame (its own pose
and timestamp, so the motion is the identity and Δt = 0: the authors' start of a sequence);
`push(...)` puts the current frame in front and drops the oldest entry. `state_dict()` holds tensors only, so a
checkpoint with a memory loads with `torch.load(weights_only=True)` and a resumed run continues bitwise.

`stereo` (optional, `StereoMemory`): the previous frame's stereo features and camera geometry of the temporal-stereo
depth branch (docs/stereo.md); None for models without it. `reset` and `push` carry it unchanged (the detector
replaces it with `with_stereo(...)` after every step); its tensors appear in `state_dict()` as `stereo.<name>`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from polarbevdet.model.precision import to_float32
from polarbevdet.model.temporal.stereo_memory import StereoMemory

_KEYS = ("maps", "global_T_bev", "timestamps", "valid")
_STEREO_PREFIX = "stereo."


@dataclass(frozen=True)
class TemporalMemory:
    maps: torch.Tensor  # B, T, C, rows, cols
    global_T_bev: torch.Tensor  # B, T, 4, 4 float64
    timestamps: torch.Tensor  # B, T int64 µs
    valid: torch.Tensor  # B, T bool
    stereo: StereoMemory | None = None  # the temporal-stereo branch's previous frame (None: no stereo branch)

    def __post_init__(self) -> None:
        if self.maps.dim() != 5:
            raise ValueError(f"TemporalMemory.maps: expected (B, T, C, rows, cols), got {tuple(self.maps.shape)}")
        b, t = self.maps.shape[:2]
        if t < 1:
            raise ValueError("TemporalMemory needs at least one history frame")
        checks = ((self.global_T_bev, (b, t, 4, 4), torch.float64), (self.timestamps, (b, t), torch.int64),
                  (self.valid, (b, t), torch.bool))
        for name, (tensor, shape, dtype) in zip(_KEYS[1:], checks):
            if tuple(tensor.shape) != shape or tensor.dtype != dtype:
                raise ValueError(f"TemporalMemory.{name}: expected {shape} {dtype}, "
                                 f"got {tuple(tensor.shape)} {tensor.dtype}")
        if self.stereo is not None and self.stereo.batch_size != b:
            raise ValueError(f"TemporalMemory.stereo: {self.stereo.batch_size} slots for a memory of {b}")

    # ------------------------------------------------------------------------------------------- shape
    @property
    def batch_size(self) -> int:
        return int(self.maps.shape[0])

    @property
    def history_frames(self) -> int:
        return int(self.maps.shape[1])

    @property
    def device(self) -> torch.device:
        return self.maps.device

    # ------------------------------------------------------------------------------------- constructors
    @staticmethod
    def filled(bev: torch.Tensor, global_T_bev: torch.Tensor, timestamps: torch.Tensor,
               history_frames: int) -> "TemporalMemory":
        """T copies of the current frame per slot (a start of sequence): bev (B, C, rows, cols), poses (B, 4, 4),
        timestamps (B,)."""
        t = int(history_frames)
        if t < 1:
            raise ValueError(f"history_frames={history_frames}: a memory needs at least one frame")
        b = bev.shape[0]
        # float32 whatever the step's dtype (model.precision.POLICY): a bf16 training step stores float32 maps
        maps = to_float32(bev.detach()).unsqueeze(1).expand(b, t, *bev.shape[1:]).clone()  # B, T, C, rows, cols
        poses = global_T_bev.detach().to(device=bev.device, dtype=torch.float64)  # B, 4, 4
        stamps = timestamps.to(device=bev.device, dtype=torch.int64)  # B
        return TemporalMemory(maps=maps, global_T_bev=poses.unsqueeze(1).expand(b, t, 4, 4).clone(),
                              timestamps=stamps.unsqueeze(1).expand(b, t).clone(),
                              valid=torch.zeros(b, t, dtype=torch.bool, device=bev.device))

    # ----------------------------------------------------------------------------------------- updates
    def reset(self, where: torch.Tensor, bev: torch.Tensor, global_T_bev: torch.Tensor,
              timestamps: torch.Tensor) -> "TemporalMemory":
        """Slots where `where` (B,) bool is true become `filled(...)` from the current frame; others are kept."""
        self._check_frame(bev)
        where = where.to(device=self.device, dtype=torch.bool)  # B
        if not bool(where.any()):
            return self
        fresh = TemporalMemory.filled(bev.to(self.maps.dtype), global_T_bev, timestamps, self.history_frames)
        pick = lambda new, old: torch.where(where.view(-1, *([1] * (old.dim() - 1))), new, old)  # noqa: E731
        return TemporalMemory(maps=pick(fresh.maps, self.maps), global_T_bev=pick(fresh.global_T_bev, self.global_T_bev),
                              timestamps=pick(fresh.timestamps, self.timestamps), valid=pick(fresh.valid, self.valid),
                              stereo=self.stereo)

    def push(self, bev: torch.Tensor, global_T_bev: torch.Tensor, timestamps: torch.Tensor, *,
             aligned_history: torch.Tensor | None = None) -> "TemporalMemory":
        """The memory of the next step: the current frame in front (valid), the oldest entry dropped.

        `aligned_history` (B, T, C, rows, cols): the "recursive" mode (the authors'): store the history already
        aligned to the current frame, with the current pose, instead of the raw maps with their own poses.
        """
        self._check_frame(bev)
        b, t = self.batch_size, self.history_frames
        pose = global_T_bev.detach().to(device=self.device, dtype=torch.float64)  # B, 4, 4
        maps, poses = self.maps, self.global_T_bev
        if aligned_history is not None:
            if tuple(aligned_history.shape) != tuple(maps.shape):
                raise ValueError(f"aligned_history {tuple(aligned_history.shape)}: expected {tuple(maps.shape)}")
            maps = aligned_history.detach().to(maps.dtype)
            poses = pose.unsqueeze(1).expand(b, t, 4, 4)
        new = bev.detach().to(maps.dtype).unsqueeze(1)  # B, 1, C, rows, cols
        stamps = timestamps.to(device=self.device, dtype=torch.int64).view(b, 1)  # B, 1
        return TemporalMemory(
            maps=torch.cat([new, maps[:, :t - 1]], dim=1),  # B, T, C, rows, cols
            global_T_bev=torch.cat([pose.unsqueeze(1), poses[:, :t - 1]], dim=1),  # B, T, 4, 4
            timestamps=torch.cat([stamps, self.timestamps[:, :t - 1]], dim=1),  # B, T
            valid=torch.cat([torch.ones(b, 1, dtype=torch.bool, device=self.device), self.valid[:, :t - 1]], dim=1),
            stereo=self.stereo,
        )

    def select(self, slots: torch.Tensor | slice | list[int]) -> "TemporalMemory":
        """The memory of a subset of batch slots (e.g. `select(slice(0, n))` when an evaluation batch shrinks)."""
        return TemporalMemory(maps=self.maps[slots], global_T_bev=self.global_T_bev[slots],
                              timestamps=self.timestamps[slots], valid=self.valid[slots],
                              stereo=None if self.stereo is None else self.stereo.select(slots))

    def to(self, device: torch.device | str) -> "TemporalMemory":
        return TemporalMemory(**{k: getattr(self, k).to(device) for k in _KEYS},
                              stereo=None if self.stereo is None else self.stereo.to(device))

    def detached(self) -> "TemporalMemory":
        return TemporalMemory(**{k: getattr(self, k).detach() for k in _KEYS},
                              stereo=None if self.stereo is None else self.stereo.detached())

    def with_stereo(self, stereo: StereoMemory | None) -> "TemporalMemory":
        """The same memory with the stereo branch's entry replaced (detached)."""
        return TemporalMemory(**{k: getattr(self, k) for k in _KEYS},
                              stereo=None if stereo is None else stereo.detached())

    def _check_frame(self, bev: torch.Tensor) -> None:
        if tuple(bev.shape) != (self.batch_size, *self.maps.shape[2:]):
            raise ValueError(f"current BEV map {tuple(bev.shape)} does not fit a memory of "
                             f"{tuple(self.maps.shape)} (B, T, C, rows, cols)")

    # ----------------------------------------------------------------------------------- serialisation
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Tensors only (`torch.load(weights_only=True)` reads it back); bitwise the same values. With a stereo entry
        its tensors follow as `stereo.features`, `stereo.pix_T_cam`, ... (a flat dict)."""
        state = {k: getattr(self, k) for k in _KEYS}
        if self.stereo is not None:
            state.update({_STEREO_PREFIX + k: v for k, v in self.stereo.state_dict().items()})
        return state

    @staticmethod
    def from_state_dict(state: dict[str, torch.Tensor]) -> "TemporalMemory":
        stereo_keys = {k for k in state if k.startswith(_STEREO_PREFIX)}
        missing = [k for k in _KEYS if k not in state]
        extra = sorted(set(state) - set(_KEYS) - stereo_keys)
        if missing or extra:
            raise ValueError(f"temporal memory state: missing {missing or 'nothing'}, unexpected {extra or 'nothing'}")
        stereo = None
        if stereo_keys:
            stereo = StereoMemory.from_state_dict({k[len(_STEREO_PREFIX):]: state[k] for k in stereo_keys})
        return TemporalMemory(**{k: state[k] for k in _KEYS}, stereo=stereo)
