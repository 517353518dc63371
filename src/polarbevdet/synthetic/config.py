"""Configuration of the synthetic nuScenes-format generator (`polarbev make-synthetic`)."""

from __future__ import annotations

import re
from dataclasses import dataclass, fields, replace
from typing import Callable, Mapping

from polarbevdet.errors import UserError
from polarbevdet.utils import typed_config

# The one source of the integer ranges: field -> (lowest, highest, note), checked by `validated` for the library
# and the command line alike.
INT_RANGES: dict[str, tuple[int, int, str]] = {
    "seed": (0, 2**31 - 1, ""), "scenes": (1, 100_000, ""), "samples_per_scene": (1, 1000, ""),
    "objects_per_scene": (0, 500, ""), "workers": (-1, 64, " (-1 = one per core, 0 = in-process)"),
    "jpeg_quality": (1, 100, ""), "lidar_azimuth_steps": (64, 8192, ""),
}


@dataclass(frozen=True)
class SyntheticConfig:
    """What to generate. Every field is validated by `validated()`; the output is a pure function of it.

    seed:               master seed; the same config gives byte-identical output.
    scenes:             number of scenes (`synth-0000`, ...), each ~`samples_per_scene / 2` seconds long.
    samples_per_scene:  key frames per scene at 2 Hz (nuScenes: ~40).
    objects_per_scene:  object instances placed along each scene's road (incl. a few non-detection objects).
    resolution:         (width, height) of the rendered image of the rig's first camera (the others are scaled by
                        the same factors per axis); intrinsics are the rig's scaled to it. None: the rig's default
                        (nuscenes: 800x450); `validated()` fills it in.
    tables_only:        write the 13 tables (sample_data records included) but no image / LiDAR files;
                        num_lidar_pts and visibility are then analytic estimates (no ray casting).
    version:            name of the version folder (the `version` argument of NuScenes()).
    val_fraction:       fraction of scenes (the last ones) in the `val` split; at least one when scenes >= 2.
    workers:            worker processes (0 = in-process, -1 = one per core, in-process for small jobs);
                        the output does not depend on it.
    jpeg_quality:       Pillow JPEG quality of the camera images.
    lidar_azimuth_steps: LiDAR firings per revolution and beam (real HDL-32E in nuScenes: 1084).
    lidar_max_range:    metres; returns farther away are dropped.
    annotation_range:   metres from the ego (xy) within which objects are annotated in a key frame.
    rig:                the camera rig: a bundled one (`camera_rig.BUNDLED_RIGS`: nuscenes, waymo5, front3) or a rig
                        file FILE.json (`synthetic.camera_rig`).
    """

    seed: int = 0
    scenes: int = 4
    samples_per_scene: int = 10
    objects_per_scene: int = 80
    resolution: tuple[int, int] | None = None
    tables_only: bool = False
    version: str = "v1.0-synth"
    val_fraction: float = 0.25
    workers: int = -1
    jpeg_quality: int = 88
    lidar_azimuth_steps: int = 1084
    lidar_max_range: float = 80.0
    annotation_range: float = 80.0
    rig: str = "nuscenes"

    def validated(self, *, label: Callable[[str], str] | None = None) -> "SyntheticConfig":
        """Check every field; raise a one-line `UserError` naming the first bad one (as `label(field)` when given,
        e.g. the command-line option). Returns the config with `resolution` filled in (the rig's default)."""
        def bad(name: str, expected: str) -> UserError:
            if label is not None:
                return UserError(f"{label(name)} {getattr(self, name)!r}: expected {expected}")
            return UserError(f"synthetic config: {name}={getattr(self, name)!r}, expected {expected}")

        for name, (lo, hi, note) in INT_RANGES.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool):
                raise bad(name, "an integer")
            if not lo <= value <= hi:
                raise bad(name, f"an integer in [{lo}, {hi}]{note}")
        from polarbevdet.synthetic.camera_rig import load_rig

        if not isinstance(self.rig, str) or not self.rig:
            raise bad("rig", "a bundled rig name or a rig file FILE.json")
        rig = load_rig(self.rig)  # a one-line error naming the rig file and field
        res = self.resolution if self.resolution is not None else rig.resolution
        if (not isinstance(res, tuple) or len(res) != 2 or not all(isinstance(v, int) for v in res)
                or not (16 <= res[0] <= 4000 and 16 <= res[1] <= 4000)):
            raise bad("resolution", "(width, height) with 16 <= each <= 4000")
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", str(self.version)) or self.version in (".", ".."):
            raise bad("version", "a folder name of letters, digits, '.', '_' or '-' such as v1.0-synth")
        if not 0.0 <= float(self.val_fraction) < 1.0:
            raise bad("val_fraction", "a number in [0, 1)")
        if not 10.0 <= float(self.lidar_max_range) <= 250.0:
            raise bad("lidar_max_range", "metres in [10, 250]")
        if not 10.0 <= float(self.annotation_range) <= 250.0:
            raise bad("annotation_range", "metres in [10, 250]")
        if min(min(size) for size in rig.image_sizes(res).values()) < 8:
            raise bad("resolution", f"a size at which every camera of rig {rig.name} is at least 8 pixels wide and high")
        return self if res == self.resolution else replace(self, resolution=res)

    def with_overrides(self, **changes: object) -> "SyntheticConfig":
        known = {f.name for f in fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise UserError(f"synthetic config: unknown field(s) {', '.join(unknown)}")
        return replace(self, **changes).validated()  # type: ignore[arg-type]

    def with_options(self, options: Mapping[str, str | None]) -> "SyntheticConfig":
        """This config with command-line option values (text; None = not given) parsed to each field's type by
        `utils.typed_config` and checked by `validated` (the one source of the ranges); messages name the option
        (`--samples-per-scene`)."""
        label = lambda name: "--" + name.replace("_", "-")  # noqa: E731
        known = {f.name for f in fields(self)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise UserError(f"synthetic config: unknown field(s) {', '.join(unknown)}")
        hints = typed_config.field_types(SyntheticConfig)
        changes: dict[str, object] = {}
        for name, text in options.items():
            if text is None:
                continue
            if name == "resolution":
                changes[name] = parse_resolution(text)
            else:
                changes[name] = typed_config.parse_value(hints[name], text, label(name))
        return replace(self, **changes).validated(label=label)  # type: ignore[arg-type]


def parse_resolution(text: str) -> tuple[int, int]:
    """'800x450' -> (800, 450); anything else is a one-line UserError."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m:
        raise UserError(f"--resolution {text!r}: expected WIDTHxHEIGHT, e.g. 800x450")
    w, h = int(m.group(1)), int(m.group(2))
    if not (16 <= w <= 4000 and 16 <= h <= 4000):
        raise UserError(f"--resolution {text!r}: width and height must be in [16, 4000]")
    return w, h
