"""What the merge's front/back flips cost: redo merge with each flipped alignment turned right by the ground truth
(diagnostic; reads ground truth — never a pipeline stage).

    python benchmarks/bench_oracle_merge.py WORKSPACE [--seed S]   # a workspace merge has run in; then
    python benchmarks/run_chain.py --workspace WORKSPACE ... --from evaluate

Keeps merge's alignments but turns by 180° about up every one whose azimuth is off by more than 90°
(bench_merge_alignment's error), averages the aligned instance features again and fine-tunes the category mesh
on the merged views as merge does, with the default preset's train settings and merge.finetune_epochs (a
workspace trained with other settings is fine-tuned with the defaults). Overwrites the workspace's
artifacts/merge model folder: run it on a copy.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from benchmarks.bench_merge_alignment import azimuth_errors_deg
from meshpose.inference.model import load_encoder, save_category_model
from meshpose.model.alignment import flip_about_up
from meshpose.model.sphere_features import SphereNeighbourTable, aligned_features, unit_rows
from meshpose.model.trainer import TrainConfig, finetune_category_mesh
from pipeline.params import resolve_params
from schemas.merge import AlignmentRow
from schemas.parquet import read_rows
from stages.base import Workspace, section_as
from stages.catalog.models import instance_meshes
from stages.catalog.training_views import calibration, stack_views
from stages.catalog.views import view_sets


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ws = Workspace(Path(args.workspace))
    params = resolve_params("default", [f"base.seed={args.seed}"])
    train_cfg = section_as(params, "train", TrainConfig)
    rows = read_rows(ws.stage_dir("merge") / "alignments.parquet", AlignmentRow)
    _, errors = azimuth_errors_deg(ws.root)
    meshes = instance_meshes(ws)
    R = np.stack([np.reshape(r.rotation, (3, 3)) for r in rows])
    wrong = np.array([abs(errors[r.object_id]) > 90 for r in rows])
    R[wrong] = flip_about_up(R[wrong])
    merged = [r for r in rows if r.merged]
    features = torch.as_tensor(meshes.features, dtype=torch.float32)
    table = SphereNeighbourTable(torch.as_tensor(meshes.vertices, dtype=torch.float32))
    category = unit_rows(sum(aligned_features(table.vertices, features[r.mesh_index], R[r.mesh_index], "idw", 4,
                                              table) for r in merged))
    encoder, settings = load_encoder(meshes.encoder_path)
    sets = view_sets(ws)
    images, _, rotations = stack_views(ws, [sets[r.object_id] for r in merged], calibration(ws),
                                       frame_change=lambda i: R[merged[i].mesh_index])
    config = train_cfg.for_run(args.seed, "cpu", epochs=params["merge"]["finetune_epochs"], view_check="none")
    category, encoder = finetune_category_mesh(images, rotations, category, meshes.vertices, meshes.faces, encoder,
                                               config, "fine-tune category mesh (oracle flips)")
    save_category_model(ws.stage_dir("merge"), encoder, settings.model_copy(update={"frame": "learned"}),
                        meshes.vertices, meshes.faces, category.numpy(), meshes.clutter)
    print(f"turned {int(wrong.sum())} of {len(rows)} alignments; wrote {ws.stage_dir('merge')}")


if __name__ == "__main__":
    main()
