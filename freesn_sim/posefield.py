"""The pose field model: the field at every node's 42 sensors for ANY connector poses, from tables.

The shell is a sphere, so the field of one connector's array is rotation-equivariant: for an
array at pose ``R = R_n_v`` (z = p_n, x = the heading) the field at sensor ``s`` is
``B(s) = R · f(Rᵀ s, gap)`` with ``f`` tabulated once per strut connector for the array at the
pole (:class:`freesn_sim.response.ConnectorResponse`, built with the full shell model of
:class:`freesn_sim.field.NodeFieldModel`).  A lookup is a tricubic interpolation — cubic Hermite
in θ (mirrored through the poles) and φ (periodic), and in the gap of ``(1 + gap/depth)³·f``
(depth = 7 mm, the sensor depth), which takes out most of the fall-off with distance.

Several arrays on a node do not superpose exactly: the shell saturates under each array and then
passes the other arrays' fields (and the earth's) nearly unshielded.  The model adds that
interaction to first order (PHYSICS.md, "Field model for moving connectors"): each array's
saturated patch responds linearly to the *external* sheet shielding ``d_ext`` and load ``D_ext``
of the other arrays and the earth, sampled at a stencil over the patch, projected onto six
moments and mapped to the sensors by tabulated responses.  Against the direct model, per sensor
and as a fraction of the target max(1 % of |B|, 2 LSB): superposition alone errs by up to 1.6 at
the closest allowed spacing (55°, both touching), with the interaction by ≤ 0.2 there and ≤ 0.4
over all validated configurations (``bench/bench_field.py``).

Everything is vectorised over all arrays of all nodes: one call serves a whole swarm
(:meth:`PoseFieldModel.field_at_sensors_many`), nothing is rebuilt when a connector moves, and a
connector's tables are built (≈ 8 s CPU at l_max 160, 4 s at 96; 3.4 MB) or loaded from the disk
cache (``FREESN_SIM_CACHE``) the first time it appears; the patch response is the nominal array's,
built once (≈ 15 s, 7 MB) and shared.  Arrays farther from the shell than the
tables' 11 mm (free connectors nearby) are passed to the direct model.  The interpolation kernels
and the gap-node caches (a connector whose magnet alone moves costs the gap sums only) are in
:mod:`freesn_sim.tableinterp`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freesn_agent.frames import vehicle_matrix
from freesn_agent.grid import grid
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec

from .field import EARTH_FIELD_W, ArrayPose, NodeFieldModel, resolve_shell
from .response import (
    N_MOMENTS,
    MotionGrid,
    connector_key,
    connector_response,
)
from .shell import ShellModel
from .tableinterp import GapNodeCache, gap_axis, interpolate
from .variation import StrutVariation

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: interactions bounded below this (T) are not evaluated: 10 nT, 1/150 of an MLX90393 LSB
NEGLIGIBLE = 1e-8

# ---------------------------------------------------------------------- the model


class PoseFieldModel:
    """Field at the sensors of any number of nodes from their connectors' poses (same physics
    as :class:`freesn_sim.field.NodeFieldModel`, PHYSICS.md gives the validated error).

    ``shell``: ``True`` (default :class:`ShellModel`, l_max 160), ``False`` (free space) or a
    :class:`ShellModel`; ``earth_field_w (3,)`` T in the world frame (default
    :data:`freesn_sim.field.EARTH_FIELD_W`), passed by the shell's T_1 plus its interaction with
    the saturated patches; ``interaction``: add the first-order interaction of arrays through
    the saturation (module docstring); ``min_pair_angle`` (rad): pairs of arrays closer than this
    (below the paper's 55° minimum, Sec. III-B) are left without it; ``cache_dir``: disk cache of
    the connector tables (default ``FREESN_SIM_CACHE``, :mod:`freesn_sim.response`);
    ``gap_cache``: keep the angular interpolations per array pose (:class:`GapNodeCache`), so a
    connector whose magnet alone moves costs the gap sums only (sums in float64 of the float32
    tables: within 1e-8 T of the float32 sums of ``gap_cache=False``, and exactly equivariant).
    """

    def __init__(
        self,
        spec: ModuleSpec = SPEC,
        shell: bool | ShellModel = True,
        earth_field_w: ArrayLike = EARTH_FIELD_W,
        mgrid: MotionGrid | None = None,
        interaction: bool = True,
        min_pair_angle: float = math.radians(40.0),
        cache_dir: str | Path | None = None,
        gap_cache: bool = True,
    ) -> None:
        self.spec = spec
        self.shell = resolve_shell(shell, spec)
        self.mgrid = mgrid or MotionGrid()
        self.earth_field_w = np.asarray(earth_field_w, dtype=np.float64).reshape(3)
        sat = self.shell is not None and self.shell.params.saturation
        self.interaction = bool(interaction and sat)
        self.cos_pair_max = math.cos(min_pair_angle)
        self.cache_dir = cache_dir
        sh = self.shell
        self._t1 = float(sh.T[1]) if sh is not None else 1.0
        self._a1 = float(sh.alpha[1]) if sh is not None else 1.0
        self._sites = grid().sites
        self._gaps = self.mgrid.gap
        self.gap_max = float(self._gaps[-1])
        self._scale = (1.0 + self._gaps / spec.sensor_depth) ** 3  # gap axis: (1+g/depth)³·B
        self._st_u = self.mgrid.stencil()[1]
        mg = self.mgrid
        self._rows = {
            "field": len(self._gaps) * len(mg.field.theta) * len(mg.field.phi),
            "load": len(self._gaps) * len(mg.load.theta) * len(mg.load.phi),
        }
        self._width = {"field": 3, "load": 2}
        self._flat: dict[str, NDArray[np.float32]] = {}
        self._cap = 0
        # the saturated patch's response, from the nominal array, shared by every connector
        self._inter: NDArray[np.float32] | None = None  # (rows, 36)
        self._proj = np.zeros((len(self._gaps), 2, N_MOMENTS, len(self._st_u)))
        self._gmax = np.zeros((len(self._gaps), 2 * N_MOMENTS))  # max |inter| per moment
        self._keys: list[str] = []
        self._by_content: dict[bytes, int] = {}  # variation + side fingerprint -> table index
        self._direct: NodeFieldModel | None = None
        self.gap_cache = gap_cache
        self.caches = {name: GapNodeCache() for name in ("field", "load", "interaction")}

    # ------------------------------------------------------------------ tables
    @property
    def n_connectors(self) -> int:
        """Connector tables held."""
        return len(self._keys)

    @property
    def nbytes(self) -> int:
        """Memory allocated for the tables (B; the per-connector arrays grow by doubling)."""
        shared = 0 if self._inter is None else self._inter.nbytes + self._proj.nbytes
        return sum(a.nbytes for a in self._flat.values()) + shared

    def connector(self, variation: StrutVariation, side: Side) -> int:
        """Index of the tables of connector ``(variation, side)``, building or loading them the
        first time (:func:`freesn_sim.response.connector_response`)."""
        fp = b"".join(
            np.ascontiguousarray(a, dtype=np.float64).tobytes()
            for a in (variation.remanence_scale, variation.offset, variation.height_offset)
        ) + bytes([int(side)])
        idx = self._by_content.get(fp)
        if idx is not None:
            return idx
        key = connector_key(variation, side, self.shell, self.spec, self.mgrid, False)
        if key in self._keys:
            idx = self._keys.index(key)
        else:
            r = connector_response(variation, side, self.shell, self.spec, self.mgrid,
                                   self.cache_dir, patch_response=False)  # fmt: skip
            scaled = r.field * self._scale[:, None, None, None].astype(np.float32)
            self._append(key, scaled, r.load)
            idx = len(self._keys) - 1
        if self.interaction and self._inter is None:
            self._load_patch_response()
        self._by_content[fp] = idx
        return idx

    def prepare(self, connectors: Iterable[tuple[StrutVariation, Side]]) -> None:
        """Build or load the tables of ``connectors`` now (instead of at their first use), with
        progress (:mod:`freesn_sim.progress`: minutes when nothing is cached)."""
        from .progress import Progress

        items = list(connectors)
        with Progress(len(items), "field tables", unit="connectors") as prog:
            for var, side in items:
                self.connector(var, side)
                prog.advance()

    def _load_patch_response(self) -> None:
        """The saturated patch's response tables (``inter``, ``proj``) of the nominal array: the
        kernels of every connector's patch (its variation changes them by a few %, PHYSICS.md)."""
        from .variation import StrutVariation

        r = connector_response(StrutVariation.nominal(self.spec), Side.LOWER, self.shell,
                               self.spec, self.mgrid, self.cache_dir)  # fmt: skip
        ng = len(self._gaps)
        self._inter = np.ascontiguousarray(r.inter.reshape(-1, 2 * N_MOMENTS * 3))
        self._proj = r.proj
        self._gmax = np.linalg.norm(r.inter, axis=-1).reshape(ng, -1, 2 * N_MOMENTS).max(axis=1)

    def _append(self, key: str, field: NDArray[np.float32], load: NDArray[np.float32]) -> None:
        n = len(self._keys)
        if n == self._cap:  # grow by doubling: amortised O(1) copies per connector
            new = max(4, 2 * self._cap)
            for k in self._rows:
                a = np.zeros((new * self._rows[k], self._width[k]), dtype=np.float32)
                if k in self._flat:
                    a[: n * self._rows[k]] = self._flat[k][: n * self._rows[k]]
                self._flat[k] = a
            self._cap = new
        for k, arr in (("field", field), ("load", load)):
            r = self._rows[k]
            self._flat[k][n * r : (n + 1) * r] = arr.reshape(r, self._width[k])
        self._keys.append(key)

    # ------------------------------------------------------------------ fields
    def earth_field_n(self, R_w_n: F64 | None) -> F64:
        """Earth's field ``(3,)`` in the node frame (``R_w_n`` None: node frame = world)."""
        if R_w_n is None:
            return self.earth_field_w.copy()
        out: F64 = np.asarray(R_w_n, dtype=np.float64).T @ self.earth_field_w
        return out

    def field_at_sensors(self, arrays: Sequence[ArrayPose], R_w_n: F64 | None = None) -> F64:
        """Field ``(42, 3)`` (T, NODE frame) at one node's sensors, incl. the earth's field —
        the same call as :meth:`freesn_sim.field.NodeFieldModel.field_at_sensors`."""
        out: F64 = self.field_at_sensors_many([arrays], [R_w_n])[0]
        return out

    def field_at_sensors_many(
        self,
        nodes: Sequence[Sequence[ArrayPose]],
        R_w_n: Sequence[F64 | None] | None = None,
    ) -> F64:
        """Field ``(n, 42, 3)`` (T, each node's frame) at the sensors of ``n`` nodes, node ``i``
        carrying the arrays ``nodes[i]`` and world rotation ``R_w_n[i] (3, 3)`` (None: the
        node frame is the world's), incl. the earth's field; one vectorised evaluation."""
        n = len(nodes)
        rot = [None] * n if R_w_n is None else list(R_w_n)
        if len(rot) != n:
            raise ValueError("field_at_sensors_many: one R_w_n per node")
        be = np.stack([self.earth_field_n(r) for r in rot]) if n else np.zeros((0, 3))
        conn, node, p, heading, gap = [], [], [], [], []
        far: dict[int, list[ArrayPose]] = {}
        for i, arrays in enumerate(nodes):
            for pose in arrays:
                g = pose.gap()
                if g > self.gap_max:  # beyond the tables (a free connector nearby)
                    far.setdefault(i, []).append(pose)
                    continue
                conn.append(self.connector(pose.variation, pose.side))
                node.append(i)
                p.append(pose.p_n)
                heading.append(pose.heading)
                gap.append(g)
        if conn:
            pn = np.asarray(p, dtype=np.float64).reshape(-1, 3)
            pn = pn / np.linalg.norm(pn, axis=1, keepdims=True)
            R = vehicle_matrix(pn, np.asarray(heading, dtype=np.float64))
            out = self.field_of_arrays(np.asarray(conn), np.asarray(node), R, np.asarray(gap), be)
        else:
            out = np.broadcast_to(self._t1 * be[:, None, :], (n, 42, 3)).copy()
        for i, poses in far.items():
            if self._direct is None:
                sh: bool | ShellModel = False if self.shell is None else self.shell
                self._direct = NodeFieldModel(self.spec, shell=sh, earth_field_w=(0.0, 0.0, 0.0))
            out[i] += self._direct.field_at_sensors(poses)
        return out

    @staticmethod
    def _pose_keys(conn: I64, R_n_v: F64) -> list[bytes]:
        """Per array: its table index (8 bytes) then its pose ``R_n_v`` (72 bytes)."""
        c = np.asarray(conn, dtype=np.int64)
        r = np.ascontiguousarray(R_n_v, dtype=np.float64).reshape(len(c), 9)
        return [a.tobytes() + b.tobytes() for a, b in zip(c, r, strict=True)]

    def field_of_arrays(self, conn: I64, node: I64, R_n_v: F64, gap: F64, be_n: F64) -> F64:
        """The vectorised kernel: field ``(n, 42, 3)`` (T, node frames) of ``k`` arrays.

        ``conn (k,)`` table indices (:meth:`connector`), ``node (k,)`` node index in
        ``0 … n−1``, ``R_n_v (k, 3, 3)`` array → node rotations, ``gap (k,)`` m (≤ 11 mm),
        ``be_n (n, 3)`` the earth's field in each node frame (T)."""
        n, k = len(be_n), len(conn)
        mg, sites = self.mgrid, self._sites
        out = np.broadcast_to(self._t1 * be_n[:, None, :], (n, 42, 3)).copy()
        if k == 0:
            return out
        v = np.einsum("kji,mj->kmi", R_n_v, sites)  # sensor directions in the array frames
        gi, gw = gap_axis(self._gaps, gap, cubic=True)
        keys = self._pose_keys(conn, R_n_v) if self.gap_cache else None
        if keys is not None:
            b = self.caches["field"].lookup(
                self._flat["field"], mg.field, True, keys, conn * self._rows["field"], v, gi, gw
            )
        else:
            rep = np.repeat(np.arange(k), 42)
            base = conn[rep] * self._rows["field"]
            b = interpolate(
                self._flat["field"], base, mg.field, v.reshape(-1, 3), gi[rep], gw[rep], True
            ).reshape(k, 42, 3)
        s = (1.0 + np.clip(gap, 0.0, self.gap_max) / self.spec.sensor_depth) ** 3
        b /= s[:, None, None]
        if self.interaction:
            b += self._interaction(conn, node, R_n_v, gap, be_n, v, gi, gw, keys)
        bn = np.einsum("kij,kmj->kmi", R_n_v, b)
        np.add.at(out, node, bn)
        return out

    def _interaction(
        self,
        conn: I64,
        node: I64,
        R: F64,
        gap: F64,
        be_n: F64,
        v: F64,
        gi: I64,
        gw: F64,
        keys: list[bytes] | None = None,
    ) -> F64:
        """First-order interaction through the saturation ``(k, 42, 3)`` (T, array frames):
        each array's patch response to the other arrays' and the earth's ``(d, D)``; ``keys``:
        the arrays' pose keys (:meth:`_pose_keys`) to use the gap-node caches with."""
        k, mg = len(conn), self.mgrid
        if self._inter is None:  # interaction switched on after the connectors were loaded
            self._load_patch_response()
        st = np.einsum("kij,mj->kmi", R, self._st_u)  # stencil points, node frame (k, M, 3)
        m = st.shape[1]
        ext = np.zeros((k, m, 2))
        same = node[:, None] == node[None, :]
        np.fill_diagonal(same, False)
        pz = R[:, :, 2]
        a_i, a_j = np.nonzero(same & (pz @ pz.T <= self.cos_pair_max))
        if len(a_i):
            vj = np.einsum("pji,pmj->pmi", R[a_j], st[a_i]).reshape(-1, 3)  # in j's frame
            lgi, lgw = gap_axis(self._gaps, gap[a_j], cubic=False)
            if keys is not None:  # a pair's key: j's table and pose, then i's pose
                pk = [
                    keys[j] + keys[i][8:] for i, j in zip(a_i.tolist(), a_j.tolist(), strict=True)
                ]
                vals = self.caches["load"].lookup(
                    self._flat["load"], mg.load, False, pk, conn[a_j] * self._rows["load"],
                    vj.reshape(len(a_j), m, 3), lgi, lgw,
                )  # fmt: skip
            else:
                rep = np.repeat(np.arange(len(a_j)), m)
                base = conn[a_j][rep] * self._rows["load"]
                vals = interpolate(self._flat["load"], base, mg.load, vj, lgi[rep], lgw[rep], False)
            np.add.at(ext, a_i, vals.reshape(-1, m, 2))
        bn = np.einsum("kmi,ki->km", st, be_n[node])  # the earth's normal field on the patch
        ext[..., 0] += (1.0 - self._t1) * bn
        ext[..., 1] += (self._a1 - self._t1) * bn
        pgi, pgw = gap_axis(self._gaps, gap, cubic=False)
        proj = (
            pgw[:, 0, None, None, None] * self._proj[pgi[:, 0]]
            + pgw[:, 1, None, None, None] * self._proj[pgi[:, 1]]
        )  # (k, 2, 6, M)
        coef = np.einsum("kqmp,kpq->kqm", proj, ext).reshape(k, 2 * N_MOMENTS)
        # skip arrays whose interaction is bounded below NEGLIGIBLE (unsaturated, no neighbour)
        gmax = self._gmax[gi].max(axis=1)  # (k, 12) over the gap nodes used
        bound = np.sum(np.abs(coef) * gmax, axis=1) * np.abs(gw).sum(axis=1)
        out = np.zeros((k, 42, 3))
        use = np.flatnonzero(bound >= NEGLIGIBLE)
        if len(use) == 0:
            return out
        assert self._inter is not None
        if keys is not None:  # one shared table: the pose alone is the key
            g = self.caches["interaction"].lookup(
                self._inter, mg.interaction, False, [keys[i][8:] for i in use.tolist()],
                np.zeros(len(use), dtype=np.int64), v[use], gi[use], gw[use],
            )  # fmt: skip
        else:
            rep = np.repeat(use, 42)
            base = np.zeros(len(rep), dtype=np.int64)  # one shared table
            vv = v[use].reshape(-1, 3)
            g = interpolate(self._inter, base, mg.interaction, vv, gi[rep], gw[rep], False)
        g = g.reshape(len(use), 42, 2 * N_MOMENTS, 3)
        out[use] = np.einsum("kiqc,kq->kic", g, coef[use])
        return out
