"""How far each instance mesh's merge alignment is from the truth, about the up axis (diagnostic; reads ground truth).

    python benchmarks/bench_merge_alignment.py WORKSPACE [WORKSPACE ...]   # after merge has run there

An instance frame is upright with its azimuth 0 at the input camera (orbit calibration), so the true
R_category_from_instance of instance i is the turn about up by a_i − a_anchor (a: the input camera's true azimuth).
Prints, per instance, the alignment's azimuth error in degrees (its yaw against that turn, wrapped to ±180) and
counts the front/back flips (|error| > 150°) and the other misses (30–150°). The anchor's own error is 0.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from schemas.merge import AlignmentRow
from schemas.parquet import read_rows
from schemas.prepare import GtPoseRow


def azimuth_errors_deg(workspace: Path) -> tuple[str, dict[str, float]]:
    """(anchor object id, {object id: azimuth error of its alignment, degrees in [−180, 180)})."""
    alignments = read_rows(workspace / "artifacts/merge/alignments.parquet", AlignmentRow)
    truth = {r.image_id: r.azimuth_deg for r in read_rows(workspace / "artifacts/prepare/hidden/gt_poses.parquet",
                                                             GtPoseRow)}
    anchor_index = json.loads((workspace / "artifacts/merge/manifest.json").read_text())["counts"]["anchor"]
    anchor = next(r.object_id for r in alignments if r.mesh_index == anchor_index)
    errors = {}
    for row in alignments:
        R = np.reshape(row.rotation, (3, 3))
        yaw = np.degrees(np.arctan2(R[1, 0], R[0, 0]))
        errors[row.object_id] = float((yaw - (truth[row.object_id] - truth[anchor]) + 180.0) % 360.0 - 180.0)
    return anchor, errors


def main() -> None:
    for arg in sys.argv[1:]:
        anchor, errors = azimuth_errors_deg(Path(arg))
        e = np.abs([v for k, v in errors.items() if k != anchor])
        print(f"{arg}: anchor {anchor}; flips (>150°) {int((e > 150).sum())}/{len(e)}, "
              f"30–150° {int(((e > 30) & (e <= 150)).sum())}/{len(e)}")
        print("  " + ", ".join(f"{k} {v:+.0f}" for k, v in errors.items()))


if __name__ == "__main__":
    main()
