"""Field types shared by several tables."""

from __future__ import annotations

from typing import Annotated

from pydantic import AfterValidator, Field

__all__ = ["Rotation9", "ObjectId", "safe_relative_path"]


def _check_rotation(values: list[float]) -> list[float]:
    if len(values) != 9:
        raise ValueError(f"a rotation has 9 floats (row-major 3×3), got {len(values)}")
    return values


def safe_relative_path(value: str) -> str:
    """Paths stored in tables are relative to the workspace and may not escape it."""
    from pathlib import PurePosixPath

    p = PurePosixPath(value)
    if p.is_absolute() or ".." in p.parts or value.startswith("~"):
        raise ValueError(f"path '{value}' must be relative to the workspace and stay inside it")
    return value


Rotation9 = Annotated[list[float], AfterValidator(_check_rotation),
                      Field(description="row-major 3×3 rotation, object/instance frame → camera (PASCAL3D+ rotation)")]
ObjectId = Annotated[str, Field(min_length=1, pattern=r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]*$",
                                description="identifier safe as a file name")]
RelPath = Annotated[str, AfterValidator(safe_relative_path)]
