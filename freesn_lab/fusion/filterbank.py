"""The module filters on the simulated world's sensors, and the world's exact estimates.

Used by ``freesn eval fusion`` (:mod:`.evaluate`): :func:`world_topology`, :func:`world_estimates`
(what perfect filters would output), :func:`world_truth`, :class:`FilterBank` (the filters of
:mod:`freesn_agent.filters` fed by simulated sensors, their estimates with covariances from
:mod:`.covariance`), :func:`node_gauges` / :func:`align_to_world` (the filters' H frames have
their own yaw).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_coordinator.fusion import ConfigurationEstimate, ModuleEstimates
from freesn_coordinator.topology import Topology

from .covariance import InputAccuracy, strut_attitude_covariance, yaw_variance

F64 = NDArray[np.float64]

TOP = 3

__all__ = [
    "FilterBank",
    "align_to_world",
    "node_gauges",
    "world_estimates",
    "world_topology",
    "world_truth",
]


def world_topology(world: Any) -> Topology:
    """:class:`Topology` of the world's connections."""
    topo = Topology()
    for nid in world.node_ids:
        topo.add_node(nid)
    for sid in world.strut_ids:
        for side in Side:
            nid = world.connection(sid, side)
            if nid is not None:
                topo.connect(sid, side, nid)
    return topo


def world_estimates(world: Any, topo: Topology) -> ModuleEstimates:
    """The world's exact module estimates (what perfect filters would output)."""
    q_h_n = {n: world.q_h_n(n) for n in topo.nodes()}
    q_h_s: dict[int, tuple[int, F64]] = {}
    yaw: dict[int, float] = {}
    reach: dict[int, tuple[float, float]] = {}
    for sid in topo.struts():
        ref = topo.reference_node(sid)
        q_h_s[sid] = (ref, world.q_h_s(sid, ref))
        if all(topo.attachment(sid, s) is not None for s in Side):
            yaw[sid] = float(world.yaw_diff(sid))
        reach[sid] = (world.reach(sid, Side.LOWER), world.reach(sid, Side.UPPER))
    return ModuleEstimates(q_h_n=q_h_n, q_h_s=q_h_s, yaw_diff=yaw, strut_reach=reach)


def world_truth(world: Any, root: int, node: int) -> tuple[F64, F64]:
    """True position (3,) m and orientation q_Hr_N (4,) of ``node`` in the root's H frame."""
    q_r = quat.conj(world.q_w_h(root))
    p = quat.rotate(q_r, world.node_position(node) - world.node_position(root))
    return p, quat.mul(q_r, world.q_w_n(node))


class FilterBank:
    """The module filters of :mod:`freesn_agent.filters` running on the simulated world's sensors.

    Per node a :class:`~freesn_agent.filters.node.NodeFilter` on a simulated MPU6050
    (:class:`freesn_sim.sensors.Mpu6050Model`: noise, bias, bias walk, LSB); per strut a
    :class:`~freesn_agent.filters.strut.StrutFilter` on its own MPU6050, the quadrature encoder
    counts of its reference vehicle (:class:`freesn_sim.sensors.WheelEncoder`) and 20 Hz magnetic
    localisation of its reference node (:class:`~freesn_lab.filters.plant.LocalizationNoise`: a
    smooth bias field per strut-node contact plus white noise); per two-ended strut a
    :class:`~freesn_agent.filters.yaw.YawFilter` (Eq. 16-19) fed with both nodes' localisation of
    the strut and the relative rates of Eq. 17.  Gyro biases are estimated as the mean over the
    first ``calib_steps`` (the modules held still) and subtracted; gains are those of
    :class:`freesn_lab.filters.evaluate.LoopConfig`.  Each filter defines its own H-frame yaw;
    :func:`align_to_world` removes the root's gauge before scoring.
    """

    def __init__(
        self,
        world: Any,
        topo: Topology,
        rng: np.random.Generator,
        loc_every: int = 5,
        calib_steps: int = 0,
    ) -> None:
        from freesn_agent.filters.node import NodeFilter
        from freesn_agent.filters.strut import StrutFilter
        from freesn_agent.filters.yaw import YawFilter
        from freesn_lab.filters.plant import LocalizationNoise
        from freesn_sim.sensors import Mpu6050Model, WheelEncoder

        node_gain, strut_gain, omega_th = 0.033, 0.05, 0.05  # the filters' defaults
        try:  # the gains the filters' own evaluation is tuned with
            from freesn_lab.filters.evaluate import LoopConfig

            lc = LoopConfig()
            node_gain, strut_gain, omega_th = lc.node_gain, lc.strut_gain, lc.omega_th
        except (ImportError, AttributeError):
            pass
        self.world, self.topo, self.loc_every = world, topo, loc_every
        self.calib_steps = calib_steps
        self.nodes = topo.nodes()
        self.struts = topo.struts()
        self.node_f = {n: NodeFilter(gain=node_gain) for n in self.nodes}
        self.node_imu = {n: Mpu6050Model(rng) for n in self.nodes}
        # Eq. 12's correction: these struts stand still on raw accelerometers (the case where the
        # localisation should pull the tilt; covariance.py is that filter's fixed point)
        self.strut_f = {
            s: StrutFilter(gain=strut_gain, omega_th=omega_th, correction="paper")
            for s in self.struts
        }
        self.strut_imu = {s: Mpu6050Model(rng) for s in self.struts}
        self.bias: dict[tuple[str, int], F64] = {}
        self.ref = {s: topo.reference_node(s) for s in self.struts}
        self.ref_side = {
            s: Side.LOWER if topo.attachment(s, Side.LOWER) is not None else Side.UPPER
            for s in self.struts
        }
        # one localisation bias field per (strut, node) contact
        self.loc = {
            (s, n): LocalizationNoise(rng)
            for s in self.struts
            for d in Side
            if (n := topo.attachment(s, d)) is not None
        }
        self.two = [s for s in self.struts if all(topo.attachment(s, d) for d in Side)]
        self.yaw_f = {s: YawFilter() for s in self.two}
        self.enc = {s: (WheelEncoder(rng), WheelEncoder(rng)) for s in self.struts}
        self.counts = {s: self._counts(s) for s in self.struts}
        self.q_h_n: dict[int, F64] = {}
        self.q_h_s: dict[int, F64] = {}
        self.psi: dict[int, float] = {}
        self.yaw_var: dict[int, float] = dict.fromkeys(self.two, math.inf)
        self.k = 0

    def _counts(self, s: int) -> tuple[int, int]:
        ang = self.world.wheel_angles(s, self.ref_side[s])
        e = self.enc[s]
        return e[0].update(float(ang[0])), e[1].update(float(ang[1]))

    def _gyro(self, key: tuple[str, int], g: F64) -> F64:
        """Gyro minus its bias, estimated as the mean over the still start (calib_steps)."""
        b = self.bias.setdefault(key, np.zeros(3))
        if self.k <= self.calib_steps:
            b += (g - b) / self.k
        out: F64 = g - b
        return out

    def step(self, dt: float) -> None:
        """Feed one period of sensor samples (call after ``world.step(dt)``)."""
        from freesn_agent.filters.strut import z_meas_h
        from freesn_agent.filters.yaw import yaw_rate_input

        w = self.world
        self.k += 1
        loc_now = self.k % self.loc_every == 0
        gyro_n = {}
        for n in self.nodes:
            g, a = self.node_imu[n].read(w.omega_n(n), w.specific_force_n(n), dt)
            g = self._gyro(("n", n), g)
            gyro_n[n] = g
            self.q_h_n[n] = np.asarray(self.node_f[n].update(g, a, dt).q_h_n)
        for s in self.struts:
            ref, side = self.ref[s], self.ref_side[s]
            g, a = self.strut_imu[s].read(w.omega_s(s), w.specific_force_s(s), dt)
            g = self._gyro(("s", s), g)
            counts = self._counts(s)
            k_rad = self.enc[s][0].rad_per_count / dt
            wheels = (
                (counts[0] - self.counts[s][0]) * k_rad,
                (counts[1] - self.counts[s][1]) * k_rad,
            )
            self.counts[s] = counts
            z_ref = None
            if loc_now:
                p = self.loc[(s, ref)].measure(w.p_n(s, side, ref))
                z_ref = z_meas_h(p, side, self.q_h_n[ref])
            est = self.strut_f[s].update(
                g, a, wheels, self.q_h_n[ref], gyro_n[ref], z_ref, dt, side
            )
            if est.status.name not in ("UNINITIALISED", "REJECTED"):
                self.q_h_s[s] = np.asarray(est.q_h_s)
            if s not in self.yaw_f or s not in self.q_h_s:
                continue
            up = self.topo.attachment(s, Side.UPPER)
            assert up is not None
            psi = self.psi.get(s, 0.0)
            q_hc_s = quat.mul(quat.yaw_quat(-psi), self.q_h_s[s])
            r_s_nc = quat.mul(quat.conj(q_hc_s), self.q_h_n[up])
            omega_up = np.asarray(g) - quat.rotate(r_s_nc, gyro_n[up])
            u = yaw_rate_input(self.q_h_s[s], est.omega_go_s, omega_up)
            z_hc = None
            if loc_now:
                pc = self.loc[(s, up)].measure(w.p_n(s, Side.UPPER, up))
                z_hc = z_meas_h(pc, Side.UPPER, self.q_h_n[up])
            ye = self.yaw_f[s].update(u, dt, z_ref, z_hc)
            if math.isfinite(ye.variance):
                self.psi[s] = ye.yaw_diff
                self.yaw_var[s] = ye.variance

    def ready(self) -> bool:
        return len(self.q_h_s) == len(self.struts) and all(
            math.isfinite(v) for v in self.yaw_var.values()
        )

    def estimates(self, accuracy: InputAccuracy | None = None) -> ModuleEstimates:
        """The current estimates; with ``accuracy``, carrying covariances from the filters'
        outputs (:mod:`.covariance`: the yaw filter's P plus the systematic part, the strut
        filter's fixed-point attitude covariance at its current axis) — never from the truth."""
        w = self.world
        reach = {s: (w.reach(s, Side.LOWER), w.reach(s, Side.UPPER)) for s in self.struts}
        q_h_s = {s: (self.ref[s], self.q_h_s[s]) for s in self.struts}
        if accuracy is None:
            return ModuleEstimates(dict(self.q_h_n), q_h_s, dict(self.psi), reach)
        cov: dict[int, F64] = {}
        var: dict[int, float] = {}
        for s in self.struts:
            z = quat.rotate(self.q_h_s[s], [0.0, 0.0, 1.0])
            cov[s] = strut_attitude_covariance(z, accuracy)
            if s in self.psi:
                var[s] = yaw_variance(self.yaw_var[s], z, accuracy)
        return ModuleEstimates(dict(self.q_h_n), q_h_s, dict(self.psi), reach, cov, var)


def align_to_world(ce: ConfigurationEstimate, q_h_n_true: F64, q_h_n_est: F64) -> tuple[F64, F64]:
    """Rotate ``ce``'s node-3 pose from the root filter's H frame into the world's H_r.

    The two frames share the vertical; their yaw offset is the yaw of
    ``q_h_n_true ⊗ q_h_n_est*`` (the root's true and estimated orientation in their H frames).
    """
    d = quat.mul(q_h_n_true, quat.conj(q_h_n_est))
    x = quat.rotate(d, [1.0, 0.0, 0.0])
    q_off = quat.yaw_quat(math.atan2(x[1], x[0]))
    return quat.rotate(q_off, ce.node_position[TOP]), quat.mul(q_off, ce.node_orientation[TOP])


def node_gauges(
    q_h_n_true: Mapping[int, ArrayLike], q_h_n_est: Mapping[int, ArrayLike]
) -> dict[int, float]:
    """Yaw (rad) of each node filter's H frame in the world's H_i: ``yaw(q_true ⊗ q_est*)``."""
    out = {}
    for n, qt in q_h_n_true.items():
        d = quat.mul(np.asarray(qt), quat.conj(np.asarray(q_h_n_est[n])))
        x = quat.rotate(d, [1.0, 0.0, 0.0])
        out[n] = math.atan2(float(x[1]), float(x[0]))
    return out
