"""evaluate's pictures and plot tables: the error histogram, the azimuth scatter, pose overlays on test crops, and
the CSVs that DVC's ``plots`` read (artifacts/plots/)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import cv2
import numpy as np

from schemas.evaluate import PredictionRow
from schemas.io import atomic_write_bytes, atomic_write_text
from stages.base import Workspace

__all__ = ["write_pictures"]


def write_pictures(ws: Workspace, out: Path, tests, rows: list[PredictionRow], errors_by_protocol: dict,
                   crops: np.ndarray, camera, overlays: int) -> None:
    """errors.png, azimuth.png and ``overlays`` overlay_<id>.png under ``out``; errors.csv and azimuth.csv under
    artifacts/plots/ (the zero-annotation top-1 of every scored image). ``crops`` (N, S, S, 3) are the crops the
    predictions came from, in the test set's order; ``camera`` their virtual camera."""
    from meshpose.viz import azimuth_scatter_png, draw_pose_axes, error_histogram_png

    plots = ws.root / "artifacts" / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    best = [r for r in rows if r.rank == 0 and r.protocol == "zero_annotation" and not r.aligner]
    true_az = dict(zip(tests.ids, tests.azimuth_deg, strict=True))
    _write_csv(plots / "errors.csv", ["image_id", "error_deg"], [(r.image_id, r.error_deg) for r in best])
    _write_csv(plots / "azimuth.csv", ["true_azimuth_deg", "predicted_azimuth_deg"],
               [(true_az[r.image_id], r.azimuth_deg) for r in best])
    if errors_by_protocol:
        error_histogram_png(errors_by_protocol, out / "errors.png")
    if best:
        azimuth_scatter_png([true_az[r.image_id] for r in best], [r.azimuth_deg for r in best],
                            out / "azimuth.png", "zero-annotation")
    index = {image_id: i for i, image_id in enumerate(tests.ids)}
    for r in best[:overlays]:
        drawn = draw_pose_axes(crops[index[r.image_id]], np.reshape(r.rotation, (3, 3)), camera.distance,
                               camera.focal_px, camera.principal)
        cv2.putText(drawn, f"{r.error_deg:.0f} deg", (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        ok, data = cv2.imencode(".png", cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR))
        if ok:
            atomic_write_bytes(out / f"overlay_{r.image_id}.png", data.tobytes())


def _write_csv(path: Path, header: list[str], rows) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())
