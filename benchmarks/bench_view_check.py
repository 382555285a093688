"""train's front/back view check against the emulator's hidden truth (diagnostic; reads ground truth).

    python benchmarks/bench_view_check.py WORKSPACE     # after train ran there with train.view_check on

Prints, per kind of view (Janus-flipped, hallucinated unseen side, neither), how many the check flagged, and the
precision of the flags for the views that are wrong (Janus or hallucinated).
"""

import sys
from pathlib import Path

from schemas.generate import TrueViewPoseRow
from schemas.parquet import read_rows
from schemas.train import ViewCheckRow


def main(root: Path) -> None:
    checks = read_rows(root / "artifacts/train/view_checks.parquet", ViewCheckRow)
    if not checks:
        sys.exit(f"{root}: view_checks.parquet is empty (train.view_check was none)")
    truth = {(r.object_id, r.view_index): r
             for r in read_rows(root / "artifacts/generate/hidden/true_view_poses.parquet", TrueViewPoseRow)}
    kinds = {"janus": [], "hallucinated": [], "neither": []}
    for c in checks:
        t = truth[(c.object_id, c.view_index)]
        kinds["janus" if t.janus else "hallucinated" if t.hallucinated else "neither"].append(c.flagged)
    for kind, flags in kinds.items():
        print(f"{kind:12s} views {len(flags):5d}  flagged {sum(flags):4d} ({sum(flags) / max(len(flags), 1):.2f})")
    flagged = sum(sum(f) for f in kinds.values())
    wrong = sum(kinds["janus"]) + sum(kinds["hallucinated"])
    print(f"flags that are Janus or hallucinated views: {wrong}/{flagged} ({wrong / max(flagged, 1):.2f})")


if __name__ == "__main__":
    main(Path(sys.argv[1]))
