"""Generated (or super-resolved) view sets: generate's and superres's view tables."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from schemas.generate import VIEWS_NPZ, ViewRow
from schemas.npz import read_npz
from schemas.parquet import read_rows
from stages.base import Workspace

__all__ = ['ViewSet', 'view_sets']


@dataclass(frozen=True)
class ViewSet:
    """One object's generated (or super-resolved) views: its rows in view order."""

    object_id: str
    rows: tuple[ViewRow, ...]

    @property
    def deltas_deg(self) -> np.ndarray:
        """(M, 2) float64 requested [Δaz, Δel] degrees, view order."""
        return np.array([[r.delta_azimuth_deg, r.delta_elevation_deg] for r in self.rows], np.float64).reshape(-1, 2)

    @property
    def delta_azimuths_deg(self) -> np.ndarray:
        """(M,) float64 requested Δaz degrees, view order: each view's azimuth change from the input camera."""
        return self.deltas_deg[:, 0]

    @property
    def nominal_rotations(self) -> np.ndarray:
        """(M, 3, 3) float64 the paper's P_m = LookAt(Δaz, Δel) (P_y = I), instance frame → camera."""
        return np.stack([np.reshape(r.nominal_rotation, (3, 3)) for r in self.rows])

    def images(self, ws: Workspace) -> np.ndarray:
        """(M, S, S, 3) uint8 RGB views on white, view order."""
        return read_npz(ws.resolve(self.rows[0].path), VIEWS_NPZ)["images"][[r.view_index for r in self.rows]]


def view_sets(ws: Workspace, stage: str = "superres") -> dict[str, ViewSet]:
    """{object id: its view set} from ``artifacts/<stage>/views.parquet`` (generate or superres), ids sorted."""
    by_object: dict[str, list[ViewRow]] = {}
    for r in read_rows(ws.stage_dir(stage) / "views.parquet", ViewRow):
        by_object.setdefault(r.object_id, []).append(r)
    return {oid: ViewSet(oid, tuple(sorted(rows, key=lambda r: r.view_index))) for oid, rows in
            sorted(by_object.items())}
