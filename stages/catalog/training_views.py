"""The views a mesh trains on, with their rotations: nominal (P_y = I) or on train's calibrated orbit."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from schemas.parquet import read_rows
from schemas.train import CalibrationRow
from stages.base import ConfigError, Workspace
from stages.catalog.views import ViewSet

__all__ = ['stack_views', 'calibration']


def stack_views(ws: Workspace, sets: list[ViewSet], calibrated: dict[str, CalibrationRow] | None = None,
                frame_change: Callable[[int], np.ndarray] | None = None):
    """All views of ``sets`` with their training rotations, concatenated.

    Without ``calibrated`` a view's rotation is the nominal LookAt(Δaz, Δel) (the paper's P_y = I). With it, the
    true orbit ``R(Δaz, e₀+Δel, θ₀)`` in the upright instance frame and the images zoomed by 1/scale
    (meshpose.model.orbit_calibration). ``frame_change(i)`` optionally maps set i's frame to another frame
    (merge: R_category_from_i; rotations become P·Rᵀ).
    Returns images (N, S, S, 3) uint8, set ids (N,) int64 (position in ``sets``), rotations (N, 3, 3) float32.
    """
    from meshpose.model.merge import compose_view_rotations
    from meshpose.model.orbit_calibration import orbit_rotations, rescale_views

    images, ids, rotations = [], [], []
    for i, vs in enumerate(sets):
        views = vs.images(ws)
        if calibrated is None:
            R = vs.nominal_rotations
        else:
            c = calibrated[vs.object_id]
            R = orbit_rotations(vs.deltas_deg, c.elevation_deg, c.theta_deg).numpy()
            views = rescale_views(views, c.scale)
        if frame_change is not None:
            R = compose_view_rotations(R, frame_change(i))
        images.append(views)
        ids.append(np.full(len(vs.rows), i, np.int64))
        rotations.append(R)
    if not images:
        raise ConfigError("no view sets to train on")
    return np.concatenate(images), np.concatenate(ids), np.concatenate(rotations).astype(np.float32)


def calibration(ws: Workspace) -> dict[str, CalibrationRow] | None:
    """train's silhouette calibration of each view set, or None when train.orbit_calibration was off."""
    path = ws.stage_dir("train") / "calibration.parquet"
    rows = read_rows(path, CalibrationRow) if path.exists() else []
    return {r.object_id: r for r in rows} or None
