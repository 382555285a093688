"""The Ray executor's overhead: one per-object stage on the local executor and on a local Ray, same inputs.

    python benchmarks/bench_executor.py --workspace WS [--stage generate] [--actors 2]

WS is a workspace whose upstream stages are done (a default `pipeline run`; without a params.yaml, --preset's).
The stage runs three times on copies of WS's upstream folders: locally; on Ray, started by the stage as
`pipeline stage` does (`executor.ray_address` null); and on a Ray this script started beforehand (a running
cluster, as with `executor.ray_address: auto`). It prints the wall times, Ray's start-up, and whether the three
stage folders are byte-identical.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

UPSTREAM = {"segment": ("prepare",), "generate": ("prepare", "segment"), "superres": ("generate",)}


def _copy_inputs(ws: Path, dst: Path, stage: str, preset: str) -> None:
    from pipeline.params import resolve_params, write_params

    dst.mkdir(parents=True)
    if (ws / "params.yaml").is_file():
        shutil.copy(ws / "params.yaml", dst / "params.yaml")
    else:  # a benchmarks/run_chain.py workspace keeps its params beside it
        write_params(dst / "params.yaml", resolve_params(preset, []), preset, [])
    for up in UPSTREAM[stage]:
        shutil.copytree(ws / "artifacts" / up, dst / "artifacts" / up)


def _run(root: Path, stage: str, sets: list[str]) -> float:
    from pipeline.params import apply_sets, known_structure, load_params, validate
    from stages.base import Workspace
    from stages.registry import stage_module

    params = validate(apply_sets(load_params(root / "params.yaml"), sets, known=known_structure()))
    started = time.perf_counter()
    stage_module(stage).run(params, Workspace(root))
    return time.perf_counter() - started


def _files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != "run_info.json" and not any(s.startswith(".") for s in p.parts)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, required=True)
    parser.add_argument("--stage", choices=sorted(UPSTREAM), default="generate")
    parser.add_argument("--actors", type=int, default=0, help="executor.actors (0 = one per free CPU)")
    parser.add_argument("--preset", default="default", help="params when WS has no params.yaml")
    args = parser.parse_args()
    on_ray = ["executor.kind=ray", f"executor.actors={args.actors}"]
    out: dict[str, object] = {"stage": args.stage, "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        roots = {name: Path(tmp) / name for name in ("local", "ray_started_by_stage", "ray_running")}
        for root in roots.values():
            _copy_inputs(args.workspace, root, args.stage, args.preset)
        out["local_s"] = round(_run(roots["local"], args.stage, []), 2)
        out["ray_started_by_stage_s"] = round(_run(roots["ray_started_by_stage"], args.stage, on_ray), 2)
        import ray

        os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
        started = time.perf_counter()
        ray.init(include_dashboard=False, logging_level="WARNING")
        out["ray_start_s"] = round(time.perf_counter() - started, 2)
        out["ray_running_s"] = round(_run(roots["ray_running"], args.stage, on_ray), 2)
        ray.shutdown()
        reference = _files(roots["local"] / "artifacts" / args.stage)
        out["objects"] = len(list((roots["local"] / "artifacts" / args.stage).glob("*/*.npz")))
        out["byte_identical"] = all(_files(root / "artifacts" / args.stage) == reference
                                    for root in roots.values())
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
