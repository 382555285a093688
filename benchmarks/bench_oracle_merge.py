"""What the merge's front/back flips cost: redo merge with each flipped alignment turned right by the ground truth
(diagnostic; reads ground truth — never a pipeline stage).

    python benchmarks/bench_oracle_merge.py WORKSPACE [--finetune-epochs N]   # a workspace merge has run in; then
    python benchmarks/run_chain.py --workspace WORKSPACE ... --from evaluate

Keeps merge's alignments but turns by 180° about up every one whose azimuth is off by more than 90°
(bench_merge_alignment's error), averages the aligned instance features again
(``meshpose.model.merge.category_from_alignments``: the robust merge's mean, equal to it up to float rounding
when nothing is turned) and fine-tunes the category mesh as the merge stage does
(``stages.merge.finetune_category``), with the settings merge ran with (its manifest). Overwrites the
workspace's artifacts/merge model folder: run it on a copy.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from benchmarks.bench_merge_alignment import azimuth_errors_deg
from meshpose.inference.model import load_encoder, save_category_model
from meshpose.model.alignment import flip_about_up
from meshpose.model.merge import category_from_alignments
from meshpose.model.trainer import TrainConfig
from schemas.manifest import read_manifest
from schemas.merge import AlignmentRow
from schemas.parquet import read_rows
from stages.base import BaseConfig, Workspace, section_as
from stages.catalog.configs import stage_config
from stages.catalog.models import instance_meshes
from stages.merge import finetune_category


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace")
    ap.add_argument("--finetune-epochs", type=int, default=None, help="instead of merge's merge.finetune_epochs")
    args = ap.parse_args()
    ws = Workspace(Path(args.workspace))
    params = stage_config(ws, "merge")
    rows = read_rows(ws.stage_dir("merge") / "alignments.parquet", AlignmentRow)
    _, errors = azimuth_errors_deg(ws.root)
    meshes = instance_meshes(ws)
    R = np.tile(np.eye(3), (len(meshes.instances), 1, 1))
    merged = np.zeros(len(R), bool)
    for r in rows:
        R[r.mesh_index] = np.reshape(r.rotation, (3, 3))
        merged[r.mesh_index] = r.merged
    wrong = np.array([abs(errors[r.object_id]) > 90 for r in rows])
    turned = [r.mesh_index for r, w in zip(rows, wrong, strict=True) if w]
    R[turned] = flip_about_up(R[turned])
    anchor = int(read_manifest(ws.stage_dir("merge") / "manifest.json").counts["anchor"])
    category = category_from_alignments(meshes.vertices, meshes.features, R, merged, anchor)
    encoder, settings = load_encoder(meshes.encoder_path)
    epochs = int(params["merge"]["finetune_epochs"]) if args.finetune_epochs is None else args.finetune_epochs
    chosen = [inst for inst in meshes.instances if merged[inst.mesh_index]]
    category, encoder = finetune_category(ws, BaseConfig.from_params(params), section_as(params, "train", TrainConfig),
                                          epochs, meshes, chosen, R, category,
                                          encoder, "fine-tune category mesh (oracle flips)")
    save_category_model(ws.stage_dir("merge"), encoder, settings.model_copy(update={"frame": "learned"}),
                        meshes.vertices, meshes.faces, category.detach().cpu().float().numpy(), meshes.clutter)
    print(f"turned {len(turned)} of {len(rows)} alignments; wrote {ws.stage_dir('merge')}")


if __name__ == "__main__":
    main()
