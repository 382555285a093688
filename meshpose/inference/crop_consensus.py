"""Choosing among the crops of one box by the pose most of them agree on (box crops: a given box or a segmentation).

A box says little about the object's scale and centre in the virtual camera (a car's box from the front is shorter
than from the side; its origin need not project to the box's centre), so the predictor crops the box at several
fits and centre shifts and searches each crop. Taking the crop whose best hypothesis scores highest lets one odd
crop win with a pose — often the object turned 180° — that no neighbouring crop finds: the maximum of many noisy
scores. :func:`consensus_choice` instead lets every crop vote for the pose it found, weighted by how well it
scored, and keeps the best-scoring crop among those that found the winning pose.
"""

from __future__ import annotations

import numpy as np

from meshpose.geometry.pose import geodesic_distance

__all__ = ["consensus_choice"]


def consensus_choice(rotations: np.ndarray, scores: np.ndarray, temperature: float, radius_deg: float) -> int:
    """The index of the crop to keep.

    rotations: (n, 3, 3) each crop's best hypothesis (model frame → the crop's camera; every crop of one box shares
    the camera's orientation, so the rotations compare directly); scores: (n,) their scores (non-finite: a crop
    with no hypothesis, which neither votes nor wins). Crop j votes with weight ``exp((score_j − max) /
    temperature)`` for every crop whose pose lies within ``radius_deg`` of its own; the crop with the most weight
    names the winning pose, and of the crops within ``radius_deg`` of it the best-scoring one is returned.
    ``temperature`` → 0 gives the highest score's crop back. ValueError when no crop has a finite score."""
    s = np.asarray(scores, np.float64).reshape(-1)
    finite = np.flatnonzero(np.isfinite(s))
    if len(finite) == 0:
        raise ValueError("no crop has a hypothesis to vote with")
    if temperature <= 0 or radius_deg <= 0:
        raise ValueError(f"temperature and radius_deg must be > 0, got {temperature}, {radius_deg}")
    R = np.asarray(rotations, np.float64)[finite]
    near = np.degrees(geodesic_distance(R[:, None], R[None])) < radius_deg              # (m, m), symmetric
    weight = np.exp((s[finite] - s[finite].max()) / temperature)
    support = near @ weight
    members = np.flatnonzero(near[np.argmax(support)])
    return int(finite[members[np.argmax(s[finite][members])]])
