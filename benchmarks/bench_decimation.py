"""Mesh decimation on real CAD files: vertex clustering against trimesh's quadric decimation.

    python benchmarks/bench_decimation.py ../shared/cad/pascal3d --max-faces 2000 [--categories car,bus,aeroplane]

For every mesh file of each category folder with more faces than the budget: the faces each method leaves, the
silhouette IoU of the decimated mesh against the full one (mean and worst over 16 views: azimuth every 45°,
elevation 0° and 30°, 128 px, the default virtual camera's geometry), the non-manifold edges (shared by more than
two faces) and the seconds taken. Prints one markdown row per file.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from meshpose.geometry.pose import pascal_pose_to_rotmat, project_points
from meshpose.synth.mesh_folder import MESH_SUFFIXES, decimate, read_triangles
from meshpose.synth.shapes import normalize_to_object_frame

SIZE, FOCAL, DISTANCE = 128, 250.0, 5.0
VIEWS = [pascal_pose_to_rotmat(np.radians(a), np.radians(e), 0.0) for a in range(0, 360, 45) for e in (0, 30)]


def silhouette(vertices: np.ndarray, faces: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(SIZE, SIZE) bool: the faces filled at rotation R (object → camera)."""
    uv, _ = project_points(vertices, R, np.array([0.0, 0.0, -DISTANCE]), FOCAL, np.array([SIZE / 2, SIZE / 2]))
    image = np.zeros((SIZE, SIZE), np.uint8)
    for triangle in np.round(uv[faces] - 0.5).astype(np.int32):
        cv2.fillConvexPoly(image, triangle, 1)
    return image.astype(bool)


def non_manifold_edges(faces: np.ndarray) -> int:
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int((counts > 2).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cad_root", type=Path, help="a folder of category folders of mesh files")
    ap.add_argument("--max-faces", type=int, default=2000)
    ap.add_argument("--categories", default="car,bus,aeroplane")
    args = ap.parse_args()
    print("| file | faces | method | faces left | IoU mean | IoU worst | non-manifold edges | s |")
    print("|---|---|---|---|---|---|---|---|")
    for category in args.categories.split(","):
        for path in sorted(p for p in (args.cad_root / category).iterdir() if p.suffix.lower() in MESH_SUFFIXES):
            vertices, faces = read_triangles(path)
            vertices = normalize_to_object_frame(vertices)
            if len(faces) <= args.max_faces:
                continue
            full = [silhouette(vertices, faces, R) for R in VIEWS]
            for method in ("cluster", "quadric"):
                started = time.perf_counter()
                v, f = decimate(vertices, faces, args.max_faces) if method == "cluster" \
                    else _quadric_only(vertices, faces, args.max_faces)
                seconds = time.perf_counter() - started
                v = normalize_to_object_frame(v)
                iou = [(a & b).sum() / (a | b).sum() for a, b in zip(full, (silhouette(v, f, R) for R in VIEWS),
                                                                     strict=True)]
                print(f"| {category}/{path.name} | {len(faces)} | {method} | {len(f)} | {np.mean(iou):.3f} | "
                      f"{np.min(iou):.3f} | {non_manifold_edges(f)} | {seconds:.2f} |")


def _quadric_only(vertices: np.ndarray, faces: np.ndarray, max_faces: int):
    """Quadric decimation as it comes out, without the loader's fallback (to measure it)."""
    import trimesh

    simple = trimesh.Trimesh(vertices, faces, process=False).simplify_quadric_decimation(face_count=max_faces)
    return np.asarray(simple.vertices), np.asarray(simple.faces, np.int64)


if __name__ == "__main__":
    main()
