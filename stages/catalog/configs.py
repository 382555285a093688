"""The resolved configs stages ran with, as their manifests recorded them."""

from __future__ import annotations

import json
from typing import Any

from schemas.parquet import ArtifactError
from stages.base import Workspace

__all__ = ['stage_config']


def stage_config(ws: Workspace, stage: str) -> dict[str, Any]:
    """The resolved config a stage ran with, as its manifest recorded it (e.g. upper_bound reads superres's)."""
    path = ws.stage_dir(stage) / "manifest.json"
    try:
        return json.loads(path.read_text())["config"]
    except (OSError, ValueError, KeyError) as exc:
        raise ArtifactError(f"{path}: cannot read the stage's config ({exc}); run stage '{stage}' first") from None
