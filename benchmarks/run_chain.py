"""Run the stage chain directly (no DVC) in a scratch workspace and print metrics and timings.

    python benchmarks/run_chain.py --workspace /tmp/ws --preset default --set train.epochs=4 [--from train]

Development and benchmark helper: the same stage code `pipeline run` calls, minus DVC's bookkeeping.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from pipeline.params import resolve_params  # noqa: E402
from stages.base import STAGE_NAMES, Workspace  # noqa: E402
from stages.registry import stage_module  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workspace", required=True)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--set", action="append", default=[], dest="sets")
    ap.add_argument("--from", dest="start", default="prepare", choices=STAGE_NAMES)
    ap.add_argument("--to", dest="stop", default="evaluate", choices=STAGE_NAMES)
    args = ap.parse_args()
    params = resolve_params(args.preset, args.sets)
    ws = Workspace(Path(args.workspace))
    ws.root.mkdir(parents=True, exist_ok=True)
    names = STAGE_NAMES[STAGE_NAMES.index(args.start):STAGE_NAMES.index(args.stop) + 1]
    timings = {}
    for name in names:
        t = time.time()
        manifest = stage_module(name).run(params, ws)
        timings[name] = round(time.time() - t, 1)
        print(f"{name}: {manifest.counts} ({timings[name]} s)", flush=True)
    print(json.dumps(timings))
    metrics = ws.root / "artifacts" / "metrics.json"
    if "evaluate" in names and metrics.exists():
        from pipeline.inspection import headline_lines

        print("\n".join(headline_lines(ws.root)))


if __name__ == "__main__":
    main()
