"""Facts about the nuScenes dataset shipped as package data (official split lists, eval constants, real rigs)."""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any


@lru_cache(maxsize=None)
def load_resource_json(name: str) -> Any:
    """Load `polarbevdet/resources/<name>` (e.g. 'splits.json', 'detection_cvpr_2019.json')."""
    return json.loads(resources.files(__name__).joinpath(name).read_text(encoding="utf-8"))
