"""The fast pose search: coarse-to-fine render-and-compare of one image against a neural mesh.

``estimate_pose`` scores a coarse sub-grid of the :class:`~meshpose.inference.grid.PoseGrid` (about
``coarse_step_deg`` = 15° apart, ``coarse_vertices`` farthest-point-sampled vertices, nearest feature cell, one
``index_select`` per image through the :class:`SearchTables`), takes its local maxima — the distinct hills of the
score, best first and ≥ ``nms_deg`` apart — and refines them all in one batch by gradient ascent with a line
search in rotation space (``meshpose.inference.refine.gradient_refine``), first with the coarse vertices, then
with all of them below 1°. A start that climbs onto a better start's hill is dropped on the way. When there are
fewer hills than ``top_k`` the list is filled with the next distinct grid modes (best full-grid pose around
each, unrefined). The score is :mod:`meshpose.inference.scoring`'s vertex-sampled similarity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from array_api_compat import array_namespace, device, is_torch_array
from scipy.ndimage import maximum_filter

from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat, rotmat_to_pascal_pose
from meshpose.geometry.proxy import proxy_normals
from meshpose.inference.gather import GatherScorer, feature_map_scorer, no_grad_for, take_rows, to_numpy
from meshpose.inference.refine import gradient_refine

if TYPE_CHECKING:
    from meshpose.inference.grid import PoseGrid

__all__ = ["SearchTables", "farthest_point_subset", "select_distinct_poses", "PoseHypothesis", "estimate_pose",
           "distinct_hypotheses", "axis_step_deg", "COARSE_STEP_DEG", "COARSE_VERTICES"]


def axis_step_deg(axis: np.ndarray) -> float:
    """Spacing of a 1-D degree axis (0 for a single value)."""
    return float(np.median(np.diff(np.sort(axis)))) if len(axis) > 1 else 0.0


def farthest_point_subset(points: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` of ``points`` (K, 3) by greedy farthest-point sampling from point 0, sorted."""
    K = len(points)
    if n >= K:
        return np.arange(K)
    chosen = np.zeros(n, np.int64)
    dist = np.linalg.norm(points - points[0], axis=1)
    for i in range(1, n):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return np.sort(chosen)


# the coarse sub-grid's spacing and vertex count (the exported estimator stores its tables for these)
COARSE_STEP_DEG = 15.0
COARSE_VERTICES = 162
_LINE_SEARCH_FACTORS = (2.0, 1.0, 0.5, 0.25)
_ALL_VERTICES_BELOW_DEG = 1.0


@dataclass
class SearchTables:
    """Image-independent tables of the coarse-to-fine search for one grid, feature-map size and device.

    ``build`` makes them with torch from a :class:`~meshpose.inference.grid.PoseGrid`; the search reads them in
    either array library (the exported estimator stores them as numpy, ``meshpose.inference.exported``).

    Attributes:
        h, w: feature map size; similarity arrays are flat (K·(h+2)·(w+2)) with a zero border (``padded_similarity``).
        coarse_index: (Pc,) int64 grid indices of the coarse sub-grid (every ``stride`` along each axis).
        coarse_cells: (Pc, Vmax) int64 flat index (into the K-row array, vertex k at row k) of the feature cell
            nearest to each visible coarse vertex of each coarse pose, padded with 0 (a border zero);
            coarse_count: (Pc,) float32 number of visible coarse vertices. A coarse score is then one
            ``index_select`` and a row sum.
        coarse_vertex_index: (Kc,) int64 the coarse vertices (farthest-point subset of the mesh's).
        stride: (3,) sub-grid stride per axis; neighbour_offsets: (n, 3) index offsets of the full-grid poses
            around a coarse pose (|offset| < stride).
        coarse_shape: (3,) sizes of the coarse sub-grid's axes, None when the grid is not Cartesian;
            azimuth_wraps: whether its azimuth axis is a full circle (neighbours wrap around);
            coarse_step_rad: its spacing (the largest axis step; the refinement's first step is half of it).
        vertices, normals: (K, 3) float32 on the device.
    """

    h: int
    w: int
    coarse_index: np.ndarray
    coarse_cells: Any
    coarse_count: Any
    coarse_vertex_index: Any
    stride: np.ndarray
    neighbour_offsets: np.ndarray
    coarse_shape: tuple[int, int, int] | None
    azimuth_wraps: bool
    coarse_step_rad: float
    vertices: Any
    normals: Any

    ARRAYS = ("coarse_index", "coarse_cells", "coarse_count", "coarse_vertex_index", "stride", "neighbour_offsets",
              "vertices", "normals")

    @classmethod
    def build(cls, grid: PoseGrid, vertices, feature_hw, device, coarse_step_deg: float = COARSE_STEP_DEG,
              coarse_vertices: int = COARSE_VERTICES) -> SearchTables:
        """The tables of ``grid`` (its vertices (K, 3)) for (h, w) feature maps, as torch tensors on ``device``."""
        import torch

        from meshpose.inference.scoring import bilinear_cells

        h, w = feature_hw
        V = torch.as_tensor(np.asarray(vertices) if not isinstance(vertices, torch.Tensor) else vertices,
                            dtype=torch.float32).to(device)
        K = V.shape[0]
        if grid.grid_kp.shape[0] != K:
            raise ValueError(f"the grid was built for {grid.grid_kp.shape[0]} vertices, got {K}")
        shape = grid.shape
        if shape is not None and int(np.prod(shape)) == grid.num_poses:
            steps = np.array([axis_step_deg(np.asarray(a)) for a in grid.axes_deg])
            stride = np.array([max(1, int(math.floor(coarse_step_deg / s + 1e-6))) if s > 0 else 1 for s in steps])
            ia, ie, it = (np.arange(0, n, k) for n, k in zip(shape, stride, strict=True))
            coarse_index = ((ia[:, None, None] * shape[1] + ie[None, :, None]) * shape[2] + it[None, None, :]).ravel()
            offsets = np.stack(np.meshgrid(*[np.arange(-(k - 1), k) for k in stride], indexing="ij"), -1).reshape(-1, 3)
            coarse_shape = (len(ia), len(ie), len(it))
            coarse_step = float(max(steps * stride)) or coarse_step_deg
            az = np.asarray(grid.axes_deg[0])
            wraps = len(az) > 1 and abs(az[-1] - az[0] + steps[0] - 360.0) < 1e-6 and shape[0] % stride[0] == 0
        else:
            coarse_shape, wraps, coarse_step = None, False, coarse_step_deg
            stride = np.ones(3, np.int64)
            coarse_index = np.arange(grid.num_poses)
            offsets = np.zeros((1, 3), np.int64)
        subset = torch.as_tensor(farthest_point_subset(V.cpu().numpy().astype(np.float64), coarse_vertices),
                                 device=device)
        cidx = torch.as_tensor(coarse_index, device=device)
        g = grid.grid_kp.to(device)[subset][:, cidx].transpose(0, 1)               # (Pc, Kc, 2)
        vis = grid.visible_kp.to(device)[subset][:, cidx].transpose(0, 1)          # (Pc, Kc)
        base, fx, fy = bilinear_cells(g[..., 0], g[..., 1], h, w)
        nearest = base + (fx >= 0.5).to(torch.int64) + (fy >= 0.5).to(torch.int64) * (w + 2) \
            + (subset * ((h + 2) * (w + 2)))[None]
        count = vis.sum(1)
        vmax = max(int(count.max()) if count.numel() else 0, 1)
        order = torch.argsort((~vis).to(torch.int8), dim=1, stable=True)[:, :vmax]   # visible ones first
        keep = torch.arange(vmax, device=device)[None] < count[:, None]
        cells = torch.where(keep, nearest.gather(1, order), torch.zeros((), dtype=torch.int64, device=device))
        return cls(h, w, coarse_index, cells.contiguous(), count.to(torch.float32).clamp_min(1.0), subset, stride,
                   offsets, coarse_shape, bool(wraps), math.radians(coarse_step), V, proxy_normals(V))

    def as_numpy(self) -> SearchTables:
        """The same tables as numpy arrays (to store them, or to search numpy feature maps)."""
        return SearchTables(**{k: to_numpy(v) if k in self.ARRAYS else v for k, v in vars(self).items()})

    def local_maxima(self, scores) -> np.ndarray:
        """(Pc,) bool numpy: coarse poses (scores (Pc,), either library) scoring at least as high as their 26
        sub-grid neighbours (azimuth wrapping around when it is a full circle); all True when the grid is not
        Cartesian."""
        scores = to_numpy(scores)
        if self.coarse_shape is None:
            return np.ones(scores.shape, bool)
        S3 = scores.reshape(self.coarse_shape)
        modes = ("wrap" if self.azimuth_wraps else "constant", "constant", "constant")
        pooled = maximum_filter(S3, size=3, mode=modes, cval=-np.inf)
        return (S3 >= pooled).reshape(-1)

    def coarse_scores(self, flat):
        """(Pc,) mean similarity over the visible coarse vertices (nearest cell), from a flat
        ``padded_similarity`` (the tables' array library)."""
        xp = array_namespace(flat)
        values = xp.reshape(take_rows(xp.reshape(flat, (-1,)), xp.reshape(self.coarse_cells, (-1,))),
                            tuple(self.coarse_cells.shape))
        return xp.sum(values, axis=1) / self.coarse_count


def select_distinct_poses(rotations: np.ndarray, scores, top_k: int, min_separation_deg: float = 20.0,
                          pool: int = 4096) -> list[int]:
    """Non-maximum suppression in pose space: up to ``top_k`` indices of the best poses, pairwise at least
    ``min_separation_deg`` apart (geodesic angle between rotations), best first.

    rotations: (P, 3, 3); scores: (P,) array-like.
    """
    s = to_numpy(scores).astype(np.float64)
    order = np.argsort(-s, kind="stable")[:pool]
    R = np.asarray(rotations, np.float64)
    thr = math.radians(min_separation_deg)
    chosen: list[int] = []
    chunk = 256
    for start in range(0, len(order), chunk):
        cand = order[start:start + chunk]
        Rc = R[cand]
        alive = np.ones(len(cand), bool)
        if chosen:      # vectorised over the candidates: trace(Rᵢᵀ·Rⱼ) = Σ Rᵢ ⊙ Rⱼ
            cos = (np.einsum("cij,mij->cm", R[chosen], Rc) - 1.0) / 2.0
            alive &= (np.arccos(np.clip(cos, -1.0, 1.0)) >= thr).all(0)
        while alive.any():
            j = int(np.argmax(alive))
            chosen.append(int(cand[j]))
            if len(chosen) == top_k:
                return chosen
            cos = (np.einsum("ij,mij->m", Rc[j], Rc) - 1.0) / 2.0
            alive &= np.arccos(np.clip(cos, -1.0, 1.0)) >= thr
            alive[j] = False
    return chosen


@dataclass
class PoseHypothesis:
    """One pose estimate: rotation (3, 3) float64 mesh frame → camera, its PASCAL angles (radians) and score
    (mean vertex similarity, higher is better)."""

    rotation: np.ndarray
    azimuth: float
    elevation: float
    theta: float
    score: float


def estimate_pose(feature_map, vertices, features, camera, grid: PoseGrid, top_k: int = 3, refine_steps: int = 40,
                  nms_deg: float = 20.0, n_starts: int | None = None, clutter_features=None,
                  background_weight: float = 1.0, coarse_step_deg: float = COARSE_STEP_DEG,
                  coarse_vertices: int = COARSE_VERTICES, refine_tol_deg: float = 0.2) -> list[PoseHypothesis]:
    """Pose of the object in one image: coarse grid scoring, local maxima, batched refinement; best first.

    Runs in the array library of ``feature_map`` (torch on its device, or numpy) with ``grid``'s tables in it.

    Args:
        feature_map: (d, h, w) unit feature map of the image. vertices: (K, 3); features: (K, d) unit rows.
        camera: the camera ``grid`` was built for (VirtualCamera-like or (S, focal_px, distance)).
        grid: :class:`PoseGrid` (precomputed once; its search tables are built on first use and cached in it), or
            any object with its ``rotations``, ``angles``, ``shape``, ``axes_deg`` and ``search_tables``.
        top_k: hypotheses returned (distinct: ≥ nms_deg apart on the grid, ≥ nms_deg/2 after refinement).
        refine_steps: at most this many line-search iterations (0 = grid poses only; the two phases share
            them), stopped early once every start has converged to ``refine_tol_deg``. nms_deg: NMS radius in
            degrees.
        n_starts: grid modes refined per round (default 2·top_k). Refined modes that converge within nms_deg/2
            of a better one are dropped and the next modes refined, until ``top_k`` distinct ones remain.
        clutter_features: optional (C, d) background features; enables the clutter term (``background_weight``).
        coarse_step_deg, coarse_vertices: spacing of the coarse sub-grid (grid axes are subsampled by
            ⌊coarse_step_deg / step⌋) and number of vertices scoring it (farthest-point subset).
        refine_tol_deg: the refinement's final step length.
    Returns:
        list of :class:`PoseHypothesis`, sorted by score (descending), at most ``top_k``.
    """
    with no_grad_for(feature_map):
        h, w = int(feature_map.shape[1]), int(feature_map.shape[2])
        tables = grid.search_tables(vertices, (h, w), device(feature_map) if is_torch_array(feature_map) else "numpy",
                                    coarse_step_deg, coarse_vertices)
        scorer = feature_map_scorer(feature_map, tables.vertices, features, camera, clutter_features,
                                    background_weight, tables.normals)
        flat = scorer.flat
        coarse = tables.coarse_scores(flat)
        coarse_scorer = GatherScorer(flat, (h, w), tables.vertices, camera, tables.normals,
                                      tables.coarse_vertex_index)
        batch = n_starts or 2 * top_k
        # the coarse grid's local maxima (distinct hills), best first and ≥ nms_deg apart, are refined; the other
        # distinct grid modes only fill the list up when there are fewer hills than top_k
        coarse_np = to_numpy(coarse)
        peaks = np.flatnonzero(tables.local_maxima(coarse_np))
        chosen = select_distinct_poses(grid.rotations[tables.coarse_index[peaks]], coarse_np[peaks],
                                       max(4 * top_k, batch), nms_deg)
        maxima = tables.coarse_index[peaks[chosen]]
        kept: list[PoseHypothesis] = []
        thr = math.radians(nms_deg / 2)
        for start in range(0, len(maxima), batch):
            todo = np.array([int(i) for i in maxima[start:start + batch]
                             if all(geodesic_distance(hyp.rotation, grid.rotations[i]) >= thr for hyp in kept)])
            if len(todo) == 0:
                continue
            if refine_steps > 0:
                R, refined = _refine_modes(scorer, coarse_scorer, grid.rotations[todo], kept, tables, refine_steps,
                                           thr, math.radians(refine_tol_deg))
                angles = np.stack(rotmat_to_pascal_pose(R), -1)
            else:
                best_index, refined = _best_neighbours(scorer, grid, tables, todo)
                angles, refined = grid.angles[best_index], to_numpy(refined)
            kept = distinct_hypotheses(kept + _hypotheses(angles, refined), thr)[:top_k]
            if len(kept) == top_k:
                break
        if len(kept) < top_k:
            modes = tables.coarse_index[select_distinct_poses(grid.rotations[tables.coarse_index], coarse_np,
                                                              top_k + len(maxima), nms_deg)]
            refined_modes = set(maxima.tolist())
            todo = np.array([int(i) for i in modes if int(i) not in refined_modes
                             and all(geodesic_distance(hyp.rotation, grid.rotations[i]) >= thr for hyp in kept)])
            if len(todo):
                best_index, refined = _best_neighbours(scorer, grid, tables, todo[:top_k - len(kept)])
                kept = distinct_hypotheses(kept + _hypotheses(grid.angles[best_index], to_numpy(refined)), thr)[:top_k]
    return kept


def _hypotheses(angles: np.ndarray, scores) -> list[PoseHypothesis]:
    angles = np.asarray(angles, np.float64).reshape(-1, 3)
    scores = np.asarray(scores, np.float64).reshape(-1)
    rotations = pascal_pose_to_rotmat(angles[:, 0], angles[:, 1], angles[:, 2])
    return [PoseHypothesis(rotations[n], float(angles[n, 0]), float(angles[n, 1]), float(angles[n, 2]),
                           float(scores[n])) for n in range(len(angles))]


def distinct_hypotheses(hyps: list[PoseHypothesis], thr: float) -> list[PoseHypothesis]:
    """Best first, dropping any hypothesis within ``thr`` radians of a better one."""
    out: list[PoseHypothesis] = []
    for hyp in sorted(hyps, key=lambda h: -h.score):
        if all(geodesic_distance(hyp.rotation, k.rotation) >= thr for k in out):
            out.append(hyp)
    return out


def _refine_modes(scorer, coarse_scorer, rotations, kept, tables: SearchTables, steps: int, merge_rad: float,
                  tol_rad: float):
    """Gradient refinement of grid modes in two phases: with the coarse vertices from half the coarse spacing
    down to ``_ALL_VERTICES_BELOW_DEG`` (starts that climb onto a better one's hill dropped), then with all
    vertices down to ``tol_rad``. Returns (rotations (m, 3, 3), scores (m,)) of the surviving starts."""
    others = np.stack([hyp.rotation for hyp in kept]) if kept else None
    switch = max(math.radians(_ALL_VERTICES_BELOW_DEG), tol_rad)
    R, _, used, alive = gradient_refine(coarse_scorer, rotations, tables.coarse_step_rad / 2, steps, switch,
                                        _LINE_SEARCH_FACTORS, merge_rad, others,
                                        None if others is None else to_numpy(coarse_scorer(others)))
    R, scores, _, _ = gradient_refine(scorer, R[alive], 2 * switch, max(steps - used, 1), tol_rad,
                                      _LINE_SEARCH_FACTORS)
    return R, scores


def _best_neighbours(scorer: GatherScorer, grid: PoseGrid, tables: SearchTables, modes: np.ndarray):
    """For each coarse mode (grid index), the best full-grid pose among its sub-grid cell's neighbours (all
    vertices, gather scoring): (grid indices (n,), scores (n,) float64 numpy)."""
    offsets = tables.neighbour_offsets
    shape = grid.shape
    if len(offsets) == 1 or shape is None:
        return modes, to_numpy(scorer(grid.rotations[modes])).astype(np.float64)
    na, ne, nt = shape
    ia, rest = np.divmod(modes, ne * nt)
    ie, it = np.divmod(rest, nt)
    az = np.asarray(grid.axes_deg[0])
    wraps = na > 1 and abs((az[-1] - az[0]) + axis_step_deg(az) - 360.0) < 1e-6
    a = ia[:, None] + offsets[None, :, 0]
    a = np.mod(a, na) if wraps else np.clip(a, 0, na - 1)
    e = np.clip(ie[:, None] + offsets[None, :, 1], 0, ne - 1)
    t = np.clip(it[:, None] + offsets[None, :, 2], 0, nt - 1)
    neighbours = (a * ne + e) * nt + t                                              # (n, m)
    scores = to_numpy(scorer(grid.rotations[neighbours])).astype(np.float64)
    arg = scores.argmax(1)
    return neighbours[np.arange(len(modes)), arg], scores[np.arange(len(modes)), arg]
