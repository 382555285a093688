"""The far-view weights: 1 at the input camera, falling smoothly to the far weight opposite it."""

import numpy as np
import pytest

from meshpose.model.view_weights import far_view_weights


def test_one_at_the_input_camera_the_far_weight_opposite_and_smooth_between():
    w = far_view_weights([0.0, 90.0, -90.0, 180.0, -180.0, 360.0, 45.0, 135.0], 0.2)
    assert w.dtype == np.float32 and w.shape == (8,)
    np.testing.assert_allclose(w[:6], [1.0, 0.6, 0.6, 0.2, 0.2, 1.0], atol=1e-6)
    assert 1.0 > w[6] > w[1] > w[7] > w[3]  # falls monotonically with |Δaz|
    np.testing.assert_allclose(far_view_weights(np.linspace(-180, 180, 7), 1.0), 1.0)


def test_rejects_a_far_weight_outside_zero_one():
    with pytest.raises(ValueError, match="far_weight"):
        far_view_weights([0.0], 1.5)
