"""The world's closure solver: attachment topology, closure projection and rolling rates.

Sans-IO maths over plain arrays (no world object): every function takes the orientations
``r`` ``(m, 3, 3)`` (``R_W_module`` per module row) and/or positions ``p`` ``(m, 3)`` m and the
:class:`Topology` of the attachments, and returns new arrays; inputs are never modified.  The model
is documented in ``freesn_sim/KINEMATICS.md`` ("State and constraints", "Rolling"); section and
equation numbers refer to Tu & Lam, "Configuration Identification for a Freeform Modular
Self-reconfigurable Robot – FreeSN".  The closure equations themselves (C1–C3 below) are this
model's, not the paper's:

* (C1) an attachment ``a`` of strut S's connector (``σ = +1`` lower, ``−1`` upper) to node N is a
  spherical joint at the node centre with the strut radial (Sec. IV-A):
  ``p_S − p_N = σ_a l_a z_S``;
* (C2) stacked over the attachments, the unknown positions ``P`` solve ``E P = b(z)``, ``E`` the
  ``(n_att, n_pos)`` incidence matrix of the non-fixed modules (+1 strut, −1 node) and
  ``b_a = σ_a l_a z_S`` minus fixed strut positions plus fixed node positions;
* (C3) ``E P = b`` is solvable iff ``Uᵀ b(z) = 0``, ``U`` an orthonormal basis of the left null
  space of ``E`` (the cycle space, paths between fixed modules included): ``3c`` constraints on
  the strut axes alone.

The SO(3) kernels :func:`exp_so3` / :func:`log_so3` are local on purpose: ``freesn_agent.quat``'s
``to_matrix(from_rotvec(.))`` and ``to_rotvec(from_matrix(.))`` agree to ~1e-16 but take 1.5× and
4× as long at the world's sizes (4–22 rows), and these run every step.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_agent.spec import ModuleSpec

from ..vehicle import relative_rate
from .state import D_UPPER, Attachment

F64 = NDArray[np.float64]

RIDGE = 1e-13
"""Relative Tikhonov term of :func:`least_squares` / :func:`min_norm`: picks the minimum-norm
solution of singular systems."""


# ---------------------------------------------------------------------------------------- SO(3)
def skew(v: F64) -> F64:
    """``(n, 3, 3)`` cross-product matrices ``[v]×`` of ``(n, 3)`` vectors."""
    o = np.zeros(v.shape[0])
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    return np.stack([o, -z, y, z, o, -x, -y, x, o], axis=-1).reshape(-1, 3, 3)


def exp_so3(rv: F64) -> F64:
    """``(n, 3, 3)`` rotation matrices of rotation vectors ``(n, 3)`` rad.

    Rodrigues' formula ``I + (sin θ/θ)[v]× + ((1 − cos θ)/θ²)[v]×²``, with its Taylor series below
    1e-6 rad.  The world's inner loop: local for speed (see the module docstring).
    """
    th2 = np.einsum("ni,ni->n", rv, rv)
    th = np.sqrt(th2)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    k = skew(rv)
    out: F64 = np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k)
    return out


def log_so3(r: F64) -> F64:
    """Rotation vectors ``(n, 3)`` rad of rotation matrices ``(n, 3, 3)``.

    ``θ = atan2(|v|, (tr R − 1)/2)`` with ``v = vee(R − Rᵀ)/2 = sin θ · axis``: exact and
    well-conditioned below ~3 rad, which per-step increments always are; rows beyond fall back to
    ``quat.to_rotvec(quat.from_matrix(.))`` (local for speed: see the module docstring).
    """
    v = 0.5 * np.stack(
        [r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]], axis=-1
    )
    s = np.sqrt(np.einsum("ni,ni->n", v, v))
    c = 0.5 * (r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2] - 1.0)
    th = np.arctan2(s, c)
    small = s < 1e-8
    k = np.where(small, 1.0 + th * th / 6.0, th / np.where(small, 1.0, s))
    out: F64 = k[:, None] * v
    big = th > 3.0
    if np.any(big):
        out[big] = quat.to_rotvec(quat.from_matrix(r[big]))
    return out


# -------------------------------------------------------------------------------- linear algebra
def least_squares(a: F64, b: F64) -> F64:
    """Least-squares solution ``(k,)`` of ``a x ≈ b`` (``a`` ``(n, k)``, ``b`` ``(n,)``),
    minimum-norm where ``a`` is rank deficient.

    Ridge-regularised normal equations: 4-8× faster than ``np.linalg.lstsq`` at these sizes and
    accurate to ~1e-13 relative, the systems being well conditioned (entries are metres)."""
    g = a.T @ a
    eps = RIDGE * max(float(np.trace(g)), 1e-300)
    out: F64 = np.asarray(np.linalg.solve(g + eps * np.eye(g.shape[0]), a.T @ b), np.float64)
    return out


def min_norm(a: F64, b: F64) -> F64:
    """Minimum-norm (least-squares where inconsistent) solution ``(k,)`` of ``a x = b`` for wide
    ``a`` ``(n, k)``, ``b`` ``(n,)``."""
    g = a @ a.T
    eps = RIDGE * max(float(np.trace(g)), 1e-300)
    out: F64 = a.T @ np.linalg.solve(g + eps * np.eye(g.shape[0]), b)
    return out


# -------------------------------------------------------------------------------------- topology
@dataclass
class Topology:
    """Incidence structure of the attachments (rebuilt when connections or fixing change).

    Module rows index the world's ``r`` / ``p`` arrays; ``n_att`` attachments, ``c`` independent
    cycles."""

    att: list[Attachment]  # (strut_id, side, node_id), sorted
    a_s: NDArray[np.int64]  # (n_att,) module row of the strut
    a_n: NDArray[np.int64]  # (n_att,) module row of the node
    sigma: F64  # (n_att,) +1 lower, −1 upper
    upper: NDArray[np.bool_]  # (n_att,)
    rot: NDArray[np.int64]  # module rows whose orientation is unknown: free nodes, then struts
    n_rot_nodes: int
    col_s: NDArray[np.int64]  # (n_att,) index into the strut part of `rot` (−1: strut fixed)
    col_n: NDArray[np.int64]  # (n_att,) index into the node part of `rot` (−1: node fixed)
    pos: NDArray[np.int64]  # module rows whose position is unknown
    e0: F64  # (n_att, n_pos) incidence E of (C2): +1 strut, −1 node
    e0_pinv: F64  # (n_pos, n_att) E⁺
    u: F64  # (n_att, c) orthonormal basis U of the cycle space (C3)
    fixed_s: F64  # (n_att,) 1.0 where the strut is fixed
    fixed_n: F64  # (n_att,) 1.0 where the node is fixed


def build_topology(
    att: Sequence[Attachment],
    strut_row: Mapping[int, int],
    node_row: Mapping[int, int],
    fixed: NDArray[np.bool_],
    is_node: NDArray[np.bool_],
) -> Topology:
    """The :class:`Topology` of the sorted attachments ``att``; ``strut_row`` / ``node_row`` map
    ids to module rows, ``fixed`` and ``is_node`` are ``(m,)`` per module row."""
    att = list(att)
    n_att = len(att)
    a_s = np.array([strut_row[s] for s, _, _ in att], dtype=np.int64)
    a_n = np.array([node_row[n] for _, _, n in att], dtype=np.int64)
    sigma = np.array([sd.z_sign for _, sd, _ in att], dtype=np.float64)
    upper = np.array([sd is Side.UPPER for _, sd, _ in att], dtype=bool)
    active = sorted(set(a_s.tolist()) | set(a_n.tolist()))
    free = [r for r in active if not fixed[r]]
    rot_n = [r for r in free if is_node[r]]
    rot_s = [r for r in free if not is_node[r]]
    cs = {r: i for i, r in enumerate(rot_s)}
    cn = {r: i for i, r in enumerate(rot_n)}
    pos = np.array(free, dtype=np.int64)
    cp = {r: i for i, r in enumerate(free)}
    e0 = np.zeros((n_att, len(free)))
    for a in range(n_att):
        if a_s[a] in cp:
            e0[a, cp[a_s[a]]] += 1.0
        if a_n[a] in cp:
            e0[a, cp[a_n[a]]] -= 1.0
    if n_att and len(free):
        uu, sv, _ = np.linalg.svd(e0, full_matrices=True)
        rank = int(np.sum(sv > 1e-10 * max(sv[0], 1.0)))
        u = uu[:, rank:]  # left null space of E (C3)
        e0_pinv = np.asarray(np.linalg.pinv(e0), dtype=np.float64)
    else:
        u = np.eye(n_att)
        e0_pinv = np.zeros((len(free), n_att))
    return Topology(
        att=att,
        a_s=a_s,
        a_n=a_n,
        sigma=sigma,
        upper=upper,
        rot=np.array(rot_n + rot_s, dtype=np.int64),
        n_rot_nodes=len(rot_n),
        col_s=np.array([cs.get(int(r), -1) for r in a_s], dtype=np.int64),
        col_n=np.array([cn.get(int(r), -1) for r in a_n], dtype=np.int64),
        pos=pos,
        e0=e0,
        e0_pinv=e0_pinv,
        u=u,
        fixed_s=fixed[a_s].astype(float),
        fixed_n=fixed[a_n].astype(float),
    )


# ------------------------------------------------------------------------------------- closure
def rhs(t: Topology, z: F64, lengths: F64, p: F64) -> F64:
    """``b`` ``(n_att, 3)`` m of (C2): ``σ l z_S`` minus fixed strut positions plus fixed node
    ones, for strut axes ``z`` ``(n_att, 3)``, reaches ``lengths`` ``(n_att,)`` m and module
    positions ``p`` ``(m, 3)`` m."""
    b: F64 = (
        (t.sigma * lengths)[:, None] * z
        - t.fixed_s[:, None] * p[t.a_s]
        + t.fixed_n[:, None] * p[t.a_n]
    )
    return b


def closure_jac(t: Topology, z: F64, lengths: F64) -> F64:
    """``∂(Uᵀ b)/∂δθ_struts`` ``(3c, 3 n_rot_struts)`` (m/rad) of (C3) for world-frame rotation
    increments of the free struts, at axes ``z`` ``(n_att, 3)`` and reaches ``lengths`` m."""
    n_rs = len(t.rot) - t.n_rot_nodes
    c = t.u.shape[1]
    k = -(t.sigma * lengths)[:, None, None] * skew(z)  # ∂(σ l z)/∂δθ = −σ l [z]×
    sel = np.zeros((len(t.att), n_rs))
    ok = t.col_s >= 0
    sel[np.flatnonzero(ok), t.col_s[ok]] = 1.0
    jac: F64 = np.einsum("ai,akl,aj->ikjl", t.u, k, sel).reshape(3 * c, 3 * n_rs)
    return jac


def project(
    t: Topology, r: F64, p: F64, lengths: F64, max_iter: int = 12
) -> tuple[F64, F64, float]:
    """Project orientations ``r`` ``(m, 3, 3)`` and positions ``p`` ``(m, 3)`` m onto the closure
    constraints; ``lengths`` ``(n_att,)`` m are the attachments' reaches.

    Gauss-Newton on the free struts' orientations (minimum-norm steps) until ``|Uᵀ b|`` ≤ 1e-13 m
    (C3) or ``max_iter`` iterations, then the minimum change of positions ``P ← P + E⁺(b − E P)``
    (C2).  Returns ``(r, p, residual)``: new arrays (the inputs themselves when there is no
    attachment) and the closure residual ``max_a |b_a − (E P)_a|`` (m).
    """
    if len(t.att) == 0:
        return r, p, 0.0
    r = r.copy()
    p = p.copy()
    rot_s = t.rot[t.n_rot_nodes :]
    z = r[t.a_s, :, 2]
    b = rhs(t, z, lengths, p)
    if t.u.shape[1] and len(rot_s):
        for _ in range(max_iter):
            res_c = t.u.T @ b  # (C3)
            if float(np.linalg.norm(res_c)) <= 1e-13:
                break
            jac = closure_jac(t, z, lengths)
            dth = min_norm(jac, -res_c.ravel())
            dth = dth.reshape(-1, 3)
            r[rot_s] = exp_so3(dth) @ r[rot_s]
            z = r[t.a_s, :, 2]
            b = rhs(t, z, lengths, p)
    if len(t.pos):
        q = p[t.pos]
        q = q + t.e0_pinv @ (b - t.e0 @ q)  # (C2)
        p[t.pos] = q
        res = b - t.e0 @ q
    else:
        res = b
    return r, p, float(np.max(np.linalg.norm(res, axis=1)))


# ------------------------------------------------------------------------------------- rolling
def r_n_v(t: Topology, r: F64) -> F64:
    """``R_N_V`` ``(n_att, 3, 3)`` of every attached vehicle: ``R_W_Nᵀ R_W_S`` (lower) or
    ``R_W_Nᵀ R_W_S D`` (upper, :data:`~freesn_sim.world.state.D_UPPER`), Sec. IV-A."""
    # R D flips the y and z columns of R (D diagonal ±1): a sign per column, the same numbers
    r_w_v = r[t.a_s] * np.where(t.upper[:, None], _D_UPPER_DIAG, 1.0)[:, None, :]
    out: F64 = np.swapaxes(r[t.a_n], 1, 2) @ r_w_v
    return out


_D_UPPER_DIAG: F64 = np.diag(D_UPPER).copy()


def solve_rates(t: Topology, r: F64, lengths: F64, cmd: F64, w_slip: F64, spec: ModuleSpec) -> F64:
    """World-frame angular velocities ``(len(t.rot), 3)`` rad/s of the free modules (rows
    ``t.rot``) closest to the commanded vehicle rates in the contact-slip metric, among those
    that keep the cycles closed to first order (``ω_struts`` in the null space of
    :func:`closure_jac`); minimum-norm in what the requests leave free.

    ``r`` ``(m, 3, 3)`` orientations, ``lengths`` ``(n_att,)`` m reaches, ``cmd`` ``(n_att, 2)``
    rad/s wheel speeds, ``w_slip`` ``(3,)`` the square roots of the slip metric's weights
    (:func:`freesn_sim.vehicle.slip_weights`).
    """
    n_att = len(t.att)
    n_rn = t.n_rot_nodes
    n_rs = len(t.rot) - n_rn
    if not np.any(cmd):
        # no vehicle asks to roll: the target is 0, and the least-squares solution below is 0
        # exactly (a linear solve of a zero right-hand side), so skip the SVD of the closure
        # Jacobian (the bulk of a static step)
        return np.zeros((n_rn + n_rs, 3))
    r_s = r[t.a_s]  # (n_att, 3, 3) R_W_S
    # rows: W^(1/2) D R_S^T (ω_S − ω_N) = W^(1/2) (0, ω_f, ω_s)   (Eq. 7, Eq. 13)
    rt = np.swapaxes(r_s, 1, 2).copy()
    rt[t.upper] = D_UPPER @ rt[t.upper]
    m = w_slip[None, :, None] * rt
    target = (w_slip[None, :] * relative_rate(cmd, spec)).ravel()
    jac = np.zeros((3 * n_att, 3 * (n_rn + n_rs)))
    for a in range(n_att):
        if t.col_s[a] >= 0:
            j = 3 * (n_rn + t.col_s[a])
            jac[3 * a : 3 * a + 3, j : j + 3] = m[a]
        if t.col_n[a] >= 0:
            j = 3 * t.col_n[a]
            jac[3 * a : 3 * a + 3, j : j + 3] = -m[a]
    if t.u.shape[1] and n_rs:
        cj = closure_jac(t, r_s[:, :, 2], lengths)
        _, sv, vt = np.linalg.svd(cj, full_matrices=True)
        rank = int(np.sum(sv > 1e-10 * max(sv[0], 1e-300))) if sv.size else 0
        ns = vt[rank:].T  # (3 n_rs, k) null space of the closure constraint
        jr = np.hstack([jac[:, : 3 * n_rn], jac[:, 3 * n_rn :] @ ns])
        y = least_squares(jr, target)
        omega = np.concatenate([y[: 3 * n_rn], ns @ y[3 * n_rn :]])
    else:
        omega = least_squares(jac, target)
    out: F64 = omega.reshape(-1, 3)
    return out
