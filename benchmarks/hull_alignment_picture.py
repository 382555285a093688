"""The picture of merge.hull_alignment: every instance's carved hull in the anchor frame, seen from the side, under
the features' alignments and after the hulls' front/back labels and registration.

    python benchmarks/hull_alignment_picture.py WORKSPACE OUT.png     # a workspace train has run in

Runs the merge's feature alignment again with the settings merge ran with (its manifest; the anchor it drew),
carves the hulls as the merge stage does (``stages.merge.instance_hulls``) and applies
``meshpose.model.hull_alignment.hull_aligned``, whether or not merge's asymmetry gate let it (printed). Reads no
ground truth: the length axis of the pictures is the anchor hull's longest horizontal direction. Prints how many
alignments the hulls turned.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from meshpose.inference.model import load_encoder
from meshpose.model.hull_alignment import hull_aligned, hulls_tell_front_from_back
from meshpose.viz import hull_profiles_png
from stages.base import Workspace
from stages.catalog.configs import stage_config
from stages.catalog.models import instance_meshes
from stages.merge import Config, instance_hulls


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workspace")
    ap.add_argument("out")
    args = ap.parse_args()
    ws = Workspace(Path(args.workspace))
    cfg = Config.from_params(stage_config(ws, "merge"))
    anchor = json.loads((ws.stage_dir("merge") / "manifest.json").read_text())["counts"]["anchor"]
    meshes = instance_meshes(ws)
    _, settings = load_encoder(meshes.encoder_path)
    merged = cfg.merge(meshes.vertices, meshes.features, anchor)
    R = np.asarray(merged.R_anchor_from_i, np.float64)
    hulls, asymmetry = instance_hulls(ws, meshes, settings, merged.merged)
    R_hull, turned, degrees = hull_aligned(hulls, R, anchor, register=True)
    used, median = hulls_tell_front_from_back(asymmetry, cfg.hull_min_asymmetry)
    print(f"hulls' front/back asymmetry, median over instances {median:.3f}: merge "
          f"{'uses' if used else 'would not use'} the hulls (merge.hull_min_asymmetry {cfg.hull_min_asymmetry}); "
          "the picture shows what they would do")
    top = hulls[anchor][:, :2] - hulls[anchor][:, :2].mean(0)
    length_axis = np.linalg.eigh(top.T @ top)[1][:, -1]
    order = [anchor] + [i for i in range(len(hulls)) if i != anchor]
    hull_profiles_png({"features": [hulls[i] @ R[i].T for i in order],
                       "hulls": [hulls[i] @ R_hull[i].T for i in order]}, length_axis, args.out,
                      marks={"features": ["anchor"] + [""] * (len(order) - 1),
                             "hulls": ["anchor"] + [f"turned, {degrees[i]:.0f}°" if turned[i] else f"{degrees[i]:.0f}°"
                                                    for i in order[1:]]})
    print(f"{args.out}: anchor {anchor} first; hulls turned {int(turned.sum())} of {len(hulls) - 1}, "
          f"registration added {np.median(degrees[order[1:]]):.1f}° (median)")


if __name__ == "__main__":
    main()
