"""meshpose.inference.crop_consensus: the crop kept is the best-scoring one of the pose most crops found."""

from __future__ import annotations

import numpy as np
import pytest

from meshpose.geometry.pose import geodesic_distance, pascal_pose_to_rotmat
from meshpose.inference.crop_consensus import consensus_choice


def _poses(azimuths_deg):
    return np.stack([pascal_pose_to_rotmat(np.radians(a), 0.2, 0.0) for a in azimuths_deg])


def test_the_vote_s_pairwise_angles_are_the_geodesic_distances():
    R = _poses([0.0, 10.0, 180.0])
    angles = np.degrees(geodesic_distance(R[:, None], R[None]))   # as consensus_choice compares its crops
    np.testing.assert_allclose(angles, [[0, 10, 180], [10, 0, 170], [180, 170, 0]], atol=1e-5)


def test_many_crops_agreeing_beat_one_odd_crop_with_the_highest_score():
    # four crops found the car near azimuth 30° (scores 3.90–3.95), one found it turned (3.97)
    rotations = _poses([30.0, 33.0, 180.0 + 30.0, 28.0, 31.0])
    scores = np.array([3.90, 3.95, 3.97, 3.92, 3.91])
    assert consensus_choice(rotations, scores, temperature=0.1, radius_deg=15.0) == 1  # the agreeing crops' best
    # a low temperature trusts the scores alone: the highest one wins again
    assert consensus_choice(rotations, scores, temperature=1e-4, radius_deg=15.0) == 2


def test_a_far_better_score_outvotes_the_crowd():
    rotations = _poses([30.0, 33.0, 210.0, 28.0])
    scores = np.array([3.0, 3.0, 4.0, 3.0])  # 1.0 above the others: each of their votes weighs e^-10
    assert consensus_choice(rotations, scores, temperature=0.1, radius_deg=15.0) == 2


def test_crops_without_a_hypothesis_neither_vote_nor_win():
    rotations = _poses([30.0, 210.0, 212.0, 31.0])
    scores = np.array([3.9, -np.inf, np.nan, 3.8])
    assert consensus_choice(rotations, scores, temperature=0.1, radius_deg=15.0) == 0
    with pytest.raises(ValueError, match="no crop"):
        consensus_choice(rotations, np.full(4, -np.inf), temperature=0.1, radius_deg=15.0)
    with pytest.raises(ValueError, match="> 0"):
        consensus_choice(rotations, scores, temperature=0.0, radius_deg=15.0)
