"""Property-based tests of the pose conventions (docs/ARCHITECTURE.md): round trips, angle wrapping, the gimbal cases
el = ±90°. (The Parquet/NPZ codecs have theirs in tests/schemas: test_schemas_npz, test_schemas_rows,
test_schemas_manifest.)"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from meshpose.geometry.pose import (
    geodesic_distance,
    pascal_pose_to_camera_center,
    pascal_pose_to_extrinsics,
    pascal_pose_to_rotmat,
    rotmat_to_pascal_pose,
    wrap_angle,
)
from meshpose.geometry.views import nominal_view_rotmat, orbit_pose, zero123_pose_vector

PI = np.pi
SETTINGS = settings(max_examples=150, deadline=None)
# Attainable precision: near a pole the split of the rotation about z into azimuth and theta is ill-conditioned,
# and rotmat_to_pascal_pose switches to the pole formula below cos e = 1e-6 (which costs up to ~cos e).
R_TOL = {np.float64: 1e-5, np.float32: 5e-4}

angle = st.floats(-20.0, 20.0, allow_nan=False, allow_infinity=False)  # radians, several turns either way
elevation = st.floats(-PI / 2, PI / 2, allow_nan=False)
pole = st.sampled_from([PI / 2, -PI / 2])
dtypes = st.sampled_from([np.float32, np.float64])


@st.composite
def rotations(draw):
    """Any rotation: a unit quaternion (the degenerate draws are nudged), plus the axis-aligned ones."""
    special = draw(st.booleans())
    if special:
        q = draw(st.sampled_from([(1, 0, 0, 0), (0, 1, 0, 0), (0, 0, 1, 0), (0, 0, 0, 1), (1, 1, 0, 0),
                                  (1, 0, 1, 0), (1, 0, 0, 1), (1, -1, 0, 0)]))
    else:
        q = draw(st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4))
    q = np.asarray(q, float)
    if np.linalg.norm(q) < 1e-3:
        q = q + np.array([1.0, 0, 0, 0])
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _close_angle(x, y, atol):
    assert abs(float(wrap_angle(np.float64(x) - np.float64(y)))) <= atol, (x, y)


@SETTINGS
@given(a=angle, e=elevation, t=angle, dtype=dtypes)
def test_rotmat_is_a_proper_rotation(a, e, t, dtype):
    R = pascal_pose_to_rotmat(dtype(a), dtype(e), dtype(t))
    assert R.dtype == dtype
    tol = 1e-5 if dtype == np.float32 else 1e-12
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=tol)
    assert abs(np.linalg.det(R.astype(np.float64)) - 1.0) < tol


@SETTINGS
@given(a=angle, e=st.floats(-PI / 2 + 1e-3, PI / 2 - 1e-3), t=angle)
def test_angles_round_trip_into_their_canonical_ranges(a, e, t):
    a2, e2, t2 = rotmat_to_pascal_pose(pascal_pose_to_rotmat(a, e, t))
    # closed ranges here: the open ends are pinned by test_canonical_ranges_are_half_open (xfail) below
    assert 0.0 <= a2 <= 2 * PI and -PI / 2 <= e2 <= PI / 2 and -PI <= t2 <= PI
    _close_angle(a2, a, 1e-8)
    assert abs(e2 - e) < 1e-8
    _close_angle(t2, t, 1e-8)


@SETTINGS
@given(R=rotations(), dtype=dtypes)
def test_any_rotation_round_trips_through_the_angles(R, dtype):
    R = R.astype(dtype)
    a, e, t = rotmat_to_pascal_pose(R)
    assert a.dtype == e.dtype == t.dtype == dtype
    assert np.all(np.isfinite([a, e, t]))
    np.testing.assert_allclose(pascal_pose_to_rotmat(a, e, t), R, atol=R_TOL[dtype])


@SETTINGS
@given(a=angle, e=pole, t=angle, delta=angle)
def test_at_the_poles_azimuth_and_theta_are_coupled(a, e, t, delta):
    """el = +90°: R = Rz(θ − a), only θ − a matters; el = −90°: R = Rz(θ + a)·Rx(−π), only θ + a matters."""
    R = pascal_pose_to_rotmat(a, e, t)
    coupled = pascal_pose_to_rotmat(a + delta, e, t + delta if e > 0 else t - delta)
    np.testing.assert_allclose(coupled, R, atol=1e-9)
    a2, e2, t2 = rotmat_to_pascal_pose(R)
    assert a2 == 0.0 and e2 == e  # the documented choice: azimuth 0 at the poles, exactly ±π/2
    np.testing.assert_allclose(pascal_pose_to_rotmat(a2, e2, t2), R, atol=1e-9)
    # the camera is straight above / below the object whatever the azimuth
    np.testing.assert_allclose(pascal_pose_to_camera_center(a, e, 2.0), [0.0, 0.0, 2.0 * np.sign(e)], atol=1e-9)


@SETTINGS
@given(a=angle, eps=st.floats(1e-12, 1e-3), sign=st.sampled_from([1.0, -1.0]), t=angle, dtype=dtypes)
def test_just_off_the_poles_the_rotation_still_round_trips(a, eps, sign, t, dtype):
    R = pascal_pose_to_rotmat(a, sign * (PI / 2 - eps), t).astype(dtype)
    np.testing.assert_allclose(pascal_pose_to_rotmat(*rotmat_to_pascal_pose(R)), R, atol=R_TOL[dtype])


@SETTINGS
@given(a=angle, e=st.floats(PI / 2, PI, exclude_min=True), t=angle)
def test_an_orbit_over_the_pole_equals_the_flipped_pose(a, e, t):
    """Zero-1-to-3's true orbit can pass over the top (el₀ + Δel > 90°): (a, e, θ) ≡ (a + π, π − e, θ + π)."""
    np.testing.assert_allclose(pascal_pose_to_rotmat(a, e, t), pascal_pose_to_rotmat(a + PI, PI - e, t + PI),
                               atol=1e-9)
    a2, e2, t2 = rotmat_to_pascal_pose(pascal_pose_to_rotmat(a, e, t))
    assert -PI / 2 <= e2 <= PI / 2
    np.testing.assert_allclose(pascal_pose_to_rotmat(a2, e2, t2), pascal_pose_to_rotmat(a, e, t), atol=1e-5)


@SETTINGS
@given(a=angle, e=elevation, t=angle, d=st.floats(0.1, 100))
def test_camera_centre_is_the_third_row_times_distance(a, e, t, d):
    R, tr = pascal_pose_to_extrinsics(a, e, t, d)
    C = pascal_pose_to_camera_center(a, e, d)
    np.testing.assert_allclose(C, d * R[2], atol=1e-9 * d)
    np.testing.assert_allclose(R @ C, [0.0, 0.0, d], atol=1e-9 * d)
    np.testing.assert_allclose(tr, [0.0, 0.0, -d], atol=1e-9 * d)


@SETTINGS
@given(x=st.floats(-1e4, 1e4, allow_nan=False), dtype=dtypes)
def test_wrap_angle_lands_in_minus_pi_to_pi_and_differs_by_whole_turns(x, dtype):
    w = wrap_angle(dtype(x))
    assert w.dtype == dtype
    tol = 1e-6 * max(1.0, abs(x)) if dtype == np.float32 else 1e-12 * max(1.0, abs(x))
    assert -PI - tol < float(w) <= PI + tol
    turns = (np.float64(x) - np.float64(w)) / (2 * PI)
    assert abs(turns - round(turns)) < 10 * tol
    assert float(wrap_angle(w)) == pytest.approx(float(w), abs=10 * tol)  # idempotent


@pytest.mark.parametrize("x", [PI, -PI, 3 * PI, -3 * PI, 0.0, 2 * PI, -2 * PI])
def test_wrap_angle_edges(x):
    expected = PI if np.isclose(abs(x) % (2 * PI), PI) else 0.0
    assert float(wrap_angle(x)) == pytest.approx(expected, abs=1e-12)


@SETTINGS
@given(a=angle, e=elevation, t=angle, ka=st.integers(-3, 3), kt=st.integers(-3, 3))
def test_whole_turns_do_not_change_the_rotation(a, e, t, ka, kt):
    np.testing.assert_allclose(pascal_pose_to_rotmat(a + 2 * PI * ka, e, t + 2 * PI * kt),
                               pascal_pose_to_rotmat(a, e, t), atol=1e-9)


@SETTINGS
@given(R1=rotations(), R2=rotations(), Q=rotations())
def test_geodesic_distance_is_a_metric_invariant_to_a_common_rotation(R1, R2, Q):
    d = geodesic_distance(R1, R2)
    assert 0.0 <= d <= PI
    assert d == pytest.approx(geodesic_distance(R2, R1), abs=1e-7)
    assert geodesic_distance(R1, R1) < 1e-7
    assert geodesic_distance(Q @ R1, Q @ R2) == pytest.approx(d, abs=2e-7)
    assert d <= geodesic_distance(R1, Q) + geodesic_distance(Q, R2) + 1e-7


@SETTINGS
@given(a=angle, e=elevation, t=angle)
def test_torch_and_numpy_rotations_agree(a, e, t):
    import torch

    from meshpose.geometry.torch_pose import pascal_pose_to_rotmat_t

    R_t = pascal_pose_to_rotmat_t(*(torch.tensor(v, dtype=torch.float64) for v in (a, e, t)))
    np.testing.assert_allclose(R_t.numpy(), pascal_pose_to_rotmat(a, e, t), atol=1e-12)


@SETTINGS
@given(daz=st.floats(-PI, PI), del_=st.floats(-PI / 4, PI / 4))
def test_zero123_pose_vector_and_nominal_pose(daz, del_):
    """[Δpolar = −Δel, sin Δaz, cos Δaz, Δr]; the nominal pose is the LookAt pose (Δaz, Δel, 0); the true orbit
    from el₀ = 0, θ₀ = 0 is that same pose."""
    v = zero123_pose_vector(daz, del_)
    assert v.dtype == np.float32
    assert v[0] == pytest.approx(-del_, abs=1e-6)
    _close_angle(np.arctan2(v[1], v[2]), daz, 1e-6)
    nominal = nominal_view_rotmat(daz, del_)
    np.testing.assert_allclose(nominal, pascal_pose_to_rotmat(daz, del_, 0.0), atol=1e-12)
    np.testing.assert_allclose(pascal_pose_to_rotmat(*orbit_pose(0.0, 0.0, 0.0, daz, del_)), nominal, atol=1e-12)


@pytest.mark.parametrize(("a", "t"), [(-1e-17, 0.1), (-3.3e-126, 0.0), (2 * PI, 0.1), (0.3, -PI)])
def test_canonical_ranges_are_half_open(a, t):
    a2, _, t2 = rotmat_to_pascal_pose(pascal_pose_to_rotmat(a, 0.2, t))
    assert 0.0 <= a2 < 2 * PI and -PI < t2 <= PI


def test_wrap_angle_never_returns_minus_pi():
    x = np.array([np.nextafter(PI, 4.0), PI + 1e-15, -PI, 3 * PI, 5 * PI + 1e-15])
    assert np.all(wrap_angle(x) > -PI)
