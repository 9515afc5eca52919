"""Rotation conversions shared by the sim and the real robot, at every angle (a half turn too).

Property tests (hypothesis) round-trip random rotations, with angles drawn both over [0, pi]
and within 1e-6 of pi, where a rotation vector's axis is easiest to get wrong. Expected
matrices come from Rodrigues' formula written out here, not from the code under test.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mpreg.runner.aubo import (
    matrix_to_quat_wxyz,
    matrix_to_rpy,
    rotation_angle,
    rpy_to_matrix,
)
from mpreg.sim import spaces

PROPS = settings(max_examples=300, deadline=None)


def rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit axis, written out independently of the code under test."""
    k = np.asarray(axis, dtype=float)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion [w, x, y, z]."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


unit = st.floats(-1.0, 1.0, allow_nan=False)
axes = (
    st.tuples(unit, unit, unit)
    .map(np.array)
    .filter(lambda v: np.linalg.norm(v) > 0.1)
    .map(lambda v: v / np.linalg.norm(v))
)
# angles strictly below pi: the rotation vector is unique there
near_pi = st.floats(1e-12, 1e-6).map(lambda d: math.pi - d)
angles = st.one_of(st.floats(0.0, math.pi - 1e-12), near_pi)
rotations = st.tuples(axes, st.one_of(angles, st.just(math.pi))).map(lambda t: rodrigues(*t))


def test_a_rotation_just_outside_the_old_half_turn_band_round_trips():
    """Hypothesis's find: 1.6 mrad short of a half turn the closed form was off by 5e-10."""
    r = rodrigues(np.array([0.0, 1.0, 1.0]) / math.sqrt(2.0), 3.1399995416513793)
    np.testing.assert_allclose(
        spaces.matrix_from_rotvec(spaces.rotvec_from_matrix(r)), r, atol=1e-10
    )


def test_half_turn_keeps_the_axis_signs():
    """The issue's case: a near half turn about (1, -1, 0) came back about (1, 1, 0)."""
    for delta in (0.0, 1e-9, 1e-7, 5e-7, 1e-6):
        for sx, sy, sz in [(1, -1, 0), (1, 1, 0), (-1, 0, 1), (1, -1, 1), (-1, -1, 1)]:
            axis = np.array([sx, sy, sz], float) / math.sqrt(sx * sx + sy * sy + sz * sz)
            ang = math.pi - delta
            got = spaces.rotvec_from_matrix(rodrigues(axis, ang))
            assert np.isclose(np.linalg.norm(got), ang, atol=1e-9)
            if delta > 0:
                np.testing.assert_allclose(got, axis * ang, atol=1e-8)
            else:  # exactly pi: v and -v are the same rotation
                assert min(np.abs(got - axis * ang).max(), np.abs(got + axis * ang).max()) < 1e-8
    got = spaces.rotvec_from_matrix(rodrigues(np.array([1, -1, 0]) / math.sqrt(2), math.pi - 1e-7))
    assert got[0] > 2.2 and got[1] < -2.2 and abs(got[2]) < 1e-9


@PROPS
@given(axes, angles)
def test_rotvec_round_trips(axis, angle):
    rotvec = spaces.rotvec_from_matrix(rodrigues(axis, angle))
    np.testing.assert_allclose(rotvec, axis * angle, atol=1e-8)
    expected = Rotation.from_rotvec(axis * angle).as_matrix()
    np.testing.assert_allclose(spaces.matrix_from_rotvec(axis * angle), expected, atol=1e-12)


@PROPS
@given(rotations)
def test_matrix_round_trips_through_rotvec(r):
    v = spaces.rotvec_from_matrix(r)
    assert np.linalg.norm(v) <= math.pi + 1e-12
    np.testing.assert_allclose(spaces.matrix_from_rotvec(v), r, atol=1e-10)


@PROPS
@given(axes, angles)
def test_decoded_rotation_points_along_the_commanded_axis(axis, angle):
    """decode_action (sim and robot) keeps the increment's direction, clamped in size."""
    a = spaces.make_action().astype(float)  # float64: float32 cannot resolve 1e-6 from pi
    a[spaces.ROTATION] = spaces.rot6d_from_matrix(rodrigues(axis, angle))
    act = spaces.decode_action(a)
    n = np.linalg.norm(act.rotation)
    assert n <= spaces.MAX_ROTATION_STEP + 1e-12
    if angle > 1e-6:
        np.testing.assert_allclose(act.rotation / n, axis, atol=1e-6)
        assert np.isclose(n, min(angle, spaces.MAX_ROTATION_STEP), atol=1e-8)


@PROPS
@given(rotations, rotations)
def test_next_target_is_the_increment_applied(r0, r_rel):
    """With no lead limit, the returned rotation vector takes the old target to the new one."""
    act = spaces.DecodedAction(np.zeros(3), spaces.rotvec_from_matrix(r_rel), 0.0, False)
    _, r1, rv = spaces.next_target(np.zeros(3), r0, np.zeros(3), r0, act, 1.0, 10.0)
    np.testing.assert_allclose(r1, r_rel @ r0, atol=1e-10)
    np.testing.assert_allclose(spaces.matrix_from_rotvec(rv) @ r0, r1, atol=1e-9)


def rz_ry_rx(rx: float, ry: float, rz: float) -> np.ndarray:
    """AUBO's convention, composed from elementary rotations."""
    return (
        rodrigues(np.array([0, 0, 1.0]), rz)
        @ rodrigues(np.array([0, 1.0, 0]), ry)
        @ rodrigues(np.array([1.0, 0, 0]), rx)
    )


@PROPS
@given(
    st.floats(-math.pi, math.pi), st.floats(-math.pi / 2, math.pi / 2), st.floats(-math.pi, math.pi)
)
def test_aubo_rpy_is_rz_ry_rx_and_round_trips(rx, ry, rz):
    r = rpy_to_matrix([rx, ry, rz])
    np.testing.assert_allclose(r, rz_ry_rx(rx, ry, rz), atol=1e-12)
    np.testing.assert_allclose(rpy_to_matrix(matrix_to_rpy(r)), r, atol=1e-9)


@PROPS
@given(rotations)
def test_aubo_matrix_to_rpy_round_trips(r):
    rpy = matrix_to_rpy(r)
    assert -math.pi / 2 - 1e-12 <= rpy[1] <= math.pi / 2 + 1e-12
    np.testing.assert_allclose(rpy_to_matrix(rpy), r, atol=1e-9)


def test_aubo_matrix_to_rpy_near_gimbal_lock():
    # hypothesis found rodrigues([1, 0, 1] / sqrt 2, 3.14159252908678): 8.8e-8 rad from the
    # lock, where forcing ry = ±pi/2 lost 8.8e-8; every distance from the lock round-trips
    cases = [rodrigues(np.array([1.0, 0.0, 1.0]) / math.sqrt(2), 3.14159252908678)]
    for e in 10.0 ** -np.arange(2, 18):
        for sign in (1, -1):
            cases.append(rz_ry_rx(0.7, sign * (math.pi / 2 - e), -2.3))
    for r in cases:
        np.testing.assert_allclose(rpy_to_matrix(matrix_to_rpy(r)), r, atol=1e-11)


def test_aubo_rpy_at_gimbal_lock():
    for ry in (math.pi / 2, -math.pi / 2):
        r = rz_ry_rx(0.3, ry, -1.1)
        rpy = matrix_to_rpy(r)
        assert rpy[0] == 0.0 and np.isclose(rpy[1], ry)
        np.testing.assert_allclose(rpy_to_matrix(rpy), r, atol=1e-9)


@PROPS
@given(rotations)
def test_aubo_quaternion_round_trips(r):
    q = matrix_to_quat_wxyz(r)
    assert np.isclose(np.linalg.norm(q), 1.0) and q[0] >= 0.0
    np.testing.assert_allclose(quat_matrix(q), r, atol=1e-10)


@PROPS
@given(rotations, axes, angles)
def test_aubo_rotation_angle(r, axis, angle):
    assert np.isclose(rotation_angle(rodrigues(axis, angle) @ r, r), angle, atol=1e-8)
