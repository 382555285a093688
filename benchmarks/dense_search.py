"""The dense pose search that the fast one (``meshpose.inference.search``) replaced, kept to measure against.

Every pose of the grid is scored with ``grid_sample``, the distinct best are refined by Adam through
differentiable projection (``refine_poses``). Used by ``benchmarks/bench_pose_search.py --fast-method dense`` and
by the tests that compare the two.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from meshpose.geometry.pose import canonical_pascal_angles, geodesic_distance, pascal_pose_to_rotmat
from meshpose.geometry.torch_pose import pascal_pose_to_rotmat_t
from meshpose.inference.grid import PoseGrid, camera_params, project_vertices
from meshpose.inference.scoring import (
    clutter_similarity_map,
    sample_maps,
    sample_single_map,
    score_poses,
    similarity_maps,
    visible_mean_score,
)
from meshpose.inference.search import PoseHypothesis, select_distinct_poses

__all__ = ["refine_poses", "estimate_pose_dense"]


def _maps_from(maps, features) -> torch.Tensor:
    """Similarity maps from (K, h, w) maps, or from a (d, h, w) feature map when ``features`` (K, d) is given."""
    if features is None:
        return torch.as_tensor(maps, dtype=torch.float32)
    return similarity_maps(maps, features)


def _score_angles(maps, V, angles, size, focal, distance, bg, background_weight) -> torch.Tensor:
    R = pascal_pose_to_rotmat_t(angles[:, 0], angles[:, 1], angles[:, 2])
    g, vis = project_vertices(V, R, size, focal, distance)                        # (n, K, 2), (n, K)
    g_kn, vis_kn = g.transpose(0, 1), vis.transpose(0, 1)
    sim = sample_maps(maps, g_kn)
    bgs = None if bg is None else sample_single_map(bg, g_kn)
    return visible_mean_score(sim, vis_kn, bgs, background_weight)


def refine_poses(maps, vertices, camera, init_angles, steps: int = 40, lr: float = 0.02, features=None,
                 background_map=None, background_weight: float = 1.0, final_lr_fraction: float = 0.05):
    """Gradient ascent of the vertex-sampled score on (azimuth, elevation, theta) for several starts at once.

    Differentiable path: ``pascal_pose_to_rotmat_t`` → projection → bilinear ``grid_sample`` of the
    similarity maps (the visibility mask is held fixed within a step). Adam with a cosine learning-rate decay
    from ``lr`` to ``lr·final_lr_fraction``; the best iterate of each start is kept.

    Args:
        maps: (K, h, w) similarity maps, or a (d, h, w) feature map when ``features`` (K, d) is given.
        vertices: (K, 3) icosphere, mesh frame. camera: VirtualCamera-like or (S, focal_px, distance).
        init_angles: (k, 3) radians [a, e, θ] starting poses.
        steps, lr: Adam iterations and initial step size (radians).
        background_map, background_weight: as in :func:`score_poses`.
    Returns:
        (angles (k, 3) float64 radians, canonicalised by ``rotmat_to_pascal_pose``; scores (k,) float64).
    """
    S = _maps_from(maps, features)
    device = S.device
    size, focal, distance = camera_params(camera)
    V = torch.as_tensor(np.asarray(vertices) if not isinstance(vertices, torch.Tensor) else vertices,
                        dtype=torch.float32).to(device)
    bg = None if background_map is None else torch.as_tensor(background_map, dtype=torch.float32, device=device)
    angles = torch.tensor(np.asarray(init_angles, np.float64).reshape(-1, 3), dtype=torch.float32, device=device,
                          requires_grad=True)
    with torch.no_grad():
        best_scores = _score_angles(S, V, angles, size, focal, distance, bg, background_weight).clone()
    best_angles = angles.detach().clone()
    opt = torch.optim.Adam([angles], lr=lr)
    for step in range(steps):
        for group in opt.param_groups:
            group["lr"] = lr * (final_lr_fraction + (1 - final_lr_fraction) * 0.5 * (1 + math.cos(math.pi * step
                                                                                                  / max(steps, 1))))
        opt.zero_grad()
        scores = _score_angles(S, V, angles, size, focal, distance, bg, background_weight)
        (-scores.sum()).backward()
        with torch.no_grad():
            better = scores > best_scores
            best_scores = torch.where(better, scores, best_scores)
            best_angles[better] = angles[better]
        opt.step()
    with torch.no_grad():
        final = _score_angles(S, V, angles, size, focal, distance, bg, background_weight)
        better = final > best_scores
        best_scores = torch.where(better, final, best_scores)
        best_angles[better] = angles[better]
    return canonical_pascal_angles(best_angles.double().cpu().numpy()), best_scores.double().cpu().numpy()


def estimate_pose_dense(feature_map, vertices, features, camera, grid: PoseGrid, top_k: int = 3,
                         refine_steps: int = 40, lr: float = 0.02, nms_deg: float = 20.0, n_starts: int | None = None,
                         clutter_features=None, background_weight: float = 1.0) -> list[PoseHypothesis]:
    """The former dense search: every grid pose scored (grid_sample), NMS, Adam refinement (``refine_poses``).

    Args:
        feature_map: (d, h, w) unit feature map of the image. vertices: (K, 3); features: (K, d) unit rows.
        camera: the camera ``grid`` was built for (VirtualCamera-like or (S, focal_px, distance)).
        grid: :class:`PoseGrid` (precomputed once, on the feature map's device: it is moved otherwise).
        top_k: hypotheses returned (distinct: ≥ nms_deg apart on the grid, ≥ nms_deg/2 after refinement).
        refine_steps, lr: Adam refinement (0 steps = grid poses only). nms_deg: NMS radius in degrees.
        n_starts: grid modes refined per round (default 2·top_k). Refined modes that converge within nms_deg/2
            of a better one are dropped and the next grid modes refined, until ``top_k`` distinct ones remain.
        clutter_features: optional (C, d) background features; enables the clutter term of :func:`score_poses`.
    Returns:
        list of :class:`PoseHypothesis`, sorted by score (descending), at most ``top_k``.
    """
    S = similarity_maps(feature_map, features)
    bg = None if clutter_features is None else clutter_similarity_map(feature_map, clutter_features)
    scores = score_poses(S, grid, background_map=bg, background_weight=background_weight, method="grid_sample")
    grid_scores = scores.double().cpu().numpy()
    order = select_distinct_poses(grid.rotations, grid_scores, max(4 * top_k, n_starts or 2 * top_k), nms_deg)
    kept: list[PoseHypothesis] = []
    batch = n_starts or 2 * top_k
    for start in range(0, len(order), batch):
        # refine the next grid modes that are not already explained by a kept (refined) hypothesis
        todo = [i for i in order[start:start + batch]
                if all(geodesic_distance(h.rotation, grid.rotations[i]) >= math.radians(nms_deg / 2) for h in kept)]
        if not todo:
            continue
        init = grid.angles[todo]
        if refine_steps > 0:
            angles, refined = refine_poses(S, vertices, camera, init, steps=refine_steps, lr=lr, background_map=bg,
                                           background_weight=background_weight)
        else:
            angles, refined = init, grid_scores[todo]
        rotations = pascal_pose_to_rotmat(angles[:, 0], angles[:, 1], angles[:, 2])
        candidates = kept + [PoseHypothesis(rotations[n], float(angles[n, 0]), float(angles[n, 1]),
                                            float(angles[n, 2]), float(refined[n])) for n in range(len(todo))]
        candidates.sort(key=lambda h: -h.score)
        kept = []
        for h in candidates:   # drop refined starts that converged onto a better hypothesis
            if all(geodesic_distance(h.rotation, k.rotation) >= math.radians(nms_deg / 2) for k in kept):
                kept.append(h)
        kept = kept[:top_k]
        if len(kept) == top_k:
            break
    return kept
