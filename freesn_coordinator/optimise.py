"""Cycle optimisation of the system configuration (paper Eq. 20), sparse Levenberg–Marquardt.

Formulation (per group, root N_r fixed at the origin of H_r):

*Variables.*  ψ̃_j for every strut between two nodes, and the strut orientation
:math:`{}^{H_r}\\tilde q_{S_j}` for every strut, of which only the z axis
:math:`{}^{H_r}\\tilde z_{S_j} = \\tilde q ⊗ e_z ⊗ \\tilde q^*` enters the cost.  The unit-norm
constraint of Eq. 20 is kept exactly by working on the manifold: each step is the local increment
``q̃ ← q̃ ⊗ exp([δx, δy, 0])`` (a rotation about the strut's own x and y axes, which moves z̃ on S²
and keeps the quaternion unit; the spin about z̃ does not enter the cost and is not a variable).
Alg. 1 turns the variables into poses: node yaws Θ_i are the signed sums of ψ̃ along the spanning
tree path root -> i, node orientations ``yaw(Θ_i) ⊗ H_i q_N_i``, node positions the sums of
``dir · (l_lower + l_upper) · z̃`` along the same path.

*Residuals* (each squared and weighted by its λ):

1. λ1, per fundamental cycle c: ``Σ_{j∈c} dir(S_j) ψ̃_j − 2π k_c`` (yaw closure; k_c the integer
   nearest the measured sum, since ψ is an angle);
2. λ2, per cycle: ``Σ_{j∈c} dir(S_j) L_j z̃_j`` (3,), with L_j = l_lower + l_upper the
   node-to-node length, i.e. the position closure in metres (Eq. 20 writes Σ dir z̃, which is this
   divided by 2 l_S when all reaches are equal; λ2 is therefore in m⁻²);
3. λ3, per strut: ``z̃_j − R_z(Θ_i(ψ̃)) ẑ_j`` (3,): the estimate ẑ_j = H_i q̂_S_j ⊗ e_z is measured in
   its reference node's frame H_i, and Eq. 20's :math:`{}^{H_r}\\hat z_{S_j}` is its Alg. 1
   composition into H_r — evaluated with the optimised yaws ψ̃ rather than the raw ones, so that
   the measurement is compared where it was taken and the yaw chain is not counted twice (with the
   raw ψ this term would pull the struts back to the tree solution's yaw errors);
4. λ4, per two-ended strut: ``wrap(ψ̃_j − ψ_j)``.

With λ = inverse variances this is the maximum-a-posteriori configuration under Gaussian filter
errors.  The defaults use the noise of :mod:`.synthetic` (Table II: strut z 1.6°, ψ 3°) and treat
the closures as near-hard (0.25° yaw, 1 mm position: the model error of a radial strut).

*Solver.*  Residuals and the Jacobian are analytic: ∂z̃/∂δ = [−ỹ, x̃] (columns of R(q̃)),
∂(R_z(Θ) ẑ)/∂Θ = e_z × R_z(Θ) ẑ, ∂Θ/∂ψ̃ = the sparse tree path matrix.  Each LM step solves the
damped normal equations ``(JᵀJ + μ diag(JᵀJ)) δ = −Jᵀr`` with a sparse LU (SuperLU,
scipy.sparse.linalg.splu; JᵀJ is symmetric positive definite and SuperLU with a symmetric ordering
is the fastest factorisation available in scipy without CHOLMOD), μ adapted as in Nielsen (1999).
The optimiser object keeps the last solution per strut id and starts the next solve from it (warm
start); struts without a previous value start from Alg. 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from freesn_agent import quat
from freesn_agent.spec import SPEC, ModuleSpec

from .fusion import (
    E_Z,
    ConfigurationEstimate,
    Cycle,
    FusionPlan,
    GroupArrays,
    GroupPlan,
    ModuleEstimates,
    assemble,
    build_plan,
    gather,
    strut_orientations,
    vertex_yaw,
)
from .topology import Topology

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

__all__ = ["CycleResidual", "OptimisationResult", "OptimiseParams", "Optimiser", "optimise"]

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class OptimiseParams:
    """Weights λ1…λ4 of Eq. 20 and LM settings.

    ``lambda1`` yaw closure (rad⁻²), ``lambda2`` position closure (m⁻²), ``lambda3`` strut z prior
    (unit vector difference, dimensionless⁻²), ``lambda4`` ψ prior (rad⁻²).
    """

    lambda1: float = 1.0 / math.radians(0.25) ** 2
    lambda2: float = 1.0 / 0.001**2
    lambda3: float = 1.0 / math.radians(1.6) ** 2
    lambda4: float = 1.0 / math.radians(3.0) ** 2
    max_iterations: int = 30
    tolerance: float = 1e-8  # stop when the step's largest component (rad) is below this
    relative_tolerance: float = 1e-12  # or when the cost decreases by less than this fraction
    initial_damping: float = 1e-6


@dataclass(frozen=True)
class CycleResidual:
    """Disagreement around one fundamental cycle, before (Alg. 1 estimates) and after Eq. 20.

    ``yaw_*`` (rad): Σ dir ψ − 2πk.  ``position_*`` (3,) m: Σ dir L z in the root frame.
    """

    cycle: Cycle
    root: int
    yaw_initial: float
    yaw_final: float
    position_initial: F64
    position_final: F64

    @property
    def position_error_initial(self) -> float:
        return float(np.linalg.norm(self.position_initial))

    @property
    def position_error_final(self) -> float:
        return float(np.linalg.norm(self.position_final))


@dataclass(frozen=True)
class OptimisationResult:
    """Optimised poses (``estimate``), optimised ψ̃ per strut, per-cycle residuals, LM summary."""

    estimate: ConfigurationEstimate
    yaw_diff: dict[int, float]
    cycles: tuple[CycleResidual, ...]
    cost_initial: float
    cost_final: float
    iterations: int
    converged: bool


# ----------------------------------------------------------------- group problem
class _GroupProblem:
    """Eq. 20 for one group: residuals, analytic sparse Jacobian, manifold retraction."""

    def __init__(self, plan: GroupPlan, arr: GroupArrays, params: OptimiseParams) -> None:
        self.plan = plan
        self.arr = arr
        n_s = len(plan.struts)
        self.n_s = n_s
        self.psi_struts = np.flatnonzero(plan.two_ended)
        self.n_psi = len(self.psi_struts)
        col_of = np.full(n_s, -1, dtype=np.int64)
        col_of[self.psi_struts] = np.arange(self.n_psi)
        self.col_of = col_of
        self.path_psi = plan.path[:, self.psi_struts].tocsr()  # Θ = path_psi @ ψ̃
        self.length = arr.reach_lower + arr.reach_upper
        self.z_meas = quat.rotate(arr.q_h_s, E_Z) if n_s else np.zeros((0, 3))  # ẑ in H_i
        cr: list[int] = []
        cs: list[int] = []
        cd: list[float] = []
        for c, cyc in enumerate(plan.cycles):
            for sid, d in zip(cyc.struts, cyc.dirs, strict=True):
                cr.append(c)
                cs.append(plan.strut_index[sid])
                cd.append(float(d))
        self.n_c = len(plan.cycles)
        self.cyc_row = np.asarray(cr, dtype=np.int64)
        self.cyc_strut = np.asarray(cs, dtype=np.int64)
        self.cyc_dir = np.asarray(cd, dtype=np.float64)
        self.C_psi = sp.csr_matrix(
            (self.cyc_dir, (self.cyc_row, col_of[self.cyc_strut])), shape=(self.n_c, self.n_psi)
        )
        self.w = np.sqrt([params.lambda1, params.lambda2, params.lambda3, params.lambda4])
        self.k_cycle = np.zeros(self.n_c)
        self.n_x = self.n_psi + 2 * n_s
        # row offsets of the four residual blocks
        self.o2 = self.n_c
        self.o3 = self.o2 + 3 * self.n_c
        self.o4 = self.o3 + 3 * n_s
        self.n_r = self.o4 + self.n_psi

    # state = (psi (n_psi,), q (S, 4))
    def set_cycle_integers(self, psi: F64) -> None:
        self.k_cycle = np.round((self.C_psi @ psi) / TWO_PI)

    def theta(self, psi: F64) -> F64:
        out: F64 = self.path_psi @ psi
        return out

    def residual(self, psi: F64, q: F64) -> tuple[F64, F64, F64, F64]:
        """Unweighted residual blocks r1 (C,), r2 (C,3), r3 (S,3), r4 (P,)."""
        z = quat.rotate(q, E_Z)
        r1 = self.C_psi @ psi - TWO_PI * self.k_cycle
        r2 = np.zeros((self.n_c, 3))
        np.add.at(r2, self.cyc_row, (self.cyc_dir * self.length[self.cyc_strut])[:, None]
                  * z[self.cyc_strut])  # fmt: skip
        th = self.theta(psi)[self.arr.ref]
        zp = quat.rotate(quat.yaw_quat(th), self.z_meas)  # Alg. 1: H_r ẑ = R_z(Θ_i) H_i ẑ
        r3 = z - zp
        r4 = _wrap(psi - self.arr.psi[self.psi_struts])
        return r1, r2, r3, r4

    def stacked(self, blocks: tuple[F64, F64, F64, F64]) -> F64:
        r1, r2, r3, r4 = blocks
        w = self.w
        return np.concatenate([w[0] * r1, w[1] * r2.ravel(), w[2] * r3.ravel(), w[3] * r4])

    def jacobian(self, psi: F64, q: F64) -> sp.csr_matrix:
        w = self.w
        n_psi, n_s = self.n_psi, self.n_s
        rmat = quat.to_matrix(q)
        tangent = np.stack([-rmat[:, :, 1], rmat[:, :, 0]], axis=-1)  # (S,3,2) ∂z̃/∂δ
        blocks = []
        # block 1: yaw closure, ∂/∂ψ̃ = dir
        j1 = sp.hstack([w[0] * self.C_psi, sp.csr_matrix((self.n_c, 2 * n_s))])
        blocks.append(j1)
        # block 2: position closure, ∂/∂δ_j = dir L_j [−ỹ, x̃]
        vals = (w[1] * self.cyc_dir * self.length[self.cyc_strut])[:, None, None] * tangent[
            self.cyc_strut
        ]
        rows = 3 * self.cyc_row[:, None, None] + np.arange(3)[None, :, None]
        cols = n_psi + 2 * self.cyc_strut[:, None, None] + np.arange(2)[None, None, :]
        rows, cols = np.broadcast_arrays(rows, cols)
        j2 = sp.csr_matrix(
            (vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * self.n_c, self.n_x)
        )
        blocks.append(j2)
        # block 3: strut z prior: ∂/∂δ_j = [−ỹ, x̃];  ∂/∂Θ_i = −e_z × R_z(Θ_i) ẑ
        s_idx = np.arange(n_s)
        rows = 3 * s_idx[:, None, None] + np.arange(3)[None, :, None]
        cols = n_psi + 2 * s_idx[:, None, None] + np.arange(2)[None, None, :]
        rows, cols = np.broadcast_arrays(rows, cols)
        j3z = sp.csr_matrix(
            ((w[2] * tangent).ravel(), (rows.ravel(), cols.ravel())), shape=(3 * n_s, self.n_x)
        )
        th = self.theta(psi)[self.arr.ref]
        zp = quat.rotate(quat.yaw_quat(th), self.z_meas)
        g = -w[2] * np.stack([-zp[:, 1], zp[:, 0], np.zeros(n_s)], axis=-1)  # −e_z × zp
        a = sp.csr_matrix(
            (g.ravel(), (np.arange(3 * n_s), np.repeat(self.arr.ref, 3))),
            shape=(3 * n_s, len(self.plan.vertices)),
        )
        j3p = sp.hstack([a @ self.path_psi, sp.csr_matrix((3 * n_s, 2 * n_s))])
        blocks.append(j3z + j3p)
        # block 4: ψ prior
        j4 = sp.hstack([w[3] * sp.identity(n_psi, format="csr"), sp.csr_matrix((n_psi, 2 * n_s))])
        blocks.append(j4)
        return sp.vstack(blocks, format="csr")

    def retract(self, psi: F64, q: F64, dx: F64) -> tuple[F64, F64]:
        n_psi = self.n_psi
        d = dx[n_psi:].reshape(-1, 2)
        rv = np.concatenate([d, np.zeros((len(d), 1))], axis=1)
        q_new = quat.mul(q, quat.from_rotvec(rv))
        q_new = quat.normalize(q_new)
        return psi + dx[:n_psi], q_new


def _wrap(a: F64) -> F64:
    out: F64 = np.mod(a + math.pi, TWO_PI) - math.pi
    return out


def _factor(a: sp.csc_matrix) -> spla.SuperLU:
    """SuperLU of a symmetric positive definite matrix: symmetric minimum-degree ordering on
    AᵀA+A, diagonal pivots (measured: 29 ms vs 97 ms with partial pivoting for the 1,000-node
    truss, and 4x less fill)."""
    return spla.splu(
        a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
    )


def _solve_lm(
    prob: _GroupProblem, psi: F64, q: F64, params: OptimiseParams
) -> tuple[F64, F64, float, float, int, bool]:
    """Levenberg–Marquardt on the manifold; returns (psi, q, cost0, cost, iterations, converged)."""
    r = prob.stacked(prob.residual(psi, q))
    cost = 0.5 * float(r @ r)
    cost0 = cost
    mu = params.initial_damping
    nu = 2.0
    converged = False
    it = 0
    if prob.n_x == 0:
        return psi, q, cost0, cost, 0, True
    for it in range(1, params.max_iterations + 1):  # noqa: B007
        jac = prob.jacobian(psi, q)
        jt = jac.T.tocsr()
        hess = (jt @ jac).tocsc()
        grad = jt @ r
        diag = hess.diagonal()
        diag = np.maximum(diag, 1e-12 * max(float(diag.max()), 1.0))
        while True:
            lhs = (hess + sp.diags(mu * diag, format="csc")).tocsc()
            dx = -_factor(lhs).solve(grad)
            psi_new, q_new = prob.retract(psi, q, dx)
            r_new = prob.stacked(prob.residual(psi_new, q_new))
            cost_new = 0.5 * float(r_new @ r_new)
            pred = -float(dx @ grad) - 0.5 * float(dx @ (hess @ dx))
            rho = (cost - cost_new) / pred if pred > 0 else -1.0
            if rho > 0:
                psi, q, r = psi_new, q_new, r_new
                small = float(np.max(np.abs(dx))) < params.tolerance
                rel = (cost - cost_new) <= params.relative_tolerance * max(cost, 1e-300)
                cost = cost_new
                mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                if small or rel:
                    converged = True
                break
            mu *= nu
            nu *= 2.0
            if mu > 1e12 or float(np.max(np.abs(dx))) < params.tolerance:
                converged = float(np.max(np.abs(dx))) < params.tolerance
                break
        if converged or mu > 1e12:
            break
    return psi, q, cost0, cost, it, converged


# ------------------------------------------------------------------ public API
class Optimiser:
    """Eq. 20 solver that remembers its last solution (warm start across calls).

    Sans-IO: call :meth:`optimise` with the current plan (or topology) and estimates; the previous
    optimum of each strut (ψ̃, z̃) seeds the next solve.  :meth:`reset` forgets it.
    """

    def __init__(self, params: OptimiseParams | None = None, spec: ModuleSpec = SPEC) -> None:
        self.params = params or OptimiseParams()
        self.spec = spec
        self._psi: dict[int, float] = {}
        self._q: dict[int, F64] = {}

    def reset(self) -> None:
        self._psi.clear()
        self._q.clear()

    def optimise(
        self,
        plan: FusionPlan | Topology,
        estimates: ModuleEstimates,
        *,
        warm_start: bool = True,
    ) -> OptimisationResult:
        """Optimise every group of ``plan`` (Eq. 20); see :class:`OptimisationResult`."""
        if isinstance(plan, Topology):
            plan = build_plan(plan)
        parts = []
        cycles: list[CycleResidual] = []
        yaw_out: dict[int, float] = {}
        c0 = c1 = 0.0
        iters = 0
        ok = True
        for gp in plan.groups:
            arr = gather(gp, estimates, self.spec)
            prob = _GroupProblem(gp, arr, self.params)
            psi_meas = arr.psi[prob.psi_struts].copy()
            theta0 = vertex_yaw(gp, arr.psi)
            q_tree = strut_orientations(arr, theta0)
            prob.set_cycle_integers(psi_meas)
            init_blocks = prob.residual(psi_meas, q_tree)
            psi = psi_meas.copy()
            q = q_tree.copy()
            if warm_start:
                for s, sid in enumerate(gp.struts):
                    if sid in self._q:
                        q[s] = self._q[sid]
                    col = prob.col_of[s]
                    if col >= 0 and sid in self._psi:
                        # keep the warm value on the branch of the measurement
                        psi[col] = psi_meas[col] + _wrap(np.array(self._psi[sid] - psi_meas[col]))
            psi, q, cost0, cost, it, conv = _solve_lm(prob, psi, q, self.params)
            c0 += cost0
            c1 += cost
            iters = max(iters, it)
            ok = ok and conv
            final_blocks = prob.residual(psi, q)
            for c, cyc in enumerate(gp.cycles):
                cycles.append(
                    CycleResidual(
                        cycle=cyc,
                        root=gp.root,
                        yaw_initial=float(init_blocks[0][c]),
                        yaw_final=float(final_blocks[0][c]),
                        position_initial=init_blocks[1][c].copy(),
                        position_final=final_blocks[1][c].copy(),
                    )
                )
            psi_full = arr.psi.copy()
            psi_full[prob.psi_struts] = psi
            theta = vertex_yaw(gp, psi_full)
            # output strut orientation: Alg. 1's yaw(Θ̃_i) ⊗ H_i q_S turned minimally onto z̃
            q_pred = strut_orientations(arr, theta)
            if len(q_pred):
                z_pred = quat.rotate(q_pred, E_Z)
                z_opt = quat.rotate(q, E_Z)
                q_out = quat.mul(quat.from_two_vectors(z_pred, z_opt), q_pred)
            else:
                q_out = q_pred
            for s, sid in enumerate(gp.struts):
                self._q[sid] = q[s].copy()
                col = prob.col_of[s]
                if col >= 0:
                    self._psi[sid] = float(psi[col])
                    yaw_out[sid] = float(_wrap(np.array(psi[col])))
            parts.append((gp, arr, theta, q_out))
        return OptimisationResult(
            estimate=assemble(parts),
            yaw_diff=yaw_out,
            cycles=tuple(cycles),
            cost_initial=c0,
            cost_final=c1,
            iterations=iters,
            converged=ok,
        )


def optimise(
    plan: FusionPlan | Topology,
    estimates: ModuleEstimates,
    params: OptimiseParams | None = None,
    spec: ModuleSpec = SPEC,
) -> OptimisationResult:
    """One cold-started Eq. 20 solve (see :class:`Optimiser` for warm starts)."""
    return Optimiser(params, spec).optimise(plan, estimates, warm_start=False)
