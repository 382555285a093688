"""Where the front/back flips are: each protocol's half-turn errors by the end of the object a photo shows.

    python benchmarks/bench_front_back.py WORKSPACE [WORKSPACE ...]    # workspaces evaluate has run in

For every evaluated workspace and protocol, the test photos are sorted by the true azimuth: *front* within 45° of
0° (PASCAL3D+: the camera faces the object's front, −y), *back* within 45° of 180°, *side* otherwise; a flip is a
top-1 error above 150°. Zero-annotation is put in the object frame by the least-squares alignment of all its
images (``meshpose.metrics.oracle_alignment``: the learned frame's own consistency, no aligner's luck), the upper
bound is scored as it is. A diagnostic of the benchmark (it reads the hidden truth), never a reported result.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from meshpose.geometry.pose import rotmat_to_pascal_pose
from meshpose.metrics import oracle_alignment, rotation_errors_deg
from schemas.evaluate import PredictionRow
from schemas.parquet import read_rows
from schemas.prepare import GtPoseRow

FLIP_DEG = 150.0
ENDS = ("front", "back", "side")


def end_of(azimuth_deg: float) -> str:
    """'front', 'back' or 'side': which end of the object a camera at this PASCAL3D+ azimuth (degrees) faces."""
    a = azimuth_deg % 360.0
    return "front" if a < 45.0 or a > 315.0 else ("back" if 135.0 < a < 225.0 else "side")


def end_seen(rotation) -> str:
    """:func:`end_of` the azimuth of a (3, 3) object → camera rotation."""
    return end_of(float(np.degrees(rotmat_to_pascal_pose(rotation)[0])))


def flips_by_end(workspace: Path, protocol: str) -> dict[str, tuple[int, int]] | None:
    """{end: (flips, photos)} of one protocol's top-1 predictions in ``workspace``; None if it has none."""
    rows = [r for r in read_rows(workspace / "artifacts" / "evaluate" / "predictions.parquet", PredictionRow)
            if r.protocol == protocol and r.rank == 0]
    if not rows:
        return None
    truth = {g.image_id: g for g in read_rows(workspace / "artifacts" / "prepare" / "hidden" / "gt_poses.parquet",
                                              GtPoseRow)}
    R_pred = np.stack([np.reshape(r.rotation, (3, 3)) for r in rows])
    R_gt = np.stack([np.reshape(truth[r.image_id].rotation, (3, 3)) for r in rows])
    if protocol == "zero_annotation":
        R_pred = R_pred @ oracle_alignment(R_pred, R_gt)
    errors = rotation_errors_deg(R_pred, R_gt)
    ends = [end_seen(R) for R in R_gt]
    return {end: (sum(1 for e, x in zip(ends, errors, strict=True) if e == end and x > FLIP_DEG), ends.count(end))
            for end in ENDS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspaces", nargs="+", type=Path)
    args = ap.parse_args()
    totals = {p: dict.fromkeys(ENDS, (0, 0)) for p in ("zero_annotation", "upper_bound")}
    print("| workspace | protocol | " + " | ".join(f"{end} flips" for end in ENDS) + " |")
    print("|---|---|" + "---|" * len(ENDS))
    for ws in args.workspaces:
        for protocol in totals:
            counts = flips_by_end(ws, protocol)
            if counts is None:
                continue
            for end, (f, n) in counts.items():
                totals[protocol][end] = (totals[protocol][end][0] + f, totals[protocol][end][1] + n)
            print(f"| {ws.name} | {protocol} | " + " | ".join(f"{f} / {n}" for f, n in counts.values()) + " |")
    for protocol, counts in totals.items():
        print(f"| all | {protocol} | " + " | ".join(f"{f} / {n} ({f / max(n, 1):.2f})" for f, n in counts.values())
              + " |")


if __name__ == "__main__":
    main()
