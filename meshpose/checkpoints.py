"""Model checkpoints on disk: a state dict plus a JSON text of what rebuilds the model, written atomically and read
with ``torch.load(weights_only=True)`` (no pickled code runs). The encoder (``meshpose.inference.model``) and the
supervised classifier (``meshpose.model.supervised``) are stored this way."""

from __future__ import annotations

import io
from pathlib import Path

import torch

from schemas.io import atomic_write_bytes
from schemas.parquet import ArtifactError

__all__ = ["write_checkpoint", "read_checkpoint"]


def write_checkpoint(path: Path, module: torch.nn.Module, settings_json: str) -> None:
    """``{"state_dict", "settings_json"}`` to ``path`` (byte-identical for equal inputs)."""
    state = {k: v.detach().cpu() for k, v in module.state_dict().items()}
    buffer = io.BytesIO()  # not the temp path: torch.save records the file name, which would make bytes differ
    torch.save({"state_dict": state, "settings_json": settings_json}, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def read_checkpoint(path: Path, what: str) -> tuple[dict, str]:
    """(state dict, settings JSON text) of a checkpoint; ArtifactError names the file when it is missing or not
    a ``what`` checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: missing {what} checkpoint")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        return blob["state_dict"], blob["settings_json"]
    except Exception as exc:
        raise ArtifactError(f"{path}: not a valid {what} checkpoint ({exc})") from exc
