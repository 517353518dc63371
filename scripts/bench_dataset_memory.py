"""Peak memory of a training dataset over a trainval-sized info file: the lazy `DetectionDataset` (records built per
item from the memory-mapped info file) against the baseline of materialising every record up front (what the
dataset did before: `list(samples)`).

    python scripts/bench_dataset_memory.py [--root /tmp/polarbev-bench-dataset] [--scenes 700] [--samples-per-scene 40]

1. Makes (or reuses) a tables-only synthetic dataroot of ~trainval size (700 scenes x 40 key frames = 28 000 samples,
   ~1.1 M annotations; the dataset never opens a sensor file when it is built) and its info file of all scenes.
2. Each variant runs in a fresh process: load the info file, build the dataset (or the list of records), touch the
   data a training start touches (length, a temporal model's sequence plan), and report the growth of the resident
   set (VmHWM after - VmRSS before, KiB from /proc/self/status) and the seconds.
The last line is `peak_mib_lazy=X peak_mib_materialised=Y ratio=Z`.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CODE = r"""
import json, sys, time
from pathlib import Path

def status(key):
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
from polarbevdet.data.infofiles.infos import load_infos
from polarbevdet.data.loading.dataset import DetectionDataset
from polarbevdet.data.loading.sequence_sampler import SequenceBatchSampler
from polarbevdet.model.presets import get_preset
cfg = get_preset("tiny-temporal-polar")
mode, infos, root = sys.argv[1], sys.argv[2], sys.argv[3]
Path("/proc/self/clear_refs").write_text("5")  # reset the high-water mark
before = status("VmRSS")
t0 = time.perf_counter()
records = load_infos(infos)
samples = list(records) if mode == "materialised" else records
ds = DetectionDataset(samples, dataroot=root, cfg=cfg, train=True)
plan = SequenceBatchSampler(ds.samples, batch_size=8, train=True, epochs=1).batches_per_epoch
print(json.dumps({"mode": mode, "samples": len(ds), "batches": plan, "seconds": time.perf_counter() - t0,
                  "peak_mib": (status("VmHWM") - before) / 1024}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=Path("/tmp/polarbev-bench-dataset"))
    ap.add_argument("--scenes", type=int, default=700)
    ap.add_argument("--samples-per-scene", type=int, default=40)
    args = ap.parse_args()
    root, infos = args.root / "root", args.root / "infos"
    if not (infos / "infos_all.npz").is_file():
        from polarbevdet.data.infofiles.prepare import prepare_data
        from polarbevdet.synthetic import SyntheticConfig, make_synthetic

        make_synthetic(root, SyntheticConfig(seed=0, scenes=args.scenes, samples_per_scene=args.samples_per_scene,
                                             tables_only=True, workers=-1), progress=True)
        scenes = [s["name"] for s in json.loads((root / "v1.0-synth" / "scene.json").read_text())]
        split = args.root / "all.json"
        split.write_text(json.dumps({"all": scenes}))
        prepare_data(root, "v1.0-synth", infos, split_file=split, tables_only=True)
    rows = []
    for mode in ("lazy", "materialised"):
        p = subprocess.run([sys.executable, "-c", CODE, mode, str(infos / "infos_all.npz"), str(root)],
                           capture_output=True, text=True, check=True)
        rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
    print(f"{'dataset':<16}{'samples':>9}{'peak MiB':>10}{'seconds':>9}")
    for r in rows:
        print(f"{r['mode']:<16}{r['samples']:>9}{r['peak_mib']:>10.0f}{r['seconds']:>9.2f}")
    lazy, full = rows
    print(f"peak_mib_lazy={lazy['peak_mib']:.0f} peak_mib_materialised={full['peak_mib']:.0f} "
          f"ratio={full['peak_mib'] / max(1e-9, lazy['peak_mib']):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
