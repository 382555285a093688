import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from meshpose.metrics import alignment_from_one, oracle_alignment, rotation_errors_deg, summarize_errors


def test_errors_match_scipy_and_missing_counts_as_180():
    R1, R2 = Rotation.random(20, random_state=1), Rotation.random(20, random_state=2)
    ref = np.degrees((R1.inv() * R2).magnitude())
    np.testing.assert_allclose(rotation_errors_deg(R1.as_matrix(), R2.as_matrix()), ref, atol=1e-6)
    pred = R1.as_matrix().copy()
    pred[3] = np.nan
    assert rotation_errors_deg(pred, R2.as_matrix())[3] == 180.0


def test_summary_thresholds_are_strict():
    s = summarize_errors([5.0, 10.0, 29.9, 30.0, 100.0])
    assert s == {"acc30": 0.6, "acc10": 0.2, "median_deg": 29.9, "count": 5}


def test_alignment_from_one_recovers_a_fixed_frame_change():
    A = Rotation.from_euler("zyx", [40, -20, 170], degrees=True).as_matrix()
    R_gt = Rotation.random(10, random_state=3).as_matrix()
    R_pred = R_gt @ A.T  # the learned frame differs from the object frame by A
    A_hat = alignment_from_one(R_pred[0], R_gt[0], "rotation")
    np.testing.assert_allclose(rotation_errors_deg(R_pred @ A_hat, R_gt), 0, atol=1e-5)
    np.testing.assert_allclose(oracle_alignment(R_pred, R_gt), A, atol=1e-9)


def test_yaw_alignment_keeps_the_turn_about_up_and_leaves_the_aligners_tilt_out():
    """Frames that differ by a turn about up: 'rotation' passes the aligner's own elevation error to every image
    it aligns, 'yaw' fixes the turn and nothing else; both recover an exact prediction's frame change."""
    from meshpose.geometry.so3 import nearest_turn_about_up
    from meshpose.metrics import acc30_over_aligners

    A = Rotation.from_euler("z", 75, degrees=True).as_matrix()
    R_gt = Rotation.random(12, random_state=4).as_matrix()
    R_pred = R_gt @ A.T
    for kind in ("rotation", "yaw"):
        np.testing.assert_allclose(alignment_from_one(R_pred[0], R_gt[0], kind), A, atol=1e-12)
    tilted = Rotation.from_euler("x", 35, degrees=True).as_matrix() @ R_pred[0]   # the aligner's elevation error
    full = rotation_errors_deg(R_pred[1:] @ alignment_from_one(tilted, R_gt[0], "rotation"), R_gt[1:])
    yaw = rotation_errors_deg(R_pred[1:] @ alignment_from_one(tilted, R_gt[0], "yaw"), R_gt[1:])
    np.testing.assert_allclose(full, 35.0, atol=1e-6)                 # every image inherits it
    assert yaw.max() < 0.5 * full.min()
    B = Rotation.from_euler("zx", [-120, 20], degrees=True).as_matrix()
    np.testing.assert_allclose(nearest_turn_about_up(B), Rotation.from_euler("z", -120, degrees=True).as_matrix(),
                               atol=1e-12)
    R_noisy = R_pred.copy()
    R_noisy[:4] = Rotation.from_euler("x", 35, degrees=True).as_matrix() @ R_noisy[:4]
    assert acc30_over_aligners(R_noisy, R_gt, "yaw")[0] > acc30_over_aligners(R_noisy, R_gt, "rotation")[0]
    with pytest.raises(ValueError, match="alignment kind"):
        alignment_from_one(R_pred[0], R_gt[0], "tilt")
