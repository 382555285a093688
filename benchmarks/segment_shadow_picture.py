"""The picture of segment.remove_shadow: test photos with the plain threshold mask's outline (red) and the
shadow-free mask's (green), and each mask's IoU with the car's true silhouette.

    python benchmarks/segment_shadow_picture.py WORKSPACE OUT.png [--images 6]   # a prepared synthetic workspace

Segments the first test photos with both settings of the threshold segmenter and prints, over every test photo,
the mean IoU of each mask with the true silhouette (the hidden shape rasterised at its true pose by the photo's
camera: ground truth, read here for the measurement only).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from meshpose.backends.segment import ThresholdSegmenter
from meshpose.geometry.pose import pascal_pose_to_extrinsics
from meshpose.imageio import read_image_rgb
from meshpose.render import object_to_camera, rasterize
from schemas.npz import read_npz
from schemas.parquet import read_rows
from schemas.prepare import SHAPE_NPZ, GtPoseRow, HiddenInstanceRow
from stages.base import Workspace
from stages.catalog.images import images


def true_silhouette(ws: Workspace, gt: GtPoseRow, camera: HiddenInstanceRow, shape_hw: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the hidden shape at the photo's true pose, seen by the photo's camera."""
    shape = read_npz(ws.hidden_dir("prepare") / "shapes" / f"{camera.shape_id}.npz", SHAPE_NPZ)
    R, t = pascal_pose_to_extrinsics(*np.radians([gt.azimuth_deg, gt.elevation_deg, gt.theta_deg]), gt.distance)
    verts = object_to_camera(shape["vertices"], R[None], t[None])
    frags = rasterize(verts, torch.as_tensor(shape["faces"]), shape_hw, camera.focal_px,
                      (camera.principal_u, camera.principal_v))
    return frags.mask[0].numpy()


def _outline(image: np.ndarray, mask: np.ndarray, colour) -> None:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(image, contours, -1, colour, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("workspace", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--images", type=int, default=6)
    args = parser.parse_args()
    ws = Workspace(args.workspace)
    hidden = ws.hidden_dir("prepare")
    gt = {r.image_id: r for r in read_rows(hidden / "gt_poses.parquet", GtPoseRow)}
    cams = {r.image_id: r for r in read_rows(hidden / "instances.parquet", HiddenInstanceRow)}
    plain, shadow_free = ThresholdSegmenter(shadow=None), ThresholdSegmenter()
    ious, tiles = {"plain": [], "shadow-free": []}, []
    for row in [r for r in images(ws) if r.split == "test"]:
        photo = read_image_rgb(ws.resolve(row.path)).image
        truth = true_silhouette(ws, gt[row.image_id], cams[row.image_id], photo.shape[:2])
        masks = {"plain": plain(photo).mask, "shadow-free": shadow_free(photo).mask}
        for name, mask in masks.items():
            ious[name].append(0.0 if mask is None else float((mask & truth).sum() / (mask | truth).sum()))
        if len(tiles) < args.images:
            tile = photo.copy()
            for name, colour in (("plain", (220, 30, 30)), ("shadow-free", (20, 170, 40))):
                if masks[name] is not None:
                    _outline(tile, masks[name], colour)
            tiles.append(tile)
    for name, values in ious.items():
        print(f"{name}: mean IoU with the true silhouette {np.mean(values):.3f} over {len(values)} test photos "
              f"(min {np.min(values):.3f})")
    strip = np.concatenate(tiles, axis=1)
    rows = np.flatnonzero((strip != strip[0, 0]).any(axis=(1, 2)) & (strip.min(axis=2) < 200).any(axis=1))
    if len(rows):  # keep the rows the cars and their shadows occupy, with a margin
        strip = strip[max(rows[0] - 12, 0):rows[-1] + 13]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
