"""NPZ codec: declared keys, shapes and dtypes, checked on write and on load; never pickles."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from schemas.io import ArtifactError, atomic_path

__all__ = ["ArraySpec", "NpzSpec", "write_npz", "read_npz"]


@dataclass(frozen=True)
class ArraySpec:
    """One array: ``shape`` uses ``None`` for a free dimension and a string for a named one that must agree
    across arrays of the same file (e.g. "K" for the vertex count)."""

    dtype: str
    shape: tuple[int | str | None, ...]
    description: str = ""


@dataclass(frozen=True)
class NpzSpec:
    name: str
    arrays: dict[str, ArraySpec]

    def check(self, arrays: dict[str, np.ndarray], where: str) -> None:
        missing = set(self.arrays) - set(arrays)
        extra = set(arrays) - set(self.arrays)
        if missing or extra:
            raise ArtifactError(f"{where}: {self.name} keys mismatch: missing {sorted(missing)}, "
                                f"unexpected {sorted(extra)}")
        dims: dict[str, int] = {}
        for key, spec in self.arrays.items():
            arr = arrays[key]
            if arr.dtype != np.dtype(spec.dtype):
                raise ArtifactError(f"{where}: '{key}' has dtype {arr.dtype}, expected {spec.dtype}")
            if arr.ndim != len(spec.shape):
                raise ArtifactError(f"{where}: '{key}' has shape {arr.shape}, expected rank {len(spec.shape)} "
                                    f"{spec.shape}")
            for axis, (size, want) in enumerate(zip(arr.shape, spec.shape, strict=True)):
                if isinstance(want, int) and size != want:
                    raise ArtifactError(f"{where}: '{key}' axis {axis} is {size}, expected {want}")
                if isinstance(want, str):
                    if dims.setdefault(want, size) != size:
                        raise ArtifactError(f"{where}: '{key}' axis {axis} ({want}) is {size}, "
                                            f"but another array has {want} = {dims[want]}")


def write_npz(path: str | Path, arrays: dict[str, np.ndarray], spec: NpzSpec, compress: bool = True) -> None:
    """Check ``arrays`` against ``spec`` and write them atomically."""
    arrays = {k: np.asarray(v, order="C") for k, v in arrays.items()}  # (ascontiguousarray makes 0-d 1-d)
    spec.check(arrays, str(path))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **arrays)


def read_npz(path: str | Path, spec: NpzSpec) -> dict[str, np.ndarray]:
    """Load every declared array (``allow_pickle=False``) and check it against ``spec``."""
    path = Path(path)
    if not path.is_file():
        raise ArtifactError(f"{path}: missing (expected {spec.name})")
    key = None
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):  # a bare .npy array, not an archive
            raise ValueError(f"not an NPZ archive (np.load gave {type(data).__name__})")
        with data:
            arrays = {}
            for key in data.files:
                arrays[key] = data[key]
                if not isinstance(arrays[key], np.ndarray):  # a zip member that is not .npy data
                    raise ValueError("member is not a .npy array")
    except Exception as exc:  # zipfile/zlib/numpy raise many types for corrupt files (zlib.error, ...)
        where = f" at key '{key}'" if key is not None else ""
        raise ArtifactError(f"{path}: not a readable NPZ file{where} ({type(exc).__name__}: {exc})") from exc
    spec.check(arrays, str(path))
    return arrays
