"""Table interpolation for the pose field model (:mod:`freesn_sim.posefield`): the tensor-product
kernels over a connector table's (gap, θ, φ) grid and the gap-node caches that reuse their angular
part while an array keeps its pose.

Tables are stored flat, ``(rows, C)`` float32, one ``(n_gap, nθ, nφ, C)`` block per connector
(:class:`freesn_sim.response.TableGrid`); θ is cubic Hermite mirrored through the poles, φ periodic,
the gap cubic or linear.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .response import TableGrid

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

# ---------------------------------------------------------------------- interpolation kernels


def _hermite(x: F64, x0: F64, x1: F64, x2: F64, x3: F64) -> F64:
    """Weights ``(4, N)`` of the cubic Hermite interpolant on nodes x0 ≤ x1 < x2 ≤ x3 at
    x ∈ [x1, x2], slopes by central differences (Catmull-Rom on uniform nodes)."""
    h = x2 - x1
    s = np.clip((x - x1) / h, 0.0, 1.0)
    s2, s3 = s * s, s * s * s
    h00, h10 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s
    h01, h11 = -2 * s3 + 3 * s2, s3 - s2
    ca = h10 * h / (x2 - x0)
    cb = h11 * h / (x3 - x1)
    out: F64 = np.stack([-ca, h00 - cb, h01 + ca, cb])
    return out


def gap_axis(nodes: F64, gap: F64, cubic: bool) -> tuple[I64, F64]:
    """Node indices and weights ``(N, 4)`` (cubic) or ``(N, 2)`` (linear) on the gap axis;
    gaps are clamped to the nodes' range, the end intervals use one-sided slopes."""
    n = len(nodes)
    g = np.clip(gap, nodes[0], nodes[-1])
    i1 = np.clip(np.searchsorted(nodes, g, side="right") - 1, 0, n - 2)
    if not cubic:
        s = (g - nodes[i1]) / (nodes[i1 + 1] - nodes[i1])
        return np.stack([i1, i1 + 1], -1), np.stack([1.0 - s, s], -1)
    idx = np.stack([np.maximum(i1 - 1, 0), i1, i1 + 1, np.minimum(i1 + 2, n - 1)], -1)
    x = nodes[idx]
    return idx, _hermite(g, x[:, 0], x[:, 1], x[:, 2], x[:, 3]).T


def theta_axis(nodes: F64, theta: F64, cubic: bool) -> tuple[I64, NDArray[np.bool_], F64]:
    """Indices, pole flips and weights ``(N, k)`` on the polar-angle axis ``nodes`` (rad,
    0 … π).  Cubic: the neighbours beyond a pole are the mirrored nodes (θ → −θ, 2π − θ), read
    at φ + π (``flip``)."""
    n = len(nodes)
    it = np.clip(np.searchsorted(nodes, theta, side="right") - 1, 0, n - 2)
    if not cubic:
        s = np.clip((theta - nodes[it]) / (nodes[it + 1] - nodes[it]), 0.0, 1.0)
        idx = np.stack([it, it + 1], -1)
        return idx, np.zeros(idx.shape, dtype=bool), np.stack([1.0 - s, s], -1)
    ext = np.concatenate([[-nodes[1]], nodes, [2.0 * math.pi - nodes[-2]]])
    j = it[:, None] + np.arange(-1, 3)[None, :]  # node indices it-1 … it+2
    x = ext[j + 1]
    flip = (j < 0) | (j > n - 1)
    idx = np.where(j < 0, -j, np.where(j > n - 1, 2 * (n - 1) - j, j))
    w = _hermite(theta, x[:, 0], x[:, 1], x[:, 2], x[:, 3]).T
    return idx, flip, w


def phi_axis(n_phi: int, phi: F64, cubic: bool) -> tuple[I64, F64]:
    """Indices and weights ``(N, k)`` on the periodic, uniform azimuth axis of ``n_phi``
    nodes (φ in rad, any range)."""
    u = np.mod(phi * (n_phi / (2.0 * math.pi)), n_phi)
    i = np.floor(u).astype(np.int64)
    s = u - i
    if not cubic:
        return np.stack([i % n_phi, (i + 1) % n_phi], -1), np.stack([1.0 - s, s], -1)
    s2, s3 = s * s, s * s * s
    w = np.stack(
        [
            -0.5 * (s3 - 2 * s2 + s),
            (2 * s3 - 3 * s2 + 1) - 0.5 * (s3 - s2),
            (-2 * s3 + 3 * s2) + 0.5 * (s3 - 2 * s2 + s),
            0.5 * (s3 - s2),
        ],
        -1,
    )
    return (i[:, None] + np.arange(-1, 3)[None, :]) % n_phi, w


def interpolate(
    flat: NDArray[np.float32],
    base: I64,
    tg: TableGrid,
    v: F64,
    gi: I64,
    gw: F64,
    cubic_angles: bool,
) -> F64:
    """Tensor-product interpolation of tables stored ``flat (rows, C)`` at unit vectors
    ``v (N, 3)`` (table frame), one table per point starting at row ``base (N,)``; a table is
    ``(n_gap, nθ, nφ, C)`` on grid ``tg`` and ``gi, gw (N, kg)`` are the gap indices and weights.
    Returns ``(N, C)``."""
    theta = np.arccos(np.clip(v[:, 2], -1.0, 1.0))
    phi = np.arctan2(v[:, 1], v[:, 0])
    nt, npz = len(tg.theta), len(tg.phi)
    ti, tflip, tw = theta_axis(tg.theta, theta, cubic_angles)
    pi, pw = phi_axis(npz, phi, cubic_angles)
    p = (pi[:, None, :] + (npz // 2) * tflip[:, :, None]) % npz  # (N, kt, kp)
    row = gi[:, :, None] * nt + ti[:, None, :]  # (N, kg, kt)
    idx = base[:, None, None, None] + row[..., None] * npz + p[:, None, :, :]
    w = gw[:, :, None, None] * tw[:, None, :, None] * pw[:, None, None, :]
    n = len(v)
    vals = np.take(flat, idx.reshape(n, -1), axis=0)  # (N, K, C) float32
    # float32 products and sums: ≤ 1e-6 relative, 0.04 µT at 40 mT (measured ≤ 0.01 µT)
    out: F64 = np.matmul(w.astype(np.float32).reshape(n, 1, -1), vals)[:, 0, :].astype(np.float64)
    return out


def angular_at_gap_nodes(
    flat: NDArray[np.float32],
    base: I64,
    tg: TableGrid,
    v: F64,
    qs: I64,
    js: I64,
    cubic_angles: bool,
) -> F64:
    """``A_q[g]`` ``(n, kj, P, C)``: the angular interpolation of item ``qs[i]``'s table (rows
    from ``base[q]``) at its points ``v[q] (P, 3)`` at each of the gap nodes ``js[i] (kj,)`` —
    :func:`interpolate` with one gap node of weight 1, the angular stencil computed once per
    point for all ``kj`` nodes."""
    n, kj = js.shape
    npt = v.shape[1]
    pts = v[qs].reshape(-1, 3)
    theta = np.arccos(np.clip(pts[:, 2], -1.0, 1.0))
    phi = np.arctan2(pts[:, 1], pts[:, 0])
    nt, npz = len(tg.theta), len(tg.phi)
    ti, tflip, tw = theta_axis(tg.theta, theta, cubic_angles)
    pi, pw = phi_axis(npz, phi, cubic_angles)
    p = (pi[:, None, :] + (npz // 2) * tflip[:, :, None]) % npz  # (n·P, kt, kp)
    kt, kp = p.shape[1], p.shape[2]
    w = (tw[:, :, None] * pw[:, None, :]).reshape(n * npt, 1, kt * kp)  # as interpolate's
    row = ti[:, :, None] + np.repeat(js, npt, axis=0)[:, None, :] * nt  # (n·P, kt, kj)
    b0 = np.repeat(base[qs], npt)[:, None, None, None]
    idx = b0 + row[:, :, None, :] * npz + p[:, :, :, None]  # (n·P, kt, kp, kj)
    c = flat.shape[1]
    vals = np.take(flat, idx.reshape(n * npt, -1), axis=0)  # (n·P, K·kj, C) float32
    # one (1, K) @ (K, kj·C) product per point, every gap node in one pass, in float64: the
    # sums of float32 products would depend on the BLAS kernel's blocking (≈ 3e-9 T at 30 mT)
    out: F64 = np.matmul(w, vals.reshape(n * npt, kt * kp, kj * c).astype(np.float64)).reshape(
        n, npt, kj, c
    )
    return out.transpose(0, 2, 1, 3)


class GapNodeCache:
    """Angular interpolations of a table at each gap node, kept per array pose.

    A tensor-product lookup separates: ``Σ_g w_g Σ_{θ,φ} w_θ w_φ T[g, θ, φ] = Σ_g w_g A[g]`` with
    ``A[g]`` the angular interpolation at gap node ``g``.  While an array keeps its pose and only
    its magnet moves (the identification swing, Sec. III-C; a lifter), ``A`` is reused and a
    lookup costs the gap sum alone.  Entries are keyed by the array's table and pose (bytes);
    the oldest half is dropped past ``max_keys``.  ``hits`` / ``misses`` count gap-node values.

    A pose seen for the first time, or again at the same gap, is served by :func:`interpolate`
    (as without the cache), and only remembered: an array that rolls gets a new pose every step
    and would never reuse its values.  Its values are kept once the same pose comes back at
    another gap (a magnet moved).  So a state evaluated twice in a row reads the same numbers,
    and the two paths differ by the float32 rounding of the direct sums (≤ 1e-8 T).  The
    direct sums of the last read of each pose are kept with the gap they were read at: an array
    read again at the same pose and gap (it stands still while a neighbour on its node swings)
    gets those numbers back — the same inputs, the same values — instead of the sums again
    (``repeats`` counts them).
    """

    def __init__(self, max_keys: int = 2048) -> None:
        self.max_keys = max_keys
        self._d: dict[bytes, dict[int, F64]] = {}
        self._seen: dict[bytes, bytes] = {}  # pose key -> gap nodes and weights it was read at
        #: pose key -> (gap nodes and weights, the direct sums (P, C) read there)
        self._last: dict[bytes, tuple[bytes, F64]] = {}
        self.hits = 0
        self.misses = 0
        self.repeats = 0

    def lookup(
        self,
        flat: NDArray[np.float32],
        tg: TableGrid,
        cubic_angles: bool,
        keys: Sequence[bytes],
        base: I64,
        v: F64,
        gi: I64,
        gw: F64,
    ) -> F64:
        """``Σ_g gw[q, g] A_q[gi[q, g]]`` ``(Q, P, C)`` for ``Q`` items (an array, or a pair of
        arrays) with points ``v (Q, P, 3)`` in the table frame, table rows from ``base (Q,)``,
        gap nodes and weights ``gi, gw (Q, kg)`` — :func:`interpolate` of the same points
        regrouped, with every missing ``A_q[g]`` computed in one call."""
        nq, kg = gi.shape
        npt = v.shape[1]
        d, seen, last = self._d, self._seen, self._last
        direct: list[int] = []  # first sighting (or the same gap again): the plain sums
        sigs: list[bytes] = []  # their gap nodes and weights
        new: list[int] = []  # the pose came back at another gap: every gap node at once
        out: F64 = np.empty((nq, npt, flat.shape[1]))
        skip: set[int] = set()
        for q in range(nq):
            key = keys[q]
            if key in d:
                continue
            sig = gi[q].tobytes() + gw[q].tobytes()
            if seen.get(key, sig) == sig:
                seen[key] = sig
                prev = last.get(key)
                if prev is not None and prev[0] == sig:  # read here before: its sums
                    out[q] = prev[1]
                    skip.add(q)
                    self.repeats += 1
                else:
                    direct.append(q)
                    sigs.append(sig)
            else:
                del seen[key]
                last.pop(key, None)
                new.append(q)
        if direct:
            qd = np.asarray(direct, dtype=np.int64)
            rep = np.repeat(qd, npt)
            out[qd] = interpolate(
                flat, base[rep], tg, v[qd].reshape(-1, 3), gi[rep], gw[rep], cubic_angles
            ).reshape(len(qd), npt, -1)
            for q, sig in zip(direct, sigs, strict=True):
                last[keys[q]] = (sig, out[q].copy())
        skip.update(direct)
        cached = [q for q in range(nq) if q not in skip]  # rows of vals
        if not cached:
            self._trim()
            return out
        gil = gi.tolist()
        if new:
            qn = np.asarray(new, dtype=np.int64)
            got = angular_at_gap_nodes(flat, base, tg, v, qn, gi[qn], cubic_angles)
            for q, a in zip(new, got, strict=True):  # merged: a pose may come twice
                d.setdefault(keys[q], {}).update(zip(gil[q], a, strict=True))
            self.misses += len(new) * kg
        skip.update(new)
        miss: list[tuple[int, int]] = []  # (item, gap node): a gap node not yet held
        for q in cached:
            if q in skip:
                continue
            ent = d[keys[q]]
            for j in gil[q]:
                if j not in ent:
                    miss.append((q, j))
        self.hits += (len(cached) - len(new)) * kg - len(miss)
        if miss:
            qs = np.array([m[0] for m in miss], dtype=np.int64)
            js = np.array([[m[1]] for m in miss], dtype=np.int64)
            got = angular_at_gap_nodes(flat, base, tg, v, qs, js, cubic_angles)[:, 0]
            for (q, j), a in zip(miss, got, strict=True):
                d[keys[q]][j] = a
            self.misses += len(miss)
        # every gap node of every cached item is held now: one stack, in (item, slot) order
        vals = np.stack([d[keys[q]][j] for q in cached for j in gil[q]]).reshape(
            len(cached), kg, npt, flat.shape[1]
        )
        out[cached] = np.einsum("qg,qgpc->qpc", gw[cached], vals)
        self._trim()  # after the reads: no entry this call uses is dropped under it
        return out

    def _trim(self) -> None:
        """Past ``max_keys`` poses, drop the oldest half (dicts keep insertion order)."""
        for table in (self._d, self._seen, self._last):
            if len(table) > self.max_keys:
                for old in list(table)[: len(table) // 2]:
                    del table[old]
