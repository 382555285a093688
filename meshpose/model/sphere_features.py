"""Features of a neural mesh at arbitrary points of its sphere: nearest vertices and the paper's inverse-distance
interpolation.

All meshes share the same icosphere ``vertices (K, 3)`` (object units, centred at the origin); mesh i carries
unit feature rows ``features[i] (K, d)``. The feature "at" a point p is ``Σ_j w_j θ_{n_j}`` over p's k nearest
vertices n_j, ``w_j ∝ 1 / ‖V_{n_j} − p‖`` normalised to sum 1 (``mode='idw'``; ``'nearest'`` takes the nearest
vertex). Nearest vertices of arbitrary directions come from a lat-long lookup table on the sphere
(:class:`SphereNeighbourTable`), so thousands of rotated point sets cost a few gathers instead of KD-tree queries.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from meshpose.geometry.pose import geodesic_distance

__all__ = ["as_float_tensor", "unit_rows", "as_rotations", "rotation_distance_deg", "SphereNeighbourTable",
           "table_for", "idw_weights", "neighbour_weights", "interpolate_mesh_features", "aligned_features",
           "sphere_sample_points"]


_IDW_EPS = 1e-6  # added to distances (object units) so a query on a vertex gets (almost) all the weight


# ============================================================================ small helpers
def as_float_tensor(x, device=None, dtype=torch.float32) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.to(device=device if device is not None else x.device, dtype=dtype)
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


def unit_rows(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.normalize(x, dim=-1, eps=1e-12)


def as_rotations(rotations) -> np.ndarray:
    R = np.asarray(rotations.detach().cpu() if isinstance(rotations, torch.Tensor) else rotations, np.float64)
    return R.reshape(-1, 3, 3)


def rotation_distance_deg(R1, R2) -> np.ndarray:
    return np.degrees(geodesic_distance(R1, R2))


# ============================================================================ neighbours on the sphere
class SphereNeighbourTable:
    """Approximate k nearest icosphere vertices of arbitrary points, through a lat-long lookup table.

    Every cell of an ``n_lat × n_lon`` latitude/longitude grid of directions stores the ``candidates`` vertices
    nearest (by direction) to its centre. A query point is mapped to its cell, the exact Euclidean distances to
    the cell's candidates are computed and the k smallest kept. With 1° cells and vertex spacing ≥ 4°
    (icosphere subdivisions ≤ 4) the true k nearest are always among ``k + 2`` candidates of the cell centre.

    Args:
        vertices: (K, 3) float, object units, centred at the origin (the shared icosphere).
        n_lat, n_lon: table resolution (cells of 180/n_lat × 360/n_lon degrees).
        candidates: vertices stored per cell (≥ the largest k queried).
    """

    def __init__(self, vertices, n_lat: int = 180, n_lon: int = 360, candidates: int = 6):
        self.vertices = as_float_tensor(vertices)
        self.n_lat, self.n_lon = int(n_lat), int(n_lon)
        self.candidates = min(int(candidates), self.vertices.shape[0])
        directions = unit_rows(self.vertices).cpu().double().numpy()
        lat = (np.arange(self.n_lat) + 0.5) / self.n_lat * np.pi - np.pi / 2
        lon = (np.arange(self.n_lon) + 0.5) / self.n_lon * 2 * np.pi - np.pi
        lat, lon = np.meshgrid(lat, lon, indexing="ij")
        cell_dirs = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1).reshape(-1, 3)
        _, idx = cKDTree(directions).query(cell_dirs, k=self.candidates)
        self.table = torch.as_tensor(np.asarray(idx).reshape(-1, self.candidates), dtype=torch.int64,
                                     device=self.vertices.device)
        self._build_augmented()

    def _build_augmented(self):
        # (cells, c, 4) = [x, y, z, −½‖v‖²] of each candidate: nearest = argmax of q·v − ½‖v‖² (exact for any radii)
        xyz = self.vertices[self.table]
        self.table_aug = torch.cat([xyz, -0.5 * (xyz * xyz).sum(-1, keepdim=True)], -1)

    def to(self, device) -> SphereNeighbourTable:
        """Move the table (and vertices) to ``device``; returns self."""
        self.vertices = self.vertices.to(device)
        self.table = self.table.to(device)
        self.table_aug = self.table_aug.to(device)
        return self

    def cell_of(self, points: torch.Tensor) -> torch.Tensor:
        """(..., 3) points → (...) int64 flat cell index of their direction."""
        x, y, z = points.unbind(-1)
        r = torch.sqrt(x * x + y * y + z * z).clamp_min(1e-12)
        lat = torch.asin((z / r).clamp(-1.0, 1.0))
        lon = torch.atan2(y, x)
        i = ((lat + math.pi / 2) * (self.n_lat / math.pi)).long().clamp(0, self.n_lat - 1)
        j = ((lon + math.pi) * (self.n_lon / (2 * math.pi))).long().clamp(0, self.n_lon - 1)
        return i * self.n_lon + j

    def query(self, points: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """k nearest vertices of each point.

        Args:
            points: (..., 3) float, object units (any radius; the icosphere radius is typical).
            k: neighbours wanted, ≤ ``candidates``.
        Returns:
            idx: (..., k) int64 vertex indices, nearest first; dist: (..., k) Euclidean distances, object units.
        """
        if k > self.candidates:
            raise ValueError(f"k={k} > candidates={self.candidates} stored per cell")
        points = points.to(self.vertices.dtype)
        cell = self.cell_of(points)
        aug = self.table_aug[cell]                                                # (..., c, 4)
        x, y, z = (c[..., None] for c in points.unbind(-1))
        closeness = aug[..., 0] * x + aug[..., 1] * y + aug[..., 2] * z + aug[..., 3]   # q·v − ½‖v‖²
        if k == 1:
            best, pos = closeness.max(dim=-1, keepdim=True)
        else:
            best, pos = closeness.sort(dim=-1, descending=True)
            best, pos = best[..., :k], pos[..., :k]
        d2 = (points * points).sum(-1, keepdim=True) - 2.0 * best
        return torch.gather(self.table[cell], -1, pos), torch.sqrt(d2.clamp_min(0.0))


_TABLE_CACHE: dict = {}


def table_for(vertices: torch.Tensor, table: SphereNeighbourTable | None) -> SphereNeighbourTable:
    """The given table, or a cached one for these vertices (keyed by shape, device and a checksum)."""
    if table is not None:
        return table
    key = (tuple(vertices.shape), str(vertices.device), float(vertices.double().abs().sum()),
           float((vertices.double() * torch.arange(1, vertices.shape[0] + 1, device=vertices.device,
                                                   dtype=torch.float64)[:, None]).sum()))
    if key not in _TABLE_CACHE:
        if len(_TABLE_CACHE) > 8:
            _TABLE_CACHE.clear()
        _TABLE_CACHE[key] = SphereNeighbourTable(vertices)
    return _TABLE_CACHE[key]


def idw_weights(dist: torch.Tensor) -> torch.Tensor:
    """Normalised inverse-distance weights (..., k) from distances (..., k)."""
    w = 1.0 / (dist + _IDW_EPS)
    return w / w.sum(-1, keepdim=True)


def neighbour_weights(table: SphereNeighbourTable, points: torch.Tensor, mode: str, k: int):
    """(idx (..., k'), weights (..., k')) for 'idw' (k' = k) or 'nearest' (k' = 1, weight 1)."""
    if mode == "nearest":
        idx, _ = table.query(points, 1)
        return idx, torch.ones(idx.shape, dtype=points.dtype, device=points.device)
    if mode == "idw":
        idx, dist = table.query(points, k)
        return idx, idw_weights(dist)
    raise ValueError(f"mode must be 'idw' or 'nearest', got {mode!r}")


# ============================================================================ interpolation
def interpolate_mesh_features(vertices, features, query, mode: str = "idw", k: int = 4,
                              table: SphereNeighbourTable | None = None) -> torch.Tensor:
    """Features of a neural mesh at arbitrary points (the paper's ``Σ_k θ_k / D^vertex``, normalised).

    Args:
        vertices: (K, 3) float, mesh frame, object units (the shared icosphere).
        features: (K, d) float, unit rows, one per vertex.
        query: (Q, 3) float points in the same mesh frame (normally on the sphere).
        mode: 'idw' — inverse-distance weights over the k nearest vertices, weights normalised to sum 1;
            'nearest' — the nearest vertex's feature.
        k: neighbours for 'idw'.
        table: optional prebuilt :class:`SphereNeighbourTable` for ``vertices``.
    Returns:
        (Q, d) float32 unit rows on the device of ``features``.
    """
    features = as_float_tensor(features)
    device = features.device
    vertices = as_float_tensor(vertices, device)
    query = as_float_tensor(query, device)
    table = table_for(vertices, table)
    idx, w = neighbour_weights(table, query, mode, k)
    return unit_rows((features[idx] * w[..., None]).sum(-2))


def aligned_features(vertices, other_features, R_anchor_from_other, mode: str = "idw", k: int = 4,
                     table: SphereNeighbourTable | None = None) -> torch.Tensor:
    """The other mesh's features resampled at the anchor's vertices: row m = other interpolated at ``Rᵀ·V_m``.

    Args:
        vertices: (K, 3) shared icosphere; other_features: (K, d) unit rows (other mesh's frame);
        R_anchor_from_other: (3, 3) with X_anchor = R·X_other.
    Returns:
        (K, d) float32 unit rows, expressed in the anchor frame (vertex m of the anchor).
    """
    other_features = as_float_tensor(other_features)
    V = as_float_tensor(vertices, other_features.device)
    R = as_float_tensor(as_rotations(R_anchor_from_other)[0], other_features.device)
    return interpolate_mesh_features(V, other_features, V @ R, mode=mode, k=k, table=table)


def sphere_sample_points(n: int, radius: float) -> torch.Tensor:
    """n near-uniform points on the sphere of ``radius`` (Fibonacci spiral, turned by a fixed generic rotation so
    that no point set symmetry lines up with the icosphere's vertices) → (n, 3) float32."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0**0.5) * i
    r = np.sqrt(1.0 - z * z)
    pts = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    turn = Rotation.from_rotvec([0.3137, -0.5221, 0.7411]).as_matrix()
    return torch.as_tensor(radius * pts @ turn.T, dtype=torch.float32)
