"""SE2: group laws, matrices, batches, and the one wrap_angle."""

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from linslam.se2 import SE2, between_batch, compose_batch, inverse_batch, wrap_angle

coord = st.floats(-100, 100, allow_nan=False)
angle = st.floats(-10, 10, allow_nan=False)
poses = st.builds(SE2.from_xy_theta, coord, coord, angle)


def close(a: SE2, b: SE2, tol: float = 1e-9) -> bool:
    return (
        abs(a.x - b.x) < tol and abs(a.y - b.y) < tol and abs(wrap_angle(a.theta - b.theta)) < tol
    )


def test_wrap_angle_maps_plus_and_minus_pi_to_minus_pi():
    assert wrap_angle(math.pi) == -math.pi
    assert wrap_angle(-math.pi) == -math.pi
    assert np.allclose(
        wrap_angle(np.array([3 * math.pi, 0.5, -7.0])), [-math.pi, 0.5, -7.0 + 2 * math.pi]
    )


def test_wrap_angle_is_idempotent():
    x = np.linspace(-20, 20, 1001)
    assert np.array_equal(wrap_angle(wrap_angle(x)), wrap_angle(x))


def test_wrap_angle_stays_in_range_where_round_off_bites():
    # Within an ulp or two of ±π and of odd multiples of π the floor can land one turn off.
    ulps = np.arange(-4, 5) * 4.5e-16
    x = np.concatenate([k * math.pi + ulps for k in (-5, -3, -1, 1, 3, 5)])
    w = wrap_angle(x)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    assert np.array_equal(wrap_angle(w), w)
    np.testing.assert_allclose(np.cos(w), np.cos(x), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(x), atol=1e-12)
    assert all(wrap_angle(float(v)) == w_j for v, w_j in zip(x, w, strict=True))


@given(poses, poses, poses)
def test_composition_is_associative(a, b, c):
    assert close((a @ b) @ c, a @ (b @ c), 1e-7)


@given(poses)
def test_inverse_composes_to_identity(a):
    assert close(a @ a.inverse(), SE2.identity())
    assert close(a.inverse() @ a, SE2.identity())


@given(poses, poses)
def test_matrix_form_agrees_with_composition(a, b):
    assert close(SE2.from_matrix(a.as_matrix() @ b.as_matrix()), a @ b, 1e-7)


def test_acting_on_points_matches_the_matrix():
    T = SE2.from_xy_theta(1.0, -2.0, 0.7)
    p = np.array([[0.5, 0.25], [-3.0, 4.0]])
    expected = (T.as_matrix() @ np.c_[p, np.ones(2)].T).T[:, :2]
    assert np.allclose(T @ p, expected)


def test_from_matrix_accepts_a_4x4_pose():
    T = SE2.from_xy_theta(1.0, 2.0, 0.3)
    M = np.eye(4)
    M[:2, :2] = T.as_matrix()[:2, :2]
    M[:2, 3] = [1.0, 2.0]
    assert close(SE2.from_matrix(M), T)


def test_batches_agree_with_the_value_type():
    rng = np.random.default_rng(0)
    A = rng.uniform(-5, 5, (50, 3))
    B = rng.uniform(-5, 5, (50, 3))
    AB = compose_batch(A, B)
    Ainv = inverse_batch(A)
    rel = between_batch(A, B)
    for n in range(50):
        a, b = SE2.from_array(A[n]), SE2.from_array(B[n])
        assert close(SE2.from_array(AB[n]), a @ b)
        assert close(SE2.from_array(Ainv[n]), a.inverse())
        assert close(SE2.from_array(rel[n]), a.inverse() @ b)
