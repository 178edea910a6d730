"""Rotation math of full-pose IK, checked against scipy's Rotation (an independent implementation)."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mace_ros.errors import InvalidInputError
from mace_ros.world.rotation import as_quaternion, as_rotation_matrix, quaternion_matrices, rotation_error, six_d, so3_log


def _axes(n: int, seed: int) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _exp(v: torch.Tensor) -> np.ndarray:
    return Rotation.from_rotvec(v.double().numpy()).as_matrix()


@pytest.mark.parametrize("dtype, atol", [(torch.float64, 1e-12), (torch.float32, 2e-5)])
def test_log_map_round_trips_random_rotations(dtype, atol):
    r = Rotation.random(5000, random_state=0)
    v = so3_log(torch.tensor(r.as_matrix(), dtype=dtype))
    np.testing.assert_allclose(_exp(v), r.as_matrix(), atol=atol)
    assert (v.norm(dim=1) <= math.pi + 1e-6).all()
    # Away from pi the rotation vector is unique: it must be scipy's.
    away = r.magnitude() < math.pi - 0.01
    np.testing.assert_allclose(v.double().numpy()[away], r.as_rotvec()[away], atol=atol * 10)


@pytest.mark.parametrize("dtype, atol", [(torch.float64, 1e-9), (torch.float32, 1e-5)])
def test_log_map_near_and_at_half_turn(dtype, atol):
    """Where sin(angle) vanishes the skew part carries no axis; the symmetric part must give it."""
    axes = _axes(2000, 1)
    angles = np.concatenate([math.pi - np.logspace(-12, -0.5, 1990), np.full(10, math.pi)])
    rotations = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
    v = so3_log(torch.tensor(rotations, dtype=dtype))
    assert torch.isfinite(v).all()
    np.testing.assert_allclose(_exp(v), rotations, atol=atol)
    np.testing.assert_allclose(v.norm(dim=1).double().numpy(), angles, atol=atol * 10)
    # Axis (up to the sign a half turn leaves free) is the one the rotation was built from.
    cosine = np.abs((v.double().numpy() / v.norm(dim=1, keepdim=True).double().numpy() * axes).sum(1))
    assert (cosine > 1 - 1e-4).all()


def test_log_map_near_identity_and_at_it():
    axes = _axes(1000, 2)
    angles = np.concatenate([np.logspace(-12, -2, 999), [0.0]])
    rotations = torch.tensor(Rotation.from_rotvec(axes * angles[:, None]).as_matrix())
    v = so3_log(rotations)
    assert torch.isfinite(v).all()
    np.testing.assert_allclose(v.numpy(), axes * angles[:, None], atol=1e-15, rtol=1e-9)
    assert so3_log(torch.eye(3)).abs().max() == 0.0
    assert so3_log(torch.eye(3).expand(4, 2, 3, 3)).shape == (4, 2, 3)


def test_rotation_error_is_the_world_frame_difference():
    a, b = Rotation.random(500, random_state=3), Rotation.random(500, random_state=4)
    e = rotation_error(torch.tensor(a.as_matrix()), torch.tensor(b.as_matrix()))
    np.testing.assert_allclose(e.norm(dim=1).numpy(), (a * b.inv()).magnitude(), atol=1e-9)
    # Rotating b by e in the base frame gives a.
    np.testing.assert_allclose((Rotation.from_rotvec(e.numpy()) * b).as_matrix(), a.as_matrix(), atol=1e-9)


def test_quaternions_parse_like_scipy_and_normalise():
    r = Rotation.random(20, random_state=5)
    for quat, matrix in zip(r.as_quat(), r.as_matrix()):
        np.testing.assert_allclose(as_rotation_matrix(torch.tensor(quat), dtype=torch.float64).numpy(), matrix, atol=1e-12)
        np.testing.assert_allclose(as_rotation_matrix(7.5 * quat, dtype=torch.float64).numpy(), matrix, atol=1e-12)
        np.testing.assert_allclose(as_rotation_matrix(-quat, dtype=torch.float64).numpy(), matrix, atol=1e-12)
        np.testing.assert_allclose(as_rotation_matrix(matrix, dtype=torch.float64).numpy(), matrix, atol=1e-12)
    # x, y, z, w order: (0, 0, sin 45°, cos 45°) is a quarter turn about z.
    quarter = as_rotation_matrix([0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)], dtype=torch.float64)
    np.testing.assert_allclose(quarter.numpy(), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    back = as_quaternion(torch.tensor(r.as_matrix()))
    np.testing.assert_allclose(np.abs((back.numpy() * r.as_quat()).sum(1)), 1.0, atol=1e-12)
    assert (back[:, 3] >= 0).all()


@pytest.mark.parametrize("bad", [
    [0.0, 0.0, 0.0, 0.0], [1e-12, 0.0, 0.0, 0.0], [float("nan"), 0.0, 0.0, 1.0], [0.0, float("inf"), 0.0, 1.0],
    [0.0, 0.0, 1.0], np.eye(4).tolist(), (2 * np.eye(3)).tolist(), np.diag([1.0, 1.0, -1.0]).tolist(),
    [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
])
def test_orientations_that_are_not_rotations_raise(bad):
    with pytest.raises(InvalidInputError):
        as_rotation_matrix(torch.tensor(bad))


def test_six_d_is_the_first_two_columns():
    r = torch.tensor(Rotation.random(10, random_state=6).as_matrix())
    s = six_d(r)
    torch.testing.assert_close(s[:, :3], r[:, :, 0])
    torch.testing.assert_close(s[:, 3:], r[:, :, 1])
    # The third column follows: the representation loses nothing.
    torch.testing.assert_close(torch.linalg.cross(s[:, :3], s[:, 3:], dim=1), r[:, :, 2])


def test_quaternions_parsed_together_match_one_by_one_and_name_each_bad_row():
    """A batch's orientations in one call: each good row SciPy's matrix of its normalised quaternion
    (random, non-unit and degenerate-looking ones: a half turn, w = 0), each bad row (NaN, inf, zero)
    its own reason (the one `as_rotation_matrix` raises) and the identity, the others unaffected; no
    rows, no matrices."""
    rng = np.random.default_rng(11)
    good = np.concatenate([Rotation.random(20, random_state=1).as_quat() * rng.uniform(0.1, 5.0, (20, 1)),
                           [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1e-6, 0.0]]])
    bad = np.array([[math.nan, 0, 0, 1], [0, math.inf, 0, 1], [0.0, 0.0, 0.0, 0.0]])
    rows = np.concatenate([good[:5], bad[:1], good[5:], bad[1:]])
    matrices, why = quaternion_matrices(rows)
    assert matrices.shape == (len(rows), 3, 3)
    reasons = dict(enumerate(why))
    bad_rows = [5, len(rows) - 2, len(rows) - 1]
    for k in range(len(rows)):
        if k in bad_rows:
            assert reasons[k] and torch.equal(matrices[k], torch.eye(3))
            with pytest.raises(InvalidInputError) as raised:
                as_rotation_matrix(rows[k])
            assert str(raised.value) == reasons[k]
        else:
            assert reasons[k] == ""
            expected = Rotation.from_quat(rows[k] / np.linalg.norm(rows[k])).as_matrix()
            torch.testing.assert_close(matrices[k], torch.as_tensor(expected, dtype=torch.float32))
    assert "NaN or inf" in why[5] and "zero length" in why[-1]
    empty, none = quaternion_matrices(np.empty((0, 4)))
    assert empty.shape == (0, 3, 3) and none == []
