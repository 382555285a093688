"""The views a mesh trains on, with their rotations: nominal (P_y = I) or on train's calibrated orbit."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from schemas.parquet import read_rows
from schemas.train import CalibrationRow, ViewCheckRow
from stages.base import ConfigError, Workspace
from stages.catalog.images import resized_photo
from stages.catalog.views import ViewSet

__all__ = ['stack_views', 'input_camera_rotation', 'calibration', 'view_checks', 'view_check_rows']


def input_camera_rotation(calibrated: CalibrationRow | None) -> np.ndarray:
    """(1, 3, 3) float64 the rotation of a view set's input camera in its instance frame: on train's calibrated
    orbit (Δaz = Δel = 0 at the calibrated elevation and roll), or the nominal LookAt(0, 0) without calibration."""
    from meshpose.geometry.views import nominal_view_rotmat
    from meshpose.model.orbit_calibration import orbit_rotations

    if calibrated is None:
        return np.asarray(nominal_view_rotmat(0.0, 0.0), np.float64)[None]
    return orbit_rotations(np.zeros((1, 2)), calibrated.elevation_deg, calibrated.theta_deg).numpy()


def stack_views(ws: Workspace, sets: list[ViewSet], calibrated: dict[str, CalibrationRow] | None = None,
                frame_change: Callable[[int], np.ndarray] | None = None,
                checks: tuple[str, dict[tuple[str, int], ViewCheckRow]] | None = None,
                photos: dict[str, np.ndarray] | None = None):
    """All views of ``sets`` with their training rotations, concatenated.

    Without ``calibrated`` a view's rotation is the nominal LookAt(Δaz, Δel) (the paper's P_y = I). With it, the
    true orbit ``R(Δaz, e₀+Δel, θ₀)`` in the upright instance frame and the images zoomed by 1/scale
    (meshpose.model.orbit_calibration). ``checks`` = (mode, train's verdicts) applies train's view check: a
    flagged view is left out ('drop') or turned to its front/back twin ('twin'). ``frame_change(i)`` optionally
    maps set i's frame to another frame (merge: R_category_from_i; rotations become P·Rᵀ). ``photos``
    ({object id: (S', S', 3) uint8}, stages.catalog.images.input_photos) adds each set's input photo as one more
    view, last in its set, resized to the views' size, at the input camera's own pose (Δaz = Δel = 0 on the same
    orbit), zoomed like its views.
    Returns images (N, S, S, 3) uint8, set ids (N,) int64 (position in ``sets``), rotations (N, 3, 3) float32, and
    each view's azimuth change from its set's input camera (N,) float64 degrees (the generator's Δaz; 0 for the
    photo), which ``train.far_view_weight`` weighs the views by.
    """
    from meshpose.model.merge import compose_view_rotations
    from meshpose.model.orbit_calibration import orbit_rotations, rescale_views
    from meshpose.model.view_check import twin_rotations

    images, ids, rotations, azimuths = [], [], [], []
    for i, vs in enumerate(sets):
        views = vs.images(ws)
        photo = None if photos is None else resized_photo(photos[vs.object_id], views.shape[1])[None]
        daz = vs.delta_azimuths_deg
        if calibrated is None:
            R = vs.nominal_rotations
            R_input = input_camera_rotation(None)
        else:
            c = calibrated[vs.object_id]
            R = orbit_rotations(vs.deltas_deg, c.elevation_deg, c.theta_deg).numpy()
            R_input = input_camera_rotation(c)
            views = rescale_views(views, c.scale)
            photo = None if photo is None else rescale_views(photo, c.scale)
        if checks is not None:
            mode, verdicts = checks
            flagged = np.array([verdicts[(vs.object_id, r.view_index)].flagged for r in vs.rows], bool)
            if mode == "twin":
                R = np.where(flagged[:, None, None], twin_rotations(R).numpy(), R)
            else:
                views, R, daz = views[~flagged], R[~flagged], daz[~flagged]
        if photo is not None:
            views, R, daz = np.concatenate([views, photo]), np.concatenate([R, R_input]), np.append(daz, 0.0)
        if frame_change is not None:
            R = compose_view_rotations(R, frame_change(i))
        images.append(views)
        ids.append(np.full(len(views), i, np.int64))
        rotations.append(R)
        azimuths.append(daz)
    if not images:
        raise ConfigError("no view sets to train on")
    return (np.concatenate(images), np.concatenate(ids), np.concatenate(rotations).astype(np.float32),
            np.concatenate(azimuths))


def calibration(ws: Workspace) -> dict[str, CalibrationRow] | None:
    """train's silhouette calibration of each view set, or None when train.orbit_calibration was off."""
    path = ws.stage_dir("train") / "calibration.parquet"
    rows = read_rows(path, CalibrationRow) if path.exists() else []
    return {r.object_id: r for r in rows} or None


def view_check_rows(sets: list[ViewSet], scores: np.ndarray, flags: np.ndarray) -> list[ViewCheckRow]:
    """train's view-check verdicts as rows, in :func:`stack_views` order (scores (N, 2) [own, twin], flags (N,))."""
    keys = [(vs.object_id, r.view_index) for vs in sets for r in vs.rows]
    if len(keys) != len(flags):
        raise ValueError(f"{len(flags)} view-check verdicts for {len(keys)} views")
    return [ViewCheckRow(object_id=oid, view_index=v, own_score=float(o), twin_score=float(t), flagged=bool(f))
            for (oid, v), (o, t), f in zip(keys, scores, flags, strict=True)]


def view_checks(ws: Workspace) -> dict[tuple[str, int], ViewCheckRow] | None:
    """train's view-check verdicts {(object id, view index): row}, or None when train.view_check was none."""
    path = ws.stage_dir("train") / "view_checks.parquet"
    rows = read_rows(path, ViewCheckRow) if path.exists() else []
    return {(r.object_id, r.view_index): r for r in rows} or None
