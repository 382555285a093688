"""Aligning one neural mesh to another: the rotation R = R_anchor_from_other that best matches their vertex
features, searched over SO(3).

Alignment score and feature distance (pinned here, used by both merge strategies):
    For R the other mesh's feature "at" an anchor-frame point p is the inverse-distance interpolation of its
    features at ``Rᵀ·p`` (``meshpose.model.sphere_features``).
    * score(R) = mean_p ⟨anchor(p), Σ_j w_j θ_{n_j}⟩ — a mean cosine in [−1, 1], higher is better; the search
      maximises it. Interpolations are *not* re-normalised here: re-normalising rewards landing between
      vertices (averaging noise away) and biased noisy alignments by a few degrees.
      The points p are, by default ('generic'), K fixed Fibonacci points on the sphere with the anchor
      interpolated the same way: with the paper's choice p = V_m (the anchor's own vertices, sharp, while the
      other side is blurred) rotations that map vertices onto vertices — the identity above all — score
      higher than they should, which pinned consensus alignments to within ~2° of the identity in our tests.
      ``sample_points='vertices'`` gives the paper's exact form.
    * feature_distance(R) = mean_m ‖θ_m − θ̂_m(R)‖₂ at the anchor's vertices, θ̂_m the other's interpolated
      row re-normalised to unit length — mean L2 distance between unit vectors, in [0, 2] (0 = identical,
      √2 ≈ 1.41 = unrelated random features). This is the paper's D^feat compared with τ_merge = 0.8
      (≈ cosine 0.68 for a constant per-vertex agreement).

Fast batched scoring: with S = anchor(p)·Bᵀ (Q, K) the score is ``mean_p Σ_j w_j S[p, n_j]`` — Q·k scalar
gathers per rotation, no (K, d) interpolation; the coarse grid's neighbours are computed once per vertex set
(:class:`AlignmentSearcher`). Rotations are numpy float64 (3, 3); feature tensors stay torch on the device of the
input features.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from meshpose.geometry.so3 import rotations_near, super_fibonacci_rotations
from meshpose.model.sphere_features import (
    SphereNeighbourTable,
    aligned_features,
    as_float_tensor,
    as_rotations,
    neighbour_weights,
    rotation_distance_deg,
    sphere_sample_points,
    table_for,
    unit_rows,
)

__all__ = ["alignment_scores", "alignment_feature_distance", "AlignmentHypothesis", "AlignmentResult",
           "AlignmentSearcher", "search_alignment", "flip_about_up", "select_distinct_rotations",
           "dedupe_hypotheses"]


def resolve_sample_points(vertices: torch.Tensor, sample_points) -> torch.Tensor | None:
    """None for 'vertices' (the paper: compare at the anchor's own vertices), else (Q, 3) points on the sphere."""
    if isinstance(sample_points, str):
        if sample_points == "vertices":
            return None
        if sample_points == "generic":
            radius = float(torch.linalg.vector_norm(vertices, dim=-1).mean())
            return sphere_sample_points(vertices.shape[0], radius).to(vertices.device)
        raise ValueError(f"sample_points must be 'generic', 'vertices' or a (Q, 3) array, got {sample_points!r}")
    return as_float_tensor(sample_points, vertices.device)


def anchor_at_points(table: SphereNeighbourTable, anchor_features: torch.Tensor, points: torch.Tensor | None,
                      mode: str, k: int) -> torch.Tensor:
    """Anchor features at the comparison points: its own rows at its vertices, else the linear (un-renormalised)
    inverse-distance interpolation Σ_j w_j θ_j, blurred exactly like the other side."""
    if points is None:
        return anchor_features
    idx, w = neighbour_weights(table, points, mode, k)
    return (anchor_features[idx] * w[..., None]).sum(-2)


def _pair_scores(S: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Mean agreement per rotation from neighbour indices/weights.

    S: (Q, K) anchor-at-points · otherᵀ; idx, w: (n, Q, k) → (n,) = mean_q Σ_j w_qj S[q, idx_qj].
    """
    Q, K = S.shape
    offsets = (torch.arange(Q, device=S.device) * K)[None, :, None]
    return (torch.take(S, idx + offsets) * w).sum(-1).mean(-1)


def _queries(points: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """(Q, 3) points, (n, 3, 3) rotations → (n, Q, 3) with row q = (Rᵀ·p_q)ᵀ = p_qᵀ·R."""
    return torch.matmul(points, R)


def scores_from_similarity(S: torch.Tensor, points: torch.Tensor, R: torch.Tensor, table: SphereNeighbourTable,
                            mode: str, k: int, chunk_size: int = 1024) -> torch.Tensor:
    """Scores (n,) of rotations R (n, 3, 3) given S (Q, K) = anchor-at-points · other features ᵀ."""
    out = []
    for start in range(0, R.shape[0], chunk_size):
        idx, w = neighbour_weights(table, _queries(points, R[start:start + chunk_size]), mode, k)
        out.append(_pair_scores(S, idx, w))
    return torch.cat(out) if out else torch.zeros(0, device=S.device)


def alignment_scores(vertices, anchor_features, other_features, rotations, mode: str = "idw", k: int = 4,
                     sample_points="generic", chunk_size: int = 1024,
                     table: SphereNeighbourTable | None = None) -> torch.Tensor:
    """Mean cosine agreement of two meshes for many candidate rotations.

    Args:
        vertices: (K, 3) shared icosphere (object units).
        anchor_features: (K, d) unit rows θ_m of the anchor (reference) mesh.
        other_features: (K, d) unit rows of the mesh being aligned (its own frame).
        rotations: (N, 3, 3) R = R_anchor_from_other (X_anchor = R·X_other), numpy or torch.
        mode, k: interpolation of the other's features at ``Rᵀ·p`` (see module docstring).
        sample_points: where the meshes are compared: 'generic' (default; K Fibonacci points, both meshes
            interpolated — unbiased), 'vertices' (the paper: the anchor's vertices V_m, only the other mesh
            interpolated — slightly favours rotations that map vertices onto vertices), or (Q, 3) points.
        chunk_size: rotations per batch (memory ∝ chunk_size·K·k).
    Returns:
        (N,) float32 mean over the points of ⟨anchor(p), Σ_j w_j θ_{n_j}⟩, on the features' device.
    """
    A = unit_rows(as_float_tensor(anchor_features))
    B = unit_rows(as_float_tensor(other_features, A.device))
    V = as_float_tensor(vertices, A.device)
    R = as_float_tensor(as_rotations(rotations), A.device)
    table = table_for(V, table)
    points = resolve_sample_points(V, sample_points)
    S = anchor_at_points(table, A, points, mode, k) @ B.T
    return scores_from_similarity(S, V if points is None else points, R, table, mode, k, chunk_size)


def alignment_feature_distance(vertices, anchor_features, other_features, rotation, mode: str = "idw",
                               k: int = 4, table: SphereNeighbourTable | None = None) -> float:
    """The paper's D^feat at one rotation: mean_m ‖θ_m − θ̂_m(R)‖₂ between unit rows, in [0, 2].

    Compared at the anchor's vertices V_m, with θ̂_m the other's features interpolated at Rᵀ·V_m and re-normalised.
    Args: as :func:`alignment_scores`, with ``rotation`` (3, 3) = R_anchor_from_other.
    """
    A = unit_rows(as_float_tensor(anchor_features))
    moved = aligned_features(vertices, as_float_tensor(other_features, A.device), rotation, mode, k, table)
    return float(torch.linalg.vector_norm(A - moved, dim=-1).mean())


# ============================================================================ search
@dataclass
class AlignmentHypothesis:
    """One candidate R_anchor_from_other: rotation (3, 3) float64, score (mean cosine), label (provenance)."""

    rotation: np.ndarray
    score: float
    label: str = ""


@dataclass
class AlignmentResult:
    """Best alignment of one mesh to a reference mesh.

    Attributes:
        rotation: (3, 3) float64, R_anchor_from_other (X_anchor = R·X_other).
        score: mean cosine at ``rotation`` (IDW), in [−1, 1].
        feature_distance: mean L2 between unit rows at ``rotation``, in [0, 2] (compare with τ_merge).
        hypotheses: distinct modes (≥ ``min_separation_deg`` apart on the coarse grid, ≥ half of it after
            refinement), refined, best first, labelled 'mode0', 'mode1', ….
    """

    rotation: np.ndarray
    score: float
    feature_distance: float
    hypotheses: list[AlignmentHypothesis] = field(default_factory=list)


def select_distinct_rotations(rotations: np.ndarray, scores: np.ndarray, top_k: int, min_separation_deg: float,
                     pool: int = 512) -> list[int]:
    """Greedy non-maximum suppression: indices of up to top_k best rotations pairwise ≥ min_separation apart."""
    order = np.argsort(-scores, kind="stable")[:pool]
    chosen: list[int] = []
    for i in order:
        if all(rotation_distance_deg(rotations[i], rotations[j]) >= min_separation_deg for j in chosen):
            chosen.append(int(i))
            if len(chosen) == top_k:
                break
    return chosen


class AlignmentSearcher:
    """Reusable rotation search for one vertex set: the coarse SO(3) grid's neighbour lookups are precomputed.

    The neighbours of ``Rᵀ·V_m`` for every coarse rotation do not depend on the features, so they are computed
    once here and shared by every pair of meshes (a merge of Y meshes does Y..Y² searches).

    Args:
        vertices: (K, 3) shared icosphere, object units.
        n_coarse: size of the ``super_fibonacci_rotations`` grid (≈ 7.6° mean spacing at 8000, 5.6° at 20000).
        coarse_mode, coarse_k: interpolation used on the coarse grid ('nearest' is one gather per vertex and
            rotation; 'idw' stores k indices and weights per vertex and rotation — memory n_coarse·K·k·8 bytes).
        mode, k: interpolation used for refinement and for the reported score / feature distance.
        sample_points: comparison points of the score, see :func:`alignment_scores` ('generic' by default).
        refine_iters, refine_samples, refine_radius_deg, refine_shrink: local random search around each mode:
            ``refine_samples`` rotations within the current radius (``rotations_near``, fixed seeds), keep the best,
            radius × ``refine_shrink`` per iteration.
        device: where tables live (defaults to the vertices' device).
    """

    def __init__(self, vertices, n_coarse: int = 8000, coarse_mode: str = "nearest", coarse_k: int = 1,
                 mode: str = "idw", k: int = 4, sample_points="generic", refine_iters: int = 10,
                 refine_samples: int = 48, refine_radius_deg: float = 10.0, refine_shrink: float = 0.6, device=None):
        self.vertices = as_float_tensor(vertices, device)
        self.device = self.vertices.device
        self.table = SphereNeighbourTable(self.vertices)
        self.sample_points = sample_points
        sampled = resolve_sample_points(self.vertices, sample_points)
        self.points = self.vertices if sampled is None else sampled          # (Q, 3) comparison points
        self._points_are_vertices = sampled is None
        self.mode, self.k = mode, k
        self.coarse_mode, self.coarse_k = coarse_mode, coarse_k
        self.refine_iters, self.refine_samples = refine_iters, refine_samples
        self.refine_radius_deg, self.refine_shrink = refine_radius_deg, refine_shrink
        self.coarse_rotations = super_fibonacci_rotations(int(n_coarse))
        self._coarse_idx, self._coarse_w = self._coarse_neighbours()

    def _coarse_neighbours(self, chunk: int = 1024):
        R = as_float_tensor(self.coarse_rotations, self.device)
        idx, w = [], []
        for start in range(0, R.shape[0], chunk):
            i, ww = neighbour_weights(self.table, _queries(self.points, R[start:start + chunk]), self.coarse_mode,
                                       self.coarse_k)
            idx.append(i.to(torch.int32))
            w.append(ww)
        return torch.cat(idx), torch.cat(w)

    # ---------------------------------------------------------------- scoring
    def _prepare(self, anchor_features, other_features):
        A = unit_rows(as_float_tensor(anchor_features, self.device))
        B = unit_rows(as_float_tensor(other_features, self.device))
        return A, B

    def _similarity(self, anchor_features, other_features, mode: str, k: int) -> torch.Tensor:
        """S (Q, K) = anchor features at the comparison points · other featuresᵀ."""
        A, B = self._prepare(anchor_features, other_features)
        points = None if self._points_are_vertices else self.points
        return anchor_at_points(self.table, A, points, mode, k) @ B.T

    def coarse_scores(self, anchor_features, other_features, chunk: int = 2048) -> torch.Tensor:
        """(n_coarse,) mean cosine on the coarse grid (coarse interpolation mode)."""
        S = self._similarity(anchor_features, other_features, self.coarse_mode, self.coarse_k)
        out = [_pair_scores(S, self._coarse_idx[s:s + chunk].long(), self._coarse_w[s:s + chunk])
               for s in range(0, self._coarse_idx.shape[0], chunk)]
        return torch.cat(out)

    def scores(self, anchor_features, other_features, rotations) -> torch.Tensor:
        """(N,) mean cosine with the fine interpolation (``mode``, ``k``) at arbitrary rotations (N, 3, 3)."""
        S = self._similarity(anchor_features, other_features, self.mode, self.k)
        R = as_float_tensor(as_rotations(rotations), self.device)
        return scores_from_similarity(S, self.points, R, self.table, self.mode, self.k)

    def feature_distance(self, anchor_features, other_features, rotation) -> float:
        """Mean L2 between unit rows at ``rotation`` (3, 3), in [0, 2]."""
        return alignment_feature_distance(self.vertices, as_float_tensor(anchor_features, self.device),
                                          as_float_tensor(other_features, self.device), rotation, self.mode,
                                          self.k, self.table)

    def refine(self, anchor_features, other_features, rotation, radius_deg: float | None = None,
               iters: int | None = None, seed: int = 0) -> tuple[np.ndarray, float]:
        """Local search around ``rotation`` (3, 3); returns (refined (3, 3) float64, its score). Deterministic."""
        S = self._similarity(anchor_features, other_features, self.mode, self.k)

        def score(Rs: np.ndarray) -> np.ndarray:
            R_t = torch.as_tensor(Rs, dtype=torch.float32, device=self.device)
            return scores_from_similarity(S, self.points, R_t, self.table, self.mode, self.k).cpu().numpy()

        R = as_rotations(rotation)[0]
        best = float(score(R[None])[0])
        radius = math.radians(self.refine_radius_deg if radius_deg is None else radius_deg)
        for it in range(self.refine_iters if iters is None else iters):
            candidates = rotations_near(R, self.refine_samples, radius, seed=seed * 1000 + it)
            s = score(candidates)
            j = int(np.argmax(s))
            if s[j] > best:
                R, best = candidates[j], float(s[j])
            radius *= self.refine_shrink
        return R, best

    # ---------------------------------------------------------------- search
    def search(self, anchor_features, other_features, top_k: int = 3, min_separation_deg: float = 30.0,
               refine: bool = True, refine_iters: int | None = None) -> AlignmentResult:
        """Coarse grid search, non-maximum suppression into ``top_k`` distinct modes, local refinement of each.

        Args:
            anchor_features: (K, d) reference mesh (unit rows); other_features: (K, d) mesh to align.
            top_k: modes kept (hypotheses); min_separation_deg: NMS radius on the coarse grid. A refined mode
                that ends within min_separation_deg/2 of a better one is dropped and the next coarse mode refined.
            refine: refine each mode locally (else coarse rotations with fine-mode scores).
        Returns:
            :class:`AlignmentResult` for R = R_anchor_from_other.
        """
        coarse = self.coarse_scores(anchor_features, other_features).cpu().numpy()
        modes = select_distinct_rotations(self.coarse_rotations, coarse, 3 * top_k, min_separation_deg)
        kept: list[AlignmentHypothesis] = []
        for rank, i in enumerate(modes):
            R0 = self.coarse_rotations[i]
            if any(rotation_distance_deg(R0, h.rotation) < min_separation_deg / 2 for h in kept):
                continue
            if refine:
                R, s = self.refine(anchor_features, other_features, R0, iters=refine_iters, seed=rank)
            else:
                R, s = R0, float(self.scores(anchor_features, other_features, R0[None])[0])
            candidates = sorted(kept + [AlignmentHypothesis(R, s)], key=lambda h: -h.score)
            # a mode refined onto (the shoulder of) a better one is dropped; the next coarse mode takes its place
            kept = dedupe_hypotheses(candidates, min_separation_deg / 2)[:top_k]
            if len(kept) == top_k:
                break
        for rank, h in enumerate(kept):
            h.label = f"mode{rank}"
        best = kept[0]
        return AlignmentResult(best.rotation, best.score,
                               self.feature_distance(anchor_features, other_features, best.rotation), kept)


def search_alignment(vertices, anchor_features, other_features, n_coarse: int = 8000, top_k: int = 3,
                     min_separation_deg: float = 30.0, refine: bool = True,
                     searcher: AlignmentSearcher | None = None, **searcher_kwargs) -> AlignmentResult:
    """Best R_anchor_from_other (X_anchor = R·X_other) aligning two neural meshes on the shared icosphere.

    Coarse search over ``super_fibonacci_rotations(n_coarse)``, top-k distinct modes, local refinement.
    Pass a prebuilt ``searcher`` (:class:`AlignmentSearcher`) to reuse its coarse tables across many pairs.

    Args:
        vertices: (K, 3) shared icosphere; anchor_features, other_features: (K, d) unit rows.
    Returns:
        :class:`AlignmentResult` (rotation (3, 3) float64, score, feature_distance in [0, 2], hypotheses).
    """
    if searcher is None:
        searcher = AlignmentSearcher(vertices, n_coarse=n_coarse, **searcher_kwargs)
    return searcher.search(anchor_features, other_features, top_k=top_k, min_separation_deg=min_separation_deg,
                           refine=refine)


def flip_about_up(R, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Front/back flip of an alignment: ``F·R`` with F the 180° rotation about ``up`` of the anchor frame.

    R: (..., 3, 3) R_anchor_from_i; up: (3,) axis in the anchor frame (instance frames are z-up). → (..., 3, 3).
    """
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    F = 2.0 * np.outer(u, u) - np.eye(3)  # Rodrigues at 180°: 2uuᵀ − I
    return F @ np.asarray(R, np.float64)


def dedupe_hypotheses(hyps: list[AlignmentHypothesis], min_deg: float) -> list[AlignmentHypothesis]:
    """Drop hypotheses within ``min_deg`` of an earlier one (keeps the first, i.e. the better-ranked source)."""
    kept: list[AlignmentHypothesis] = []
    for h in hyps:
        if all(rotation_distance_deg(h.rotation, g.rotation) >= min_deg for g in kept):
            kept.append(h)
    return kept
