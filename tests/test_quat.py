"""Quaternion helpers against scipy's Rotation (scalar-last, converted at the call)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from freesn_agent import quat
from tests.helpers import random_unit


def test_mul_rotate_matrix_match_scipy(rng: np.random.Generator) -> None:
    p, q = quat.random(2000, rng), quat.random(2000, rng)
    v = rng.standard_normal((2000, 3))
    rp, rq = quat.to_scipy(p), quat.to_scipy(q)
    np.testing.assert_allclose(
        quat.from_scipy(rp * rq), quat.from_matrix(quat.to_matrix(quat.mul(p, q))), atol=1e-12
    )
    np.testing.assert_allclose(quat.rotate(p, v), rp.apply(v), atol=1e-12)
    np.testing.assert_allclose(quat.to_matrix(p), rp.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat.from_matrix(rp.as_matrix()), quat.from_scipy(rp), atol=1e-12)
    np.testing.assert_allclose(quat.to_rotvec(p), rp.as_rotvec(), atol=1e-10)
    np.testing.assert_allclose(
        quat.to_matrix(quat.from_rotvec(rp.as_rotvec())), rp.as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(quat.rotate(quat.conj(p), quat.rotate(p, v)), v, atol=1e-12)


def test_composition_convention(rng: np.random.Generator) -> None:
    """q_a_b ⊗ q_b_c = q_a_c, so rotate(q_a_c, v_c) = rotate(q_a_b, rotate(q_b_c, v_c))."""
    q_ab, q_bc = quat.random(100, rng), quat.random(100, rng)
    v = rng.standard_normal((100, 3))
    np.testing.assert_allclose(
        quat.rotate(quat.mul(q_ab, q_bc), v), quat.rotate(q_ab, quat.rotate(q_bc, v)), atol=1e-12
    )


def test_geodesic_and_central_angle(rng: np.random.Generator) -> None:
    p, q = quat.random(1000, rng), quat.random(1000, rng)
    ref = (quat.to_scipy(p).inv() * quat.to_scipy(q)).magnitude()
    np.testing.assert_allclose(quat.geodesic_angle(p, q), ref, atol=1e-12)
    np.testing.assert_allclose(quat.geodesic_angle(p, -p), 0.0, atol=1e-12)  # double cover
    u, v = random_unit(rng, 1000), random_unit(rng, 1000)
    np.testing.assert_allclose(
        quat.central_angle(u, v), np.arccos(np.clip(np.sum(u * v, 1), -1, 1)), atol=1e-7
    )
    assert quat.central_angle(u[0], u[0]) == 0.0
    assert abs(quat.central_angle(u[0], -u[0]) - np.pi) < 1e-15


def test_two_vectors_and_euler(rng: np.random.Generator) -> None:
    a, b = random_unit(rng, 500), random_unit(rng, 500)
    np.testing.assert_allclose(quat.rotate(quat.from_two_vectors(a, b), a), b, atol=1e-12)
    np.testing.assert_allclose(quat.rotate(quat.from_two_vectors(a, -a), a), -a, atol=1e-12)
    q = quat.random(500, rng)
    ref = quat.to_scipy(q).as_euler("ZYX")
    np.testing.assert_allclose(quat.euler_zyx(q), ref, atol=1e-9)
    psi = rng.uniform(-np.pi, np.pi, 50)
    np.testing.assert_allclose(
        quat.to_scipy(quat.yaw_quat(psi)).as_euler("ZYX")[:, 0], psi, atol=1e-12
    )
    assert np.allclose(quat.to_rotvec(quat.from_axis_angle([0, 0, 1], 0.3)), [0, 0, 0.3])
    assert isinstance(Rotation.identity(), Rotation)
