"""`polarbev make-synthetic`: write a synthetic nuScenes-format dataroot (library: polarbevdet.synthetic)."""

from __future__ import annotations

from typing import Optional

import typer


def register(app: typer.Typer) -> None:
    @app.command("make-synthetic")
    def make_synthetic(
        out: str = typer.Option(..., "--out", metavar="DIR",
                                help="Folder to write: new, empty, or an earlier polarbev output (an earlier "
                                     "synthetic dataroot), which is replaced as a whole."),
        seed: Optional[str] = typer.Option(None, "--seed", metavar="N", help="Master seed (default 0)."),
        scenes: Optional[str] = typer.Option(None, "--scenes", metavar="N", help="Number of scenes (default 4)."),
        samples_per_scene: Optional[str] = typer.Option(
            None, "--samples-per-scene", metavar="N", help="Key frames per scene at 2 Hz (default 10)."),
        objects_per_scene: Optional[str] = typer.Option(
            None, "--objects-per-scene", metavar="N", help="Objects placed per scene (default 80)."),
        resolution: Optional[str] = typer.Option(
            None, "--resolution", metavar="WxH",
            help="Image size of the rig's first camera (the others scaled alike); intrinsics are scaled to it "
                 "(default: the rig's, 800x450 for nuscenes, 480x320 for waymo5)."),
        rig: Optional[str] = typer.Option(
            None, "--rig", metavar="NAME",
            help="Camera rig: nuscenes (default: the two nuScenes vehicles), waymo5 (a Waymo-like five-camera "
                 "front/side rig), front3 (the three nuScenes front cameras), or a rig file FILE.json "
                 "(docs/synthetic.md)."),
        tables_only: bool = typer.Option(
            False, "--tables-only", help="Write the tables only (no images / LiDAR files; analytic point counts)."),
        version: Optional[str] = typer.Option(
            None, "--version", metavar="NAME", help="Version folder name (default v1.0-synth)."),
        workers: Optional[str] = typer.Option(
            None, "--workers", metavar="N", help="Worker processes, 0 = in-process (default one per core)."),
        lidar_azimuth_steps: Optional[str] = typer.Option(
            None, "--lidar-azimuth-steps", metavar="N", help="LiDAR firings per turn and beam (default 1084)."),
        jpeg_quality: Optional[str] = typer.Option(
            None, "--jpeg-quality", metavar="N", help="JPEG quality, 1-100 (default 88)."),
    ) -> None:
        """Generate a synthetic nuScenes dataroot that nuscenes-devkit loads (the rig's cameras, LIDAR_TOP, 13 tables)."""
        from rich.console import Console

        from polarbevdet.synthetic import SyntheticConfig, make_synthetic as run
        from polarbevdet.utils.outdir import check_out_dir

        check_out_dir(out)  # a bad --out fails before any option is parsed or anything rendered
        # the library parses the option text (utils.typed_config) and checks the ranges (synthetic.config.INT_RANGES)
        config = SyntheticConfig(tables_only=tables_only).with_options({
            "seed": seed, "scenes": scenes, "samples_per_scene": samples_per_scene,
            "objects_per_scene": objects_per_scene, "workers": workers, "lidar_azimuth_steps": lidar_azimuth_steps,
            "jpeg_quality": jpeg_quality, "resolution": resolution, "version": version, "rig": rig})
        summary = run(out, config, progress=True)
        console = Console(highlight=False, soft_wrap=True)
        kind = "tables only" if config.tables_only else f"{summary['images']} images + LiDAR"
        if config.rig != "nuscenes":
            kind += f", rig {config.rig}"
        console.print(f"wrote {summary['out_dir']} ({config.version}): {summary['scenes']} scenes, "
                      f"{summary['samples']} samples (train {summary['splits']['train']}, val {summary['splits']['val']}"
                      f" scenes), {summary['annotations']} annotations of {summary['instances']} objects, {kind}")
        per_class = ", ".join(f"{k} {v}" for k, v in summary["boxes_per_class"].items())
        console.print(f"boxes: {per_class}")
        console.print(f"rate: {summary['samples_per_second']:.2f} samples/s ({summary['seconds']:.1f} s, "
                      f"{summary['workers'] or 'no'} worker processes)")
