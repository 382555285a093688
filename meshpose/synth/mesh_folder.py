"""Load a folder of CAD meshes (.off/.obj/.ply/.glb/.gltf/.stl) as :class:`~meshpose.synth.shapes.Shape` objects.

The meshes are assumed to be in the PASCAL3D+ CAD frame already (z up, front towards −y): they are only
centred (bounding box at the origin) and scaled (longest extent 1), never rotated.

Decimation, one of two (``decimation``):

* ``"cluster"`` (the default) — *vertex clustering*: the vertices are snapped to a cubic grid, the vertices in
  one cell are merged into their mean, and collapsed or duplicated faces are dropped; the cell is grown until at
  most ``max_faces`` faces remain. It keeps the silhouette at the grid resolution, not the topology.
* ``"quadric"`` — trimesh's ``simplify_quadric_decimation`` (the ``fast-simplification`` package). When it
  cannot reach ``max_faces`` (open, disconnected triangle soups stop it early) the loader says so in its log and
  clusters instead.

Measured on the PASCAL3D+ CAD models (``benchmarks/bench_decimation.py``, BENCHMARKS.md "Mesh decimation"):
those files are triangle soups, and on 9 of the 10 files above 2,000 faces quadric decimation keeps the
silhouettes worse (mean IoU against the full mesh 0.72–0.99 against clustering's 0.91–1.00), often stops above
the budget, and leaves more non-manifold edges; so clustering stays the default.

Colours (an assumption, not data): the source materials/textures are ignored. Every face gets one uniform
body colour, and faces whose centroid lies in the front part of the object (y < −0.35, i.e. the front
15 % of the length) are darkened to 45 %, standing in for a grille/bumper/windscreen. Real objects are
rarely front/back symmetric in appearance; this mild cue keeps a + π distinguishable from a for the
pose-estimation method without inventing detailed textures.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import trimesh

from meshpose.synth.shapes import Shape, normalize_to_object_frame

__all__ = ["MESH_SUFFIXES", "DECIMATIONS", "load_mesh_folder", "load_mesh_file", "read_triangles", "decimate",
           "decimate_by_vertex_clustering",
           "front_tinted_face_colors"]

MESH_SUFFIXES = (".off", ".obj", ".ply", ".glb", ".gltf", ".stl")
Decimation = Literal["cluster", "quadric"]
DECIMATIONS = get_args(Decimation)
_log = logging.getLogger(__name__)
BODY_COLOR = (0.62, 0.63, 0.66)
FRONT_TINT = 0.45
FRONT_Y = -0.35


def load_mesh_folder(path, category: str | None = None, max_faces: int = 2000,
                     decimation: Decimation = "cluster") -> list[Shape]:
    """Every mesh file directly inside ``path`` (sorted by name), normalised, decimated and coloured.

    Args:
        path: a folder (non-recursive) or a single mesh file.
        category: the category of the shapes; default: the folder's name.
        max_faces: the most faces a returned shape has.
        decimation: 'cluster' or 'quadric' (see the module's docstring).
    Returns:
        list of Shape (vertices (V, 3) float32 object frame, unit longest extent; faces (F ≤ max_faces, 3) int64).
    Raises:
        FileNotFoundError if ``path`` does not exist; ValueError naming the folder when it has no mesh files,
        or naming the file when one cannot be read or has no faces.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"mesh folder {path} does not exist")
    files = [path] if path.is_file() else sorted(p for p in path.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise ValueError(f"no mesh files ({', '.join(MESH_SUFFIXES)}) in {path}")
    category = category or (path.parent.name if path.is_file() else path.name)
    return [load_mesh_file(f, category, max_faces, decimation) for f in files]


def load_mesh_file(file, category: str, max_faces: int = 2000, decimation: Decimation = "cluster") -> Shape:
    """One mesh file as a Shape named after the file stem (see :func:`load_mesh_folder`)."""
    file = Path(file)
    if decimation not in DECIMATIONS:
        raise ValueError(f"decimation must be one of {DECIMATIONS}, got {decimation!r}")
    vertices, faces = read_triangles(file)
    vertices = normalize_to_object_frame(vertices)
    if len(faces) > max_faces:
        vertices, faces = decimate(vertices, faces, max_faces, decimation, where=str(file))
        vertices = normalize_to_object_frame(vertices)
    return Shape(name=file.stem, category=category, vertices=vertices, faces=faces,
                 face_colors=front_tinted_face_colors(vertices, faces))


def read_triangles(file: Path) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 faces of a file; a scene's geometries are concatenated."""
    try:
        loaded = trimesh.load(file, force="mesh")
        if isinstance(loaded, trimesh.Scene):
            loaded = trimesh.util.concatenate(list(loaded.dump()))
        vertices, faces = np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64)
    except Exception as exc:  # trimesh raises many types for broken files
        raise ValueError(f"cannot read mesh file {file}: {type(exc).__name__}: {exc}") from exc
    if faces.ndim != 2 or len(faces) == 0 or len(vertices) == 0:
        raise ValueError(f"mesh file {file} has no triangle faces")
    if not np.isfinite(vertices).all() or np.ptp(vertices, axis=0).max() <= 0:
        raise ValueError(f"mesh file {file} has degenerate or non-finite vertices")
    return vertices, faces


def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int, decimation: Decimation = "cluster",
             where: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float, (F, 3) int → at most ``max_faces`` faces by ``decimation`` ('quadric' falls back to
    clustering, logged with ``where``, when it cannot reach the budget). Returns float64 and int64 arrays."""
    if decimation == "quadric":
        simple = trimesh.Trimesh(vertices, faces, process=False).simplify_quadric_decimation(face_count=max_faces)
        if 0 < len(simple.faces) <= max_faces:
            return np.asarray(simple.vertices, np.float64), np.asarray(simple.faces, np.int64)
        _log.warning("%s: quadric decimation stopped at %d faces (> %d); decimated by vertex clustering instead",
                     where, len(simple.faces), max_faces)
    return decimate_by_vertex_clustering(vertices, faces, max_faces)


def decimate_by_vertex_clustering(vertices: np.ndarray, faces: np.ndarray, max_faces: int,
                                  growth: float = 1.15) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices on an ever coarser cubic grid until at most ``max_faces`` faces remain.

    vertices: (V, 3) float, faces: (F, 3) int. Returns ((V', 3) float64, (F' ≤ max_faces, 3) int64).
    The grid starts at 1/256 of the longest extent and grows by ``growth`` per step.
    """
    if max_faces < 1:
        raise ValueError(f"max_faces must be ≥ 1, got {max_faces}")
    extent = float(np.ptp(vertices, axis=0).max())
    cell = extent / 256
    while True:
        v, f = cluster_vertices(vertices, faces, cell)
        if len(f) <= max_faces:
            return v, f
        cell *= growth


def cluster_vertices(vertices: np.ndarray, faces: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Snap vertices to a grid of ``cell`` (object units), merge each cell into its mean vertex, drop faces
    that collapsed or became duplicates, and drop unused vertices. Returns (V', 3) float64, (F', 3) int64."""
    keys = np.floor((vertices - vertices.min(0)) / cell).astype(np.int64)
    _, cluster = np.unique(keys, axis=0, return_inverse=True)
    cluster = cluster.ravel()
    counts = np.bincount(cluster)
    merged = np.stack([np.bincount(cluster, vertices[:, k]) for k in range(3)], -1) / counts[:, None]
    f = cluster[faces]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    used, f = np.unique(f, return_inverse=True)
    return merged[used], f.reshape(-1, 3).astype(np.int64)


def front_tinted_face_colors(vertices: np.ndarray, faces: np.ndarray, body=BODY_COLOR) -> np.ndarray:
    """Uniform ``body`` colour, darkened to FRONT_TINT on faces whose centroid has y < FRONT_Y (the front).

    vertices: (V, 3) object frame, unit scale; faces: (F, 3). Returns (F, 3) float32 in [0, 1].
    """
    centroid_y = vertices[faces, 1].mean(1)
    colors = np.tile(np.asarray(body, np.float32), (len(faces), 1))
    colors[centroid_y < FRONT_Y] *= FRONT_TINT
    return colors
