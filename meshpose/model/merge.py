"""Merging instance neural meshes into one category mesh (the paper's "Instance Neural Mesh merging").

All meshes share the same icosphere ``vertices (K, 3)``; mesh i carries unit feature rows ``features[i] (K, d)``
and lives in its own instance frame (its input camera at pose (0, 0, 0)), so before averaging features we need
``R_anchor_from_i`` with ``X_anchor = R · X_i`` (found by ``meshpose.model.alignment``).

Two strategies:
    * ``merge_faithful`` — the paper: every mesh against one anchor, best rotation, merge if distance < τ.
    * ``merge_robust``   — several hypotheses per mesh incl. front/back flips, alignment against the growing
      category mesh, confidence ordering, cycle-consistency checks on triplets, then consensus passes: a joint
      front/back labelling of all merged meshes (``meshpose.model.flip_labels``) and re-pinning the consensus
      frame onto the anchor.
Rotations are returned as numpy float64 (3, 3) (like meshpose.geometry); feature tensors stay torch on the
device of the input features.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from meshpose.model.alignment import (
    AlignmentHypothesis,
    AlignmentResult,
    AlignmentSearcher,
    dedupe_hypotheses,
    flip_about_up,
)
from meshpose.model.flip_labels import solve_flip_labels
from meshpose.model.sphere_features import (
    SphereNeighbourTable,
    aligned_features,
    as_float_tensor,
    rotation_distance_deg,
    unit_rows,
)

__all__ = ["MergeSettings", "MergeResult", "merge_faithful", "merge_robust", "merge_meshes", "category_from_alignments",
           "compose_view_rotations", "levelling_rotation", "LEVEL_MAX_TILT_DEG"]

LEVEL_MAX_TILT_DEG = 30.0  # an instance whose up is further from the anchor's is misaligned, not miscalibrated


class MergeSettings(BaseModel):
    """How instance meshes are merged (the ``merge`` params section inherits these keys and descriptions)."""

    model_config = ConfigDict(extra="forbid")
    strategy: Literal["faithful", "robust"] = Field(
        "robust", description="'faithful': the paper (single anchor); 'robust': flip-aware, consensus merge "
                              "against the growing category mesh (meshpose.model.merge)")
    tau_merge: float = Field(0.8, gt=0, le=2, description="merge when the aligned mean feature distance is below")
    num_rotations: int = Field(8000, ge=100, description="coarse SO(3) grid size of the rotation search")
    top_k: int = Field(3, ge=1, description="rotation modes kept per search")
    finetune_epochs: int = Field(2, ge=0, description="epochs of training the category mesh on merged views")

    def merge(self, vertices, features, anchor: int) -> MergeResult:
        """:func:`merge_meshes` with these settings."""
        return merge_meshes(vertices, features, strategy=self.strategy, anchor=anchor, tau_merge=self.tau_merge,
                            top_k=self.top_k, n_coarse=self.num_rotations)


# ============================================================================ merge results
@dataclass
class MergeResult:
    """Outcome of merging Y instance meshes (index i) into the anchor's frame.

    Attributes:
        category_features: (K, d) float32 unit rows Θ* in the anchor frame, torch on the features' device.
        R_anchor_from_i: (Y, 3, 3) float64, X_anchor = R·X_i (identity for the anchor).
        scores: (Y,) alignment score (module docstring) of each mesh against its reference at the chosen
            rotation — faithful: the anchor (the anchor's own entry is a placeholder 1); robust: the final
            category mesh without that mesh (the anchor: against all the others).
        feature_distances: (Y,) mean L2 between unit rows at the chosen rotation, in [0, 2] (same references;
            faithful anchor: 0).
        merged: (Y,) bool, True where the mesh was averaged in (distance < τ_merge; the anchor is always True).
        anchor: anchor index; strategy: 'faithful' | 'robust'; tau_merge: threshold used.
        order: merge order (anchor first; robust: by decreasing confidence).
        hypothesis_won: (Y,) label of the winning hypothesis per mesh: 'anchor'; 'modeN' (N-th mode of the search
            against the anchor), 'cat_modeN' (against the growing category mesh), 'viaK' (R_anchor_from_K ·
            R_K_from_i), each with '+flip' for its front/back flip; robust adds '+consensus_flip' when the joint
            labelling flipped the mesh afterwards.
        cycle_consistency: (Y,) fraction of the pairwise estimates (direct anchor and via merged partners, i.e.
            the triplets anchor–K–i) within ``cycle_tol_deg`` of the final rotation (robust only; NaN elsewhere).
        details: per-mesh dicts with all hypotheses considered and their scores/votes (robust), for diagnostics.
    """

    category_features: torch.Tensor
    R_anchor_from_i: np.ndarray
    scores: np.ndarray
    feature_distances: np.ndarray
    merged: np.ndarray
    anchor: int
    strategy: str
    tau_merge: float
    order: list[int]
    hypothesis_won: list[str]
    cycle_consistency: np.ndarray
    details: list[dict] = field(default_factory=list)


def _check_features(features) -> torch.Tensor:
    F = as_float_tensor(features)
    if F.ndim != 3:
        raise ValueError(f"features must be (Y, K, d), got shape {tuple(F.shape)}")
    return unit_rows(F)


# ============================================================================ faithful merge
def merge_faithful(vertices, features, anchor: int = 0, tau_merge: float = 0.8, combine: str = "paper",
                   top_k: int = 3, searcher: AlignmentSearcher | None = None, **searcher_kwargs) -> MergeResult:
    """The paper's merge: every mesh aligned to the single anchor, merged when D^feat(R*) < τ_merge.

    Alignment always uses the anchor's own (un-merged) features. Merged features follow the paper's pairwise
    rule θ*_m = ½(θ_m + θ̂_m(R*)) applied mesh after mesh in index order (``combine='paper'``; the last mesh
    merged weighs ½), or the equal-weight mean of the anchor and all merged meshes (``combine='mean'``);
    rows are re-normalised.

    Args:
        vertices: (K, 3) shared icosphere; features: (Y, K, d) unit rows, mesh i in its own frame.
        anchor: index of the anchor mesh (the paper picks it at random; the caller decides).
        tau_merge: threshold on the mean L2 feature distance in [0, 2] (paper: 0.8).
        combine: 'paper' | 'mean'.
    Returns:
        :class:`MergeResult` with strategy 'faithful'.
    """
    if combine not in ("paper", "mean"):
        raise ValueError(f"combine must be 'paper' or 'mean', got {combine!r}")
    F = _check_features(features)
    Y = F.shape[0]
    if searcher is None:
        searcher = AlignmentSearcher(vertices, device=F.device, **searcher_kwargs)
    R_all = np.tile(np.eye(3), (Y, 1, 1))
    scores, dists = np.ones(Y), np.zeros(Y)
    merged = np.zeros(Y, bool)
    merged[anchor] = True
    won = ["anchor" if i == anchor else "" for i in range(Y)]
    category = F[anchor].clone()
    total = F[anchor].clone()
    for i in range(Y):
        if i == anchor:
            continue
        result = searcher.search(F[anchor], F[i], top_k=top_k)
        R_all[i], scores[i], dists[i] = result.rotation, result.score, result.feature_distance
        won[i] = result.hypotheses[0].label
        if result.feature_distance < tau_merge:
            merged[i] = True
            moved = aligned_features(searcher.vertices, F[i], result.rotation, searcher.mode, searcher.k,
                                     searcher.table)
            if combine == "paper":
                category = unit_rows(0.5 * (category + moved))
            else:
                total = total + moved
                category = unit_rows(total)
    return MergeResult(category, R_all, scores, dists, merged, anchor, "faithful", tau_merge,
                       [anchor] + [i for i in range(Y) if i != anchor], won, np.full(Y, np.nan))


# ============================================================================ robust merge
def _with_flips(hyps: list[AlignmentHypothesis], up) -> list[AlignmentHypothesis]:
    """Each hypothesis followed by its front/back flip (``flip_about_up``), label suffixed '+flip'."""
    out = []
    for h in hyps:
        out.append(h)
        out.append(AlignmentHypothesis(flip_about_up(h.rotation, up), float("nan"), h.label + "+flip"))
    return out


class _CategoryMesh:
    """The growing category mesh: running sum of the anchor's features and each merged mesh's aligned features.

    ``total`` (K, d) = θ_anchor + Σ_i aligned_i; the category features are its re-normalised rows.
    """

    def __init__(self, anchor_features: torch.Tensor, align):
        self.anchor_features = anchor_features
        self.total = anchor_features.clone()
        self.aligned: dict[int, torch.Tensor] = {}
        self._align = align                                   # (i, R_anchor_from_i) -> (K, d)

    def features(self, exclude: int | None = None) -> torch.Tensor:
        """(K, d) unit rows; ``exclude`` = a merged mesh left out (leave-one-out), or 'anchor'."""
        if exclude == "anchor":
            return unit_rows(self.total - self.anchor_features) if self.aligned else self.anchor_features
        if exclude is not None and exclude in self.aligned:
            return unit_rows(self.total - self.aligned[exclude])
        return unit_rows(self.total)

    def put(self, i: int, R: np.ndarray) -> None:
        """Add mesh i aligned with R (or replace its previous alignment)."""
        moved = self._align(i, R)
        if i in self.aligned:
            self.total = self.total - self.aligned[i]
        self.total = self.total + moved
        self.aligned[i] = moved


def _robust_candidates(searcher: AlignmentSearcher, F: torch.Tensor, i: int, category: torch.Tensor,
                       direct: AlignmentResult, partners: list[int], R_all: np.ndarray, top_k: int, up):
    """Hypotheses for mesh i and the pairwise estimates that vote on them (cycle consistency).

    Returns (hypotheses with flips, deduplicated; estimates [(name, R_anchor_from_i)]). The estimates are the
    direct anchor alignment and, for each merged partner k, ``R_anchor_from_k · R_k_from_i`` (triplet anchor–k–i).
    """
    hyps = [AlignmentHypothesis(h.rotation, h.score, h.label) for h in direct.hypotheses]
    cat = searcher.search(category, F[i], top_k=min(2, top_k), refine_iters=6)
    hyps += [AlignmentHypothesis(h.rotation, h.score, "cat_" + h.label) for h in cat.hypotheses]
    estimates = [("anchor", direct.rotation)]
    for k in partners:
        pair = searcher.search(F[k], F[i], top_k=1, refine_iters=4)
        via = R_all[k] @ pair.rotation
        estimates.append((f"via{k}", via))
        hyps.append(AlignmentHypothesis(via, float("nan"), f"via{k}"))
    return dedupe_hypotheses(_with_flips(hyps, up), min_deg=3.0), estimates


def _rank_candidates(searcher: AlignmentSearcher, category: torch.Tensor, other: torch.Tensor,
                     hyps: list[AlignmentHypothesis], estimates, cycle_tol_deg: float, n_refine: int):
    """Score hypotheses against the category mesh, reject cycle-breaking ones, refine the best few.

    A hypothesis' votes = number of pairwise estimates within ``cycle_tol_deg``. When there are ≥ 2 estimates,
    hypotheses with no vote (they break every triplet) are dropped unless nothing else is left. The survivors
    are ranked by their (unrefined) score, the best ``n_refine`` refined, and re-ranked by refined score.
    Returns a list of (refined score, votes, AlignmentHypothesis), best first.
    """
    R = np.stack([h.rotation for h in hyps])
    raw = searcher.scores(category, other, R).cpu().numpy()
    votes = np.array([sum(rotation_distance_deg(r, E) < cycle_tol_deg for _, E in estimates) for r in R])
    alive = np.arange(len(hyps))
    if len(estimates) >= 2 and (votes > 0).any():
        alive = alive[votes[alive] > 0]
    alive = alive[np.argsort(-raw[alive], kind="stable")][:n_refine]
    ranked = []
    for n in alive:
        Rn, s = searcher.refine(category, other, R[n], radius_deg=6.0, iters=4, seed=int(n))
        ranked.append((s, int(votes[n]), int(n), AlignmentHypothesis(Rn, s, hyps[n].label)))
    ranked.sort(key=lambda t: (-t[0], t[2]))
    return [(s, v, h) for s, v, _, h in ranked]


def _consensus_pass(searcher, F, anchor, category: _CategoryMesh, R_all, merged_order, won, up,
                    anchor_weight: float | None = None) -> bool:
    """One joint re-labelling of front/back flips against the consensus.

    For every merged mesh: its alignment and its flip, each refined against the category without the mesh;
    the summed pairwise agreement of all (mesh, state) pairs is maximised jointly (:func:`solve_flip_labels`),
    so that a group of meshes flipped together cannot hold each other in place. The anchor's pair terms are
    weighted by ``anchor_weight`` (default: the number of merged meshes, i.e. agreement with the anchor counts
    as much as agreement with all the others): with equal weights the labelling over-fits correlated instance
    noise (on synthetic near-symmetric meshes 24 flips of 90 vs 14 with this weight and 15 for anchor-only
    decisions; 15 vs 6 vs 8 at lower noise). Returns True when a label changed.
    """
    if not merged_order:
        return False
    options = {}
    for i in merged_order:
        loo = category.features(exclude=i)
        options[i] = [searcher.refine(loo, F[i], R0, radius_deg=4.0, iters=4, seed=100 + n)[0]
                      for n, R0 in enumerate([R_all[i], flip_about_up(R_all[i], up)])]
    nodes = [anchor] + list(merged_order)
    aligned = [[F[anchor], F[anchor]]] + [[category._align(i, R) for R in options[i]] for i in merged_order]
    stacked = torch.stack([a for pair in aligned for a in pair])                     # (2n, K, d)
    agreement = torch.einsum("akd,bkd->ab", stacked, stacked) / stacked.shape[1]
    P = agreement.reshape(len(nodes), 2, len(nodes), 2).cpu().double().numpy()
    weight = float(len(merged_order)) if anchor_weight is None else float(anchor_weight)
    P[0] *= weight                      # the anchor's agreement terms weigh as much as all the others together
    P[:, :, 0] *= weight
    labels = solve_flip_labels(P)
    changed = False
    for n, i in enumerate(merged_order, start=1):
        if labels[n] == 1:
            changed = True
            won[i] = won[i] + "+consensus_flip"
        R_all[i] = options[i][labels[n]]
        category.put(i, R_all[i])
    return changed


def _repin_to_anchor(searcher, F, anchor, category: _CategoryMesh, R_all, merged_order, cycle_tol_deg) -> bool:
    """Align the anchor to the category of all the others (refined from identity) and move the others by it.

    G = R_others_from_anchor; every non-anchor mesh gets R ← Gᵀ·R (merged ones are re-averaged). Removes the
    slow drift of the running mean (the anchor weighs 1/Y in it). Returns True when the correction exceeds
    ``cycle_tol_deg``.
    """
    if not merged_order:
        return False
    G, _ = searcher.refine(category.features(exclude="anchor"), F[anchor], np.eye(3), radius_deg=4.0, iters=8,
                           seed=200)
    offset = float(rotation_distance_deg(G, np.eye(3)))
    if offset == 0.0:
        return False
    for i in range(len(R_all)):
        if i != anchor:
            R_all[i] = G.T @ R_all[i]
    for i in merged_order:
        category.put(i, R_all[i])
    return offset > cycle_tol_deg


def merge_robust(vertices, features, anchor: int = 0, tau_merge: float = 0.8, top_k: int = 3,
                 up=(0.0, 0.0, 1.0), n_partners: int = 3, cycle_tol_deg: float = 30.0, n_refine: int = 4,
                 n_passes: int = 3, consensus: str = "joint", anchor_weight: float | None = None,
                 reject_inconsistent: bool = False, searcher: AlignmentSearcher | None = None,
                 **searcher_kwargs) -> MergeResult:
    """Flip-aware, consensus-based merge (module docstring). Deterministic.

    Steps:
        1. Every mesh is searched against the anchor (top-k modes, refined); confidence = its best score; meshes
           are merged in decreasing confidence (ties by index).
        2. Greedy growth. Hypotheses for mesh i: the anchor modes, the modes of a search against the current
           category mesh (running mean of the anchor and the aligned merged meshes), ``R_anchor_from_k ·
           R_k_from_i`` through up to ``n_partners`` merged, most confident meshes k (direct pairwise searches),
           and each of them composed with the 180° flip about ``up`` of the anchor frame. Cycle consistency: the
           pairwise estimates (direct anchor and via each k, i.e. the triplets anchor–k–i) vote for hypotheses
           within ``cycle_tol_deg``; hypotheses without any vote are rejected (when ≥ 2 estimates exist and
           another hypothesis has a vote). The rest are ranked by score against the category mesh (the best
           ``n_refine`` refined). The winner is merged when its feature distance to the category mesh is
           < ``tau_merge`` (with ``reject_inconsistent`` also only when ≥ half of the estimates agree).
        3. Up to ``n_passes`` consensus passes: every merged mesh gets two options, its alignment and its flip,
           each refined against the category without itself; the front/back labels of all merged meshes are then
           chosen jointly to maximise the summed pairwise agreement of the aligned meshes, anchor included and
           fixed, its terms weighted by ``anchor_weight`` (default: the number of merged meshes) — exact
           enumeration up to 14 meshes, spectral Z2 synchronisation + local search beyond. A group of meshes
           flipped together therefore cannot hold itself in place, and a collective flip of all of them is
           decided by the anchor. Then the anchor is aligned to the category of all the others and every
           rotation corrected by that offset (removes the drift of the running mean).

    Args:
        vertices: (K, 3) shared icosphere; features: (Y, K, d) unit rows in their own frames.
        anchor: mesh whose frame becomes the category frame. tau_merge: threshold on mean L2 distance ∈ [0, 2].
        top_k: modes per anchor search. up: (3,) up axis of the anchor frame for the flip candidates.
        n_partners: pairwise partners per mesh for the cycle check. cycle_tol_deg: agreement tolerance, degrees.
        n_refine: hypotheses refined per mesh. n_passes: consensus passes (stops early when nothing flips).
        consensus: 'joint' (step 3 as above) or 'none' (greedy result, only re-pinned onto the anchor).
        anchor_weight: weight of the anchor's pair terms in the joint labelling (None: number of merged meshes).
        reject_inconsistent: do not merge a mesh whose winner has the support of fewer than half of the estimates.
    Returns:
        :class:`MergeResult` (strategy 'robust'); ``scores``/``feature_distances`` are against the final category
        mesh without the mesh itself (the anchor: against all the others); ``cycle_consistency`` = fraction of
        the pairwise estimates within ``cycle_tol_deg`` of the final rotation.
    """
    if consensus not in ("joint", "none"):
        raise ValueError(f"consensus must be 'joint' or 'none', got {consensus!r}")
    F = _check_features(features)
    Y = F.shape[0]
    if searcher is None:
        searcher = AlignmentSearcher(vertices, device=F.device, **searcher_kwargs)

    def align(i, R):
        return aligned_features(searcher.vertices, F[i], R, searcher.mode, searcher.k, searcher.table)

    # 1. direct searches against the anchor, confidence order
    direct = {i: searcher.search(F[anchor], F[i], top_k=top_k, refine_iters=6) for i in range(Y) if i != anchor}
    order = sorted(direct, key=lambda i: (-direct[i].score, i))

    R_all = np.tile(np.eye(3), (Y, 1, 1))
    merged = np.zeros(Y, bool)
    merged[anchor] = True
    won = ["anchor" if i == anchor else "" for i in range(Y)]
    details: list[dict] = [{} for _ in range(Y)]
    estimates_of: dict[int, list] = {}
    category = _CategoryMesh(F[anchor], align)
    merged_order: list[int] = []

    # 2. greedy growth
    for i in order:
        current = category.features()
        hyps, estimates = _robust_candidates(searcher, F, i, current, direct[i], merged_order[:n_partners], R_all,
                                             top_k, up)
        ranked = _rank_candidates(searcher, current, F[i], hyps, estimates, cycle_tol_deg, n_refine)
        _, votes, best = ranked[0]
        estimates_of[i] = estimates
        details[i] = {"estimates": [name for name, _ in estimates],
                      "hypotheses": [(h.label, v, s) for s, v, h in ranked]}
        R_all[i], won[i] = best.rotation, best.label
        distance = searcher.feature_distance(current, F[i], best.rotation)
        consistent = len(estimates) < 2 or 2 * votes >= len(estimates)
        if distance < tau_merge and (consistent or not reject_inconsistent):
            merged[i] = True
            merged_order.append(i)
            category.put(i, best.rotation)

    # 3. consensus passes and re-pinning onto the anchor
    for _ in range(n_passes):
        flipped = consensus == "joint" and _consensus_pass(searcher, F, anchor, category, R_all, merged_order, won,
                                                           up, anchor_weight)
        fixed = _repin_to_anchor(searcher, F, anchor, category, R_all, merged_order, cycle_tol_deg)
        if not (flipped or fixed):
            break

    scores, dists = np.ones(Y), np.zeros(Y)
    consistency = np.full(Y, np.nan)
    for i in range(Y):
        ref = category.features(exclude="anchor" if i == anchor else i)
        scores[i] = float(searcher.scores(ref, F[i], R_all[i][None])[0])
        dists[i] = searcher.feature_distance(ref, F[i], R_all[i])
        if i in estimates_of:
            consistency[i] = np.mean([rotation_distance_deg(R_all[i], E) < cycle_tol_deg
                                      for _, E in estimates_of[i]])
    return MergeResult(category.features(), R_all, scores, dists, merged, anchor, "robust", tau_merge,
                       [anchor] + order, won, consistency, details)


def merge_meshes(vertices, features, strategy: str = "faithful", **kwargs) -> MergeResult:
    """Dispatch to :func:`merge_faithful` ('faithful', the paper) or :func:`merge_robust` ('robust')."""
    if strategy == "faithful":
        return merge_faithful(vertices, features, **kwargs)
    if strategy == "robust":
        return merge_robust(vertices, features, **kwargs)
    raise ValueError(f"strategy must be 'faithful' or 'robust', got {strategy!r}")


def category_from_alignments(vertices, features, R_anchor_from_i, merged, anchor: int, mode: str = "idw",
                             k: int = 4) -> torch.Tensor:
    """The category mesh of given alignments: the anchor's rows plus every other merged mesh resampled into the
    anchor frame, re-normalised — what :func:`merge_robust`'s running mean holds at its end (equal-weight mean).

    For recomputing a merge with other alignments (e.g. a diagnostic that corrects some of them).

    Args:
        vertices: (K, 3) shared icosphere; features: (Y, K, d) unit rows, mesh i in its own frame.
        R_anchor_from_i: (Y, 3, 3), X_anchor = R·X_i; merged: (Y,) bool, the meshes to average (the anchor always).
        anchor: the mesh whose frame is the category frame. mode, k: resampling (the searcher's default).
    Returns:
        (K, d) float32 unit rows in the anchor frame, torch on the features' device.
    """
    F = _check_features(features)
    R = np.asarray(R_anchor_from_i, np.float64)
    keep = np.asarray(merged, bool)
    if R.shape != (F.shape[0], 3, 3) or keep.shape != (F.shape[0],):
        raise ValueError(f"need (Y, 3, 3) rotations and (Y,) merged flags for Y = {F.shape[0]} meshes, got "
                         f"{R.shape} and {keep.shape}")
    table = SphereNeighbourTable(as_float_tensor(vertices, F.device))
    total = F[anchor].clone()
    for i in np.flatnonzero(keep):
        if i != anchor:
            total = total + aligned_features(table.vertices, F[i], R[i], mode, k, table)
    return unit_rows(total)


def levelling_rotation(R_anchor_from_i, merged) -> np.ndarray:
    """The smallest rotation L that turns the merged instances' mean up axis onto the anchor frame's z.

    Every instance frame is upright only up to its own orbit-calibration error, so the anchor frame — the
    category frame — carries one instance's tilt. Each merged instance's up, seen in the anchor frame (R_i·z),
    is the true up plus that instance's error; their mean (the anchor's own z included; ups more than
    :data:`LEVEL_MAX_TILT_DEG` from the anchor's left out as misaligned) averages the errors out.

    Args:
        R_anchor_from_i: (Y, 3, 3) X_anchor = R·X_i; merged: (Y,) bool.
    Returns:
        (3, 3) float64 L (identity when nothing tilts): the levelled frame is X' = L·X_anchor (vertices and hulls
        turned by L, alignments L·R_anchor_from_i, a hypothesis R becomes R·Lᵀ).
    """
    R = np.asarray(R_anchor_from_i, np.float64)
    ups = R[np.asarray(merged, bool)][:, :, 2]  # R·z
    ups = ups[ups[:, 2] >= np.cos(np.radians(LEVEL_MAX_TILT_DEG))]
    if not len(ups):
        return np.eye(3)
    # one vector pair: scipy returns the shortest-arc rotation (the identity when they are parallel)
    L, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [ups.mean(axis=0)])
    return L.as_matrix()


# ============================================================================ poses and cycles
def compose_view_rotations(view_rotations, R_anchor_from_i) -> np.ndarray:
    """Rotations of mesh i's training views in the anchor frame: ``P_n · R_anchor_from_iᵀ``.

    A view of mesh i maps X_i → camera with P_n; X_i = Rᵀ·X_anchor, so in the anchor frame its rotation is
    P_n·Rᵀ. (The paper writes P'_n = P_n·R* with its R* rotating the anchor onto mesh i, i.e. our Rᵀ.)

    Args:
        view_rotations: (N, 3, 3) mesh-i frame → camera. R_anchor_from_i: (3, 3), X_anchor = R·X_i.
    Returns:
        (N, 3, 3) float64 anchor frame → camera.
    """
    P = np.asarray(view_rotations, np.float64)
    return P @ np.asarray(R_anchor_from_i, np.float64).T
