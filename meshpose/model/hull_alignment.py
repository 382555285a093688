"""Aligning instances by the shapes their views carve (an improvement over the paper): front/back labels, then an
optional rigid registration.

The feature alignment of instance meshes (meshpose.model.merge) is right up to a half turn about up and folds
the relative azimuth of two instances into ±90°: an instance mesh is learnt best on the side its input camera
faced, and two meshes agree most when those sides overlap (BENCHMARKS.md, "where the front/back errors come
from"). The silhouettes of an instance's views, at its training poses, carve its visual hull
(meshpose.model.visual_hull), and a car's shape is not front/back symmetric: its cabin sits behind its middle and
its windscreen slopes more than its rear window. A bus's nearly is, and there the verdicts are at chance
(BENCHMARKS.md, "the merge's front/back decided by shape": measured on cars, and one bus seed). The hull is also
blind to paint, where the features' fold comes from.

For every pair of instances, their hulls in the anchor frame are registered by ICP (trimesh) twice: from the
alignments as they are, and with the second hull turned 180° about up; the one left closer (symmetric chamfer
distance) says whether the pair's alignments agree front/back. ICP absorbs the alignments' small tilt and shift
errors, which would otherwise favour "as is". A joint labelling of all instances (the Z2 synchronisation of
meshpose.model.flip_labels, anchor fixed) turns the pairwise verdicts into one flip per instance.

The feature alignments are also coarse (tens of degrees off in the hard world): :func:`registered_rotations`
refines each one by ICP of its hull onto the anchor's.

Whether the hulls can tell front from back at all is measured, not assumed: :func:`front_back_asymmetry` carves an
instance's hull twice, from its even and from its odd views on different voxel grids, and asks how much better the
two fit as they are than turned 180° about up. A car's margin is ~0.07, a bus's ~0.01 (BENCHMARKS.md, "a gate on the
hulls' front/back"); the merge stage uses the hulls only where the median margin over instances clears
``merge.hull_min_asymmetry``. The statistic does not see how far instances differ from each other: an aeroplane's hull
is asymmetric (~0.1) but two aeroplanes' hulls agree on their front/back for only 65–73 % of pairs, and there the hulls
hurt (three validation seeds). No ground truth is read.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from meshpose.geometry.pose import geodesic_distance
from meshpose.model.alignment import flip_about_up
from meshpose.model.flip_labels import solve_flip_labels
from meshpose.model.visual_hull import hull_points
from meshpose.progress import progress_bar

__all__ = ["chamfer_distance", "pair_flip_costs", "front_back_margin", "front_back_asymmetry",
           "hulls_tell_front_from_back", "hull_flip_labels", "registered_rotations", "hull_aligned"]


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric chamfer distance: mean nearest-neighbour distance a→b plus b→a. a: (P, 3), b: (Q, 3), units of
    the points."""
    return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def pair_flip_costs(points_a: np.ndarray, points_b: np.ndarray, up=(0.0, 0.0, 1.0),
                    max_iterations: int = 30) -> np.ndarray:
    """Chamfer distance left between hull a and hull b after ICP (rigid, no scale, no reflection) from b as it is
    and from b turned 180° about ``up`` through the origin.

    Args:
        points_a, points_b: (P, 3), (Q, 3) float hull points, both in the anchor frame (origin = object centre).
        up: (3,) the frame's up axis.
    Returns:
        (2,) float64 [as is, turned] distances (object units); the smaller one is the better front/back guess.
    """
    a = np.asarray(points_a, np.float64)
    costs = np.empty(2)
    for k, start in enumerate((np.eye(3), flip_about_up(np.eye(3), up))):
        _, moved = _icp(a, points_b, start, max_iterations)
        costs[k] = chamfer_distance(a, moved)
    return costs


def front_back_margin(costs: np.ndarray) -> np.ndarray:
    """(turned − as is) / (turned + as is) of :func:`pair_flip_costs` results, costs (..., 2) → (...): > 0 where
    "as is" fits better, in (−1, 1), scale-free."""
    costs = np.asarray(costs, np.float64)
    return (costs[..., 1] - costs[..., 0]) / (costs[..., 1] + costs[..., 0])


def front_back_asymmetry(masks: np.ndarray, rotations, image_size: int, focal_px: float, distance: float) -> float:
    """How far one view set's carved hull tells its front from its back, against its own carving noise.

    The hull of the even views (40 voxels a side) and the hull of the odd views (37: the voxel centres do not
    coincide, so "as is" is not favoured by the grid) are two noisy carvings of one shape in one frame; the result
    is their :func:`front_back_margin`: near 0 for a front/back symmetric shape (or hulls too noisy to show it),
    larger the more the back differs from the front.

    Args:
        masks: (M, S', S') bool silhouettes; rotations: (M, 3, 3) frame → camera of the virtual camera
            (image_size, focal_px, distance), as for ``visual_hull.hull_points``.
    Returns:
        the margin, float; NaN when fewer than 6 views or either hull is empty.
    """
    rotations = np.asarray(rotations, np.float64)
    if len(masks) < 6:
        return float("nan")
    even = hull_points(masks[0::2], rotations[0::2], image_size, focal_px, distance, grid=40)
    odd = hull_points(masks[1::2], rotations[1::2], image_size, focal_px, distance, grid=37)
    if len(even) == 0 or len(odd) == 0:
        return float("nan")
    return float(front_back_margin(pair_flip_costs(even, odd)))


def hulls_tell_front_from_back(asymmetry: np.ndarray, min_asymmetry: float) -> tuple[bool, float]:
    """Whether the hulls are to decide front/back, and the median it was decided on.

    Args:
        asymmetry: (Y,) :func:`front_back_asymmetry` values, NaN where not measured.
        min_asymmetry: the median of the finite values must reach it; 0 (or less) always says yes.
    Returns:
        (decision, median of the finite values; NaN and "no" unless the threshold is 0, when none is finite).
    """
    finite = np.asarray(asymmetry, np.float64)
    finite = finite[np.isfinite(finite)]
    median = float(np.median(finite)) if len(finite) else float("nan")
    return min_asymmetry <= 0.0 or median >= min_asymmetry, median


def _icp(reference: np.ndarray, points: np.ndarray, start: np.ndarray, max_iterations: int):
    """trimesh's rigid ICP of ``points`` onto ``reference`` from rotation ``start`` (3, 3): (4, 4) transform,
    moved points (P, 3)."""
    initial = np.eye(4)
    initial[:3, :3] = start
    matrix, moved, _ = trimesh.registration.icp(np.asarray(points, np.float64), np.asarray(reference, np.float64),
                                                initial=initial, max_iterations=max_iterations, reflection=False,
                                                translation=True, scale=False)
    return matrix, moved


def hull_flip_labels(points: Sequence[np.ndarray], anchor: int, up=(0.0, 0.0, 1.0),
                     max_iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Which instances to turn 180° about up so that all hulls agree front/back with the anchor's.

    Args:
        points: Y arrays (P_i, 3) float, each instance's hull points in the anchor frame (its alignment applied);
            an empty array leaves that instance out (never flipped).
        anchor: index of the instance whose frame is kept.
    Returns:
        flips: (Y,) bool, True where the instance's alignment should be turned (R ← F·R, ``flip_about_up``);
        costs: (Y, Y, 2) float64 pairwise [as is, turned] chamfer distances (NaN where not computed).
    """
    Y = len(points)
    costs = np.full((Y, Y, 2), np.nan)
    usable = [i for i in range(Y) if len(points[i]) > 0]
    if anchor not in usable:
        return np.zeros(Y, bool), costs
    order = [anchor] + [i for i in usable if i != anchor]   # solve_flip_labels fixes node 0
    n = len(order)
    agreement = np.zeros((n, 2, n, 2))
    with progress_bar("hull front/back pairs", total=n * (n - 1) // 2) as advance:
        for p in range(n):
            for q in range(p + 1, n):
                i, j = order[p], order[q]
                c = pair_flip_costs(points[i], points[j], up, max_iterations)
                costs[i, j] = costs[j, i] = c
                for a in (0, 1):
                    for b in (0, 1):
                        agreement[p, a, q, b] = agreement[q, b, p, a] = -c[a ^ b]
                advance()
    labels = solve_flip_labels(agreement) if n > 1 else np.zeros(1, np.int64)
    flips = np.zeros(Y, bool)
    flips[order] = labels.astype(bool)
    return flips, costs


def registered_rotations(points: Sequence[np.ndarray], anchor: int, max_iterations: int = 30) -> np.ndarray:
    """The rotation that ICP (rigid, shift allowed) adds to bring each hull onto the anchor's.

    Args:
        points: Y arrays (P_i, 3) float, hull points in the anchor frame (alignments and flips applied); an empty
            array (or the anchor) gets the identity.
    Returns:
        (Y, 3, 3) float64 D_i: the refined alignment is D_i·R_anchor_from_i (the shift is dropped: every frame is
        centred on its object).
    """
    out = np.tile(np.eye(3), (len(points), 1, 1))
    if len(points[anchor]) == 0:
        return out
    for i, p in enumerate(points):
        if i != anchor and len(p) > 0:
            out[i] = _icp(points[anchor], p, np.eye(3), max_iterations)[0][:3, :3]
    return out


def hull_aligned(hulls: Sequence[np.ndarray], rotations: np.ndarray, anchor: int,
                 register: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Alignments turned front/back (:func:`hull_flip_labels`) and, with ``register``, refined
    (:func:`registered_rotations`) so that the instances' hulls agree in the anchor frame.

    Args:
        hulls: Y arrays (P_i, 3) float, each instance's hull in its own frame (empty: left as it is).
        rotations: (Y, 3, 3) float R_anchor_from_i.
    Returns:
        rotations (Y, 3, 3) float64, turned (Y,) bool (180° about up), registration (Y,) float64 degrees of the
        rotation ICP added (0 without ``register``).
    """
    R = np.asarray(rotations, np.float64)
    turned, _ = hull_flip_labels([h @ r.T for h, r in zip(hulls, R, strict=True)], anchor)
    R = np.where(turned[:, None, None], flip_about_up(R), R)
    degrees = np.zeros(len(R))
    if register:
        added = registered_rotations([h @ r.T for h, r in zip(hulls, R, strict=True)], anchor)
        R = added @ R
        degrees = np.degrees(geodesic_distance(np.eye(3), added))
    return R, turned, degrees
