"""`polarbev prepare-data`: nuScenes tables -> versioned info files + summary (written by the data layer)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    @app.command("prepare-data")
    def prepare_data() -> None:
        """(being implemented)"""
        raise NotImplementedError
