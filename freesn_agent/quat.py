"""Quaternion and rotation helpers, one convention everywhere (docs/ARCHITECTURE.md).

* Quaternions are ``[w, x, y, z]`` (scalar first), Hamilton product, unit norm.
* ``q_a_b`` rotates vectors from frame *b* into frame *a* (the paper's :math:`{}^{a}_{b}\\hat q`),
  so ``rotate(q_a_b, v_b) == v_a`` and ``mul(q_a_b, q_b_c) == q_a_c``.
* Every function is vectorised: quaternion arguments have shape ``(..., 4)``, vectors ``(..., 3)``,
  matrices ``(..., 3, 3)``; leading axes broadcast.  The one exception is :func:`rotate3`, the
  same rotation on plain floats for hot paths that turn one vector at a time (≈ 1 µs a call,
  where numpy's ``cross`` on 3-vectors costs 15–70 µs).

scipy's :class:`~scipy.spatial.transform.Rotation` is scalar-last; use :func:`to_scipy` /
:func:`from_scipy` at the call rather than mixing orders.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

IDENTITY: F64 = np.array([1.0, 0.0, 0.0, 0.0])


def _arr(x: ArrayLike) -> F64:
    return np.asarray(x, dtype=np.float64)


def normalize(q: ArrayLike) -> F64:
    """Unit quaternion(s) ``(..., 4)``; raises ``ValueError`` on a zero-norm input."""
    q = _arr(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("cannot normalise a zero quaternion")
    out: F64 = q / n
    return out


def mul(p: ArrayLike, q: ArrayLike) -> F64:
    """Hamilton product ``p ⊗ q`` of ``(..., 4)`` arrays."""
    p = _arr(p)
    q = _arr(q)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def conj(q: ArrayLike) -> F64:
    """Conjugate ``q*`` (the inverse of a unit quaternion): ``q_b_a = conj(q_a_b)``."""
    q = _arr(q)
    out: F64 = q * np.array([1.0, -1.0, -1.0, -1.0])
    return out


def rotate(q: ArrayLike, v: ArrayLike) -> F64:
    """Rotate vector(s) ``v`` ``(..., 3)`` by unit quaternion(s) ``q``: ``q ⊗ [0, v] ⊗ q*``.

    Uses the expanded form ``v + 2w(u×v) + 2u×(u×v)`` (``u`` the vector part), which needs no
    temporary quaternions.
    """
    q = _arr(q)
    v = _arr(v)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    out: F64 = v + w * t + np.cross(u, t)
    return out


def rotate3(q: Sequence[float] | F64, v: Sequence[float] | F64) -> tuple[float, float, float]:
    """:func:`rotate` of one vector ``v`` (3 floats) by one unit quaternion ``q`` (4 floats,
    ``[w, x, y, z]``) in scalar arithmetic: the same expanded form ``v + 2w(u×v) + 2u×(u×v)``."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def to_matrix(q: ArrayLike) -> F64:
    """Rotation matrix ``R_a_b`` ``(..., 3, 3)`` of unit quaternion ``q_a_b`` ``(..., 4)``."""
    q = _arr(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )  # fmt: skip
    out: F64 = r.reshape((*r.shape[:-1], 3, 3))
    return out


def from_matrix(r: ArrayLike) -> F64:
    """Unit quaternion(s) ``(..., 4)`` with ``w >= 0`` from rotation matrices ``(..., 3, 3)``.

    Shepperd's method: picks the largest of ``w², x², y², z²`` per matrix for stability.
    """
    r = _arr(r)
    m = r.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty((m.shape[0], 4))
    # case w largest
    s = np.sqrt(np.maximum(1.0 + cand[:, 0], 1e-300)) * 2.0
    qw = np.stack(
        [0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s,
         (m[:, 1, 0] - m[:, 0, 1]) / s], axis=-1)  # fmt: skip
    s = np.sqrt(np.maximum(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], 1e-300)) * 2.0
    qx = np.stack(
        [(m[:, 2, 1] - m[:, 1, 2]) / s, 0.25 * s, (m[:, 0, 1] + m[:, 1, 0]) / s,
         (m[:, 0, 2] + m[:, 2, 0]) / s], axis=-1)  # fmt: skip
    s = np.sqrt(np.maximum(1.0 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], 1e-300)) * 2.0
    qy = np.stack(
        [(m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 0, 1] + m[:, 1, 0]) / s, 0.25 * s,
         (m[:, 1, 2] + m[:, 2, 1]) / s], axis=-1)  # fmt: skip
    s = np.sqrt(np.maximum(1.0 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2], 1e-300)) * 2.0
    qz = np.stack(
        [(m[:, 1, 0] - m[:, 0, 1]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s,
         (m[:, 1, 2] + m[:, 2, 1]) / s, 0.25 * s], axis=-1)  # fmt: skip
    for idx, cq in enumerate((qw, qx, qy, qz)):
        sel = k == idx
        q[sel] = cq[sel]
    q = normalize(q)
    q = np.where(q[:, :1] < 0, -q, q)
    out: F64 = q.reshape((*r.shape[:-2], 4))
    return out


def from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> F64:
    """Quaternion(s) of a rotation by ``angle`` (rad) about unit ``axis`` ``(..., 3)``."""
    axis = _arr(axis)
    half = 0.5 * _arr(angle)[..., None]
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    out: F64 = np.concatenate([np.cos(half), np.sin(half) * axis / n], axis=-1)
    return out


def from_rotvec(rv: ArrayLike) -> F64:
    """Quaternion(s) from rotation vectors ``(..., 3)`` (axis × angle, rad); exact near zero."""
    rv = _arr(rv)
    th = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * th
    # sin(θ/2)/θ with its Taylor series for tiny θ
    small = th < 1e-8
    k = np.where(small, 0.5 - th * th / 48.0, np.sin(half) / np.where(small, 1.0, th))
    out: F64 = np.concatenate([np.cos(half), k * rv], axis=-1)
    return out


def to_rotvec(q: ArrayLike) -> F64:
    """Rotation vector(s) ``(..., 3)`` of unit quaternion(s), angle in ``[0, π]``."""
    q = _arr(q)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-12
    k = np.where(small, 2.0, ang / np.where(small, 1.0, s))
    out: F64 = k * q[..., 1:]
    return out


def from_two_vectors(a: ArrayLike, b: ArrayLike) -> F64:
    """Shortest-arc unit quaternion rotating unit vector(s) ``a`` onto ``b`` (``(..., 3)``).

    For antiparallel inputs the axis is any vector perpendicular to ``a`` (chosen
    deterministically).
    """
    ua = _arr(a)
    ub = _arr(b)
    ua = ua / np.linalg.norm(ua, axis=-1, keepdims=True)
    ub = ub / np.linalg.norm(ub, axis=-1, keepdims=True)
    d = np.sum(ua * ub, axis=-1, keepdims=True)
    c = np.cross(ua, ub)
    q = np.concatenate([1.0 + d, c], axis=-1)
    anti = (1.0 + d[..., 0]) < 1e-12
    if np.any(anti):
        ax = np.where(
            np.abs(ua[..., :1]) < 0.9, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
        )
        perp = np.cross(ua, ax)
        perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
        q = np.where(anti[..., None], np.concatenate([np.zeros_like(d), perp], axis=-1), q)
    return normalize(q)


def geodesic_angle(p: ArrayLike, q: ArrayLike) -> F64:
    """Geodesic distance (rad, in ``[0, π]``) between rotations ``p`` and ``q`` (``(..., 4)``).

    Huynh's metric Φ₆ (the paper's ref. [60]): the angle of ``p* ⊗ q``, ``2·acos(|p·q|)``,
    evaluated with ``atan2`` for accuracy near zero.
    """
    r = mul(conj(p), q)
    s = np.linalg.norm(r[..., 1:], axis=-1)
    out: F64 = 2.0 * np.arctan2(s, np.abs(r[..., 0]))
    return out


def central_angle(u: ArrayLike, v: ArrayLike) -> F64:
    """Central angle (rad, ``[0, π]``) between vectors ``u`` and ``v`` ``(..., 3)``.

    ``atan2(|u×v|, u·v)``: accurate at 0 and π where ``acos`` loses digits.
    """
    ua = _arr(u)
    va = _arr(v)
    out: F64 = np.arctan2(np.linalg.norm(np.cross(ua, va), axis=-1), np.sum(ua * va, axis=-1))
    return out


def yaw_quat(psi: ArrayLike) -> F64:
    """Rotation about z by ``psi`` (rad): ``[cos ψ/2, 0, 0, sin ψ/2]`` (paper Sec. IV-B-3)."""
    half = 0.5 * _arr(psi)
    z = np.zeros_like(half)
    return np.stack([np.cos(half), z, z, np.sin(half)], axis=-1)


def to_scipy(q: ArrayLike) -> Any:
    """:class:`scipy.spatial.transform.Rotation` of ``[w,x,y,z]`` quaternion(s)."""
    from scipy.spatial.transform import Rotation

    q = _arr(q)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]])


def from_scipy(rot: Any) -> F64:
    """``[w,x,y,z]`` quaternion(s) with ``w >= 0`` from a scipy ``Rotation``."""
    xyzw = np.asarray(rot.as_quat(), dtype=np.float64)
    q = xyzw[..., [3, 0, 1, 2]]
    out: F64 = np.where(q[..., :1] < 0, -q, q)
    return out


def euler_zyx(q: ArrayLike) -> F64:
    """Intrinsic ZYX Euler angles ``[α (yaw z), β (pitch y), γ (roll x)]`` (rad), ``(..., 3)``.

    As the paper's Fig. 14c / Table II ("ZYX Euler angles").
    """
    q = _arr(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    alpha = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    beta = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    gamma = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    return np.stack([alpha, beta, gamma], axis=-1)


def random(n: int, rng: np.random.Generator) -> F64:
    """``n`` uniformly distributed unit quaternions ``(n, 4)`` (normalised Gaussian 4-vectors)."""
    q = rng.standard_normal((n, 4))
    return normalize(q)
