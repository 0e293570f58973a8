"""Geometry of the Fig. 18 rolling behaviour: rolls of a strut tetrahedron over a base edge as
library meta-tasks (Sec. V-B), written out as ``freesn_coordinator/behaviours/fig18-rolling.toml``.

One roll over the hinge edge ``(h1, h2)`` with rear base node ``r`` and apex ``p`` (Sec. VII-B,
Fig. 18 (b)-(d), as read here):

1. **open**: the strut ``r–p`` lets go of ``p`` (its magnet raised to 10 mm; the "double-arm
   configuration": it and the apex strut are the two free arms); the top struts shift back;
2. **lower the front arm**: the triangle ``h1 h2 p`` turns about the hinge line until ``p`` lies on
   the table at ``p'``, the mirror image of ``r`` across the hinge (struts ``h1–p`` and ``h2–p``
   driven from ``h1`` and ``h2`` through waypoints on the circle about the hinge — a great-circle
   arc from each end would not keep the triangle's shape);
3. **raise the rear arm**: the triangle ``h1 h2 r`` turns about the hinge up to the new apex
   ``r'`` over ``h1 h2 p'`` (the top struts shifted forward first, so that the centre of mass stays
   over the new base when ``r`` leaves the table);
4. **close**: the free strut on ``r`` points at ``p'`` and lowers its magnet: the tetrahedron is
   closed one face further on.

The rear arm and the front arm turn with ``hinge`` tasks (:mod:`freesn_agent.control.hinge`:
each hinge strut's vehicle x axis set normal to its face, then constant Eq. 26 wheel speeds — the
rigid turn of the triangle about the edge), not the shortest-arc ``vehicle`` task, which steers a
strut that the closed triangle will not let spin.  The opening and the closing are followed by
``disconnect`` / ``connect`` tasks, so the next step waits for the re-identified topology.

Geometric expectation: a roll moves the base triangle's centroid by twice its inradius,
``2 · a / (2√3) = a/√3`` (a = 2·l_S = 0.197 m: 0.1137 m) along the hinge's outward normal.  Rolls
over the front edge (normal 0°), then the edges at +60°, 0°, −60° advance it by
``a/√3 · (1 + ½ + 1 + ½) = √3 a`` = 0.341 m forward — three face advances — with no net sideways
travel; the centre of mass of the whole structure moves the same up to where the apex strut ends
(±0.43 kg · 0.1 m / 4.25 kg ≈ ±1 cm).

Connector separation: the node's localizer tells arrays apart only when they are at least 55°
apart on the sphere (Sec. III-B), so every vehicle target of a free arm (the opened strut, the
apex strut) should stay at least ``MIN_SEPARATION_DEG`` from the other connectors of its node
at that moment of the plan (:func:`clear_target`: the nearest direction that is, when the wanted
one is not).  The apex strut's targets are cleared: leaning back once the apex has landed it lay
32° from the two front struts, and the node's localizer merged them (what stopped the roll in
the swarm).  The free arm's shift "horizontal towards the hinge" is *not* cleared: it lies 30°
from both base struts of its node, but raised out of their way (63°) it changed the rear
raise's dynamics and the truth-driven run failed in roll 2 — open.

Run ``python -m freesn_lab.rolling`` to print the behaviour file.  Targets are unit vectors in the
H frame of the node a vehicle sits on, taken as aligned with W (a node's H frame follows its yaw
only, and every hinge here is horizontal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

EDGE = 0.197  # m, node centre to node centre along a strut (2 l_S, Table I geometry)
WAYPOINTS = 3  # per arm motion (front lowering: hinge turns synchronised with the apex strut)
RAISE_STAGES = 1  # hinge turns per rear-arm raise
#: the fig18 scenario: node name -> (id, initial position)
NODES = {
    "a": np.array([-EDGE * math.sqrt(3) / 2, 0.0, 0.06]),
    "b": np.array([0.0, -EDGE / 2, 0.06]),
    "c": np.array([0.0, EDGE / 2, 0.06]),
}
NODES["d"] = np.array([-EDGE * math.sqrt(3) / 6, 0.0, 0.06 + EDGE * math.sqrt(2.0 / 3.0)])
#: strut name -> (lower node, upper node or None)
STRUTS = {
    "s1": ("a", "b"),
    "s2": ("b", "c"),
    "s3": ("c", "a"),
    "s4": ("a", "d"),
    "s5": ("b", "d"),
    "s6": ("c", "d"),
    "top": ("d", None),
}
TOP = "top"
#: least angle (deg) between a free arm's target and the other connectors of its node: the
#: localizer's 55° (Sec. III-B) plus room for the arm's control error and the node's roll
MIN_SEPARATION_DEG = 65.0


def _sphere(n: int = 6000) -> F64:
    """``(n, 3)`` near-uniform unit vectors (Fibonacci lattice), the candidates of
    :func:`clear_target`."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    r = np.sqrt(1.0 - z * z)
    out: F64 = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    return out


_CANDIDATES = _sphere()
#: separation (deg) the free arm's shift towards the hinge keeps from its node's base struts
#: (None: the shift is not cleared; see the module docstring)
ARM_CLEAR_DEG: float | None = None


#: least elevation (rad) of a moved target: a free arm never points into the table (the world
#: has no strut–table contact to stop it)
MIN_ELEVATION = math.radians(5.0)


def clear_target(
    target: F64,
    others: list[F64],
    min_deg: float = MIN_SEPARATION_DEG,
    max_elevation: float = math.pi / 2,
) -> F64:
    """``target`` (unit) if it is at least ``min_deg`` from every unit vector of ``others``,
    else the nearest direction that is and rises at least ``MIN_ELEVATION`` and at most
    ``max_elevation`` (rad) (candidates on a 6,000-point lattice, ≈ 2.6° apart)."""
    t = _unit(target)
    if not others:
        return t
    o = np.array([_unit(v) for v in others])
    c = math.cos(math.radians(min_deg))
    if float((o @ t).max()) <= c:
        return t
    z = _CANDIDATES[:, 2]
    ok = ((_CANDIDATES @ o.T).max(axis=1) <= c) & (z >= math.sin(MIN_ELEVATION))
    ok &= z <= math.sin(max_elevation)
    if not ok.any():
        raise ValueError(f"no direction {min_deg} deg clear of {len(others)} connectors")
    cand = _CANDIDATES[ok]
    out: F64 = cand[int(np.argmax(cand @ t))]
    return out


def _unit(v: F64) -> F64:
    out: F64 = v / np.linalg.norm(v)
    return out


def _rotate(v: F64, axis: F64, angle: float) -> F64:
    """Rodrigues: ``v`` turned by ``angle`` (rad) about unit ``axis``."""
    c, s = math.cos(angle), math.sin(angle)
    out: F64 = v * c + np.cross(axis, v) * s + axis * (axis @ v) * (1.0 - c)
    return out


@dataclass
class Roll:
    """One roll: hinge nodes, rear node, apex, the strut opened and where everything goes."""

    h1: str
    h2: str
    rear: str
    apex: str
    opened: str  # the strut rear–apex
    p_new: F64  # apex's landing place p'
    r_new: F64  # rear node's new apex place r'
    normal: F64  # hinge's outward horizontal normal (forward of this roll)


def _strut_between(x: str, y: str) -> str:
    for name, (lo, up) in STRUTS.items():
        if {lo, up} == {x, y}:
            return name
    raise KeyError((x, y))


def _side_on(strut: str, node: str) -> str:
    return "lower" if STRUTS[strut][0] == node else "upper"


def plan(pos: dict[str, F64], rolls: int = 4) -> list[Roll]:
    """The rolls from positions ``pos`` (m): each over the base edge whose outward normal points
    most along +x (the one just crossed excluded), the ±60° edges taken alternately."""
    pos = {k: v.copy() for k, v in pos.items()}
    out = []
    side = 1.0
    for _ in range(rolls):
        base = sorted((n for n in pos if pos[n][2] < 0.1), key=lambda n: n)
        apex = next(n for n in pos if n not in base)
        cen = np.mean([pos[n] for n in base], axis=0)
        best = None
        for r in base:
            h1, h2 = (n for n in base if n != r)
            mid = (pos[h1] + pos[h2]) / 2
            nrm = _unit((mid - cen) * [1, 1, 0])
            score = nrm[0] + 1e-3 * side * nrm[1]
            if best is None or score > best[0]:
                best = (score, r, h1, h2, nrm)
        assert best is not None
        _, r, h1, h2, nrm = best
        if abs(nrm[1]) > 0.1:
            side = -side
        u = _unit(pos[h2] - pos[h1])
        foot = pos[h1] + u * (u @ (pos[r] - pos[h1]))
        p_new = 2 * foot - pos[r]
        tri = (pos[h1] + pos[h2] + p_new) / 3
        r_new = tri + np.array([0.0, 0.0, EDGE * math.sqrt(2.0 / 3.0)])
        out.append(Roll(h1, h2, r, apex, _strut_between(r, apex), p_new, r_new, nrm))
        pos[apex], pos[r] = p_new, r_new
    return out


def _hinge_angle(h: F64, u: F64, x: F64, y: F64) -> float:
    """Signed angle (rad) about unit ``u`` through ``h`` from point ``x`` to point ``y``."""
    a, b = x - h, y - h
    a, b = a - u * (u @ a), b - u * (u @ b)
    return math.atan2(float(u @ np.cross(a, b)), float(a @ b))


def _vehicle(strut: str, node: str, target: F64, timeout: float | None = None) -> str:
    t = ", ".join(f"{c:.6f}" for c in _unit(target))
    extra = f", timeout_s = {timeout:g}" if timeout else ""
    return (
        f'[[task]]\nkind = "vehicle"\nstrut = "{strut}"\nside = "{_side_on(strut, node)}"\n'
        f'target = [{t}]\nframe = "H"{extra}\n'
    )


def _hinge(strut: str, node: str, target: F64, axis: F64) -> str:
    t = ", ".join(f"{c:.6f}" for c in _unit(target))
    a = ", ".join(f"{c:.6f}" for c in _unit(axis))
    return (
        f'[[task]]\nkind = "hinge"\nstrut = "{strut}"\nside = "{_side_on(strut, node)}"\n'
        f'target = [{t}]\naxis = [{a}]\nframe = "H"\n'
    )


def _magnet(strut: str, node: str, side: str, h: float) -> str:
    return f'[[task]]\nkind = "magnet"\nstrut = "{strut}"\nside = "{side}"\nheight_m = {h}\n'


SYNC = '[[task]]\nkind = "sync"\n'


def _change(kind: str, strut: str, side: str, node: str | None = None) -> str:
    """A ``connect`` / ``disconnect`` task: the wait for the re-identified topology."""
    extra = f'node = "{node}"\n' if node else ""
    return f'[[task]]\nkind = "{kind}"\nstrut = "{strut}"\nside = "{side}"\n{extra}'


def _top_node() -> str:
    return STRUTS[TOP][0]


def _others_on(
    node: str, moving: str, pos: dict[str, F64], free: dict[str, tuple[str, F64]], opened: str
) -> list[F64]:
    """Directions (unit, W ≈ H) of the connectors on ``node`` other than ``moving``'s: a strut
    held at both ends points at its other node, a free arm (``free``: strut -> (its node, its
    last target)) along its target; ``opened`` is held only on its node in ``free``."""
    out = []
    for name, (lo, up) in STRUTS.items():
        if name == moving or node not in (lo, up):
            continue
        if name in free:
            on, d = free[name]
            if on == node:
                out.append(d)
            continue
        other = up if lo == node else lo
        if other is not None and name != opened:
            out.append(_unit(pos[other] - pos[node]))
    return out


def behaviour_toml(rolls: int = 4, waypoints: int = WAYPOINTS) -> str:
    """The behaviour file's text: configuration plus ``rolls`` rolls of meta-tasks."""
    pos = {k: v.copy() for k, v in NODES.items()}
    lines = [
        "# Generated by `python -m freesn_lab.rolling` (the geometry and the reading of Fig. 18",
        "# are in freesn_lab/rolling.py).  Fig. 18 rolling, four times, on the fig18 scenario.",
        "[behaviour]",
        'name = "rolling"',
        'description = "Fig. 18: the tetrahedron with its apex strut rolls forward one face, '
        'four times"',
        "step_timeout_s = 120.0",
        "",
        "[configuration]",
        'nodes = ["a", "b", "c", "d"]',
        "struts = [",
    ]
    for name, (lo, hi) in STRUTS.items():
        upper = f', upper = "{hi}"' if hi else ""
        lines.append(f'  {{ name = "{name}", lower = "{lo}"{upper} }},')
    lines += ["]", ""]
    out = "\n".join(lines) + "\n"
    top = _top_node()
    up = np.array([0.0, 0.0, 1.0])
    free: dict[str, tuple[str, F64]] = {TOP: (top, up)}  # free arms: strut -> (node, target)

    def vehicle(
        strut: str,
        node: str,
        target: F64,
        at: dict[str, F64],
        opened: str,
        min_deg: float = MIN_SEPARATION_DEG,
    ) -> str:
        """A vehicle task whose target keeps ``min_deg`` clear of the node's other connectors
        (at the plan positions ``at``)."""
        others = _others_on(node, strut, at, free, opened)
        t = clear_target(target, others, min_deg=min_deg)
        free[strut] = (node, t)
        return _vehicle(strut, node, t)

    for k, roll in enumerate(plan(pos, rolls)):
        h1, h2, r, p = roll.h1, roll.h2, roll.rear, roll.apex
        nf = roll.normal
        op = roll.opened
        out += f"# ---- roll {k + 1}: over the edge {h1}-{h2}, {r} rises, {p} comes down\n"
        # 1. open: the rear–apex strut lets go of the apex; the top strut shifts back
        free_side = _side_on(op, p)
        out += _magnet(op, p, free_side, 0.010) + _change("disconnect", op, free_side)
        out += SYNC
        free[op] = (r, _unit(pos[p] - pos[r]))
        # the freed arm leans back (centre of mass behind the hinge while the front comes down)
        arm_dir = _unit(pos[p] - pos[r])
        back = _unit(-abs(arm_dir @ nf) * nf + (arm_dir @ up) * up)
        out += vehicle(op, r, back, pos, op) + SYNC  # (≥ 59° clear as it is)
        # 2. lower the front arm: p about the hinge through waypoints
        u = _unit(pos[h2] - pos[h1])
        ang = _hinge_angle(pos[h1], u, pos[p], roll.p_new)
        for i in range(1, waypoints + 1):
            x = pos[h1] + _rotate(pos[p] - pos[h1], u, ang * i / waypoints)
            for h in (h1, h2):
                out += _hinge(_strut_between(h, p), h, x - pos[h], u)
            # the apex strut stays upright while p is behind the hinge, then leans back
            behind = (x - pos[h1]) @ nf < 0.0
            at = {**pos, p: x}
            out += vehicle(TOP, top, up if behind else -nf + 0.2 * up, at, op)
            out += SYNC
        pos[p] = roll.p_new
        # 3. the top struts shift forward: the apex strut over the front, the free arm
        #    towards the hinge (the least moment the rear must lift; raised clear of the base
        #    struts on its node)
        ang_r = _hinge_angle(pos[h1], u, pos[r], roll.r_new)
        out += vehicle(TOP, top, up + 0.3 * nf, pos, op)
        # (kept low: raised out of the base struts' way the arm pulls its node over the top of
        # the raise; so it turns aside, horizontal, nearly along the hinge)
        if ARM_CLEAR_DEG is None:  # not cleared: see the module docstring
            out += _vehicle(op, r, nf) + SYNC
        else:
            out += vehicle(op, r, nf, pos, op, min_deg=ARM_CLEAR_DEG) + SYNC
        out += vehicle(TOP, top, nf + 0.2 * up, pos, op) + SYNC
        # raise the rear arm: r about the hinge up to the new apex (hinge turns, constant
        # Eq. 26 wheel speeds with x_V normal to the rear face)
        for i in range(1, RAISE_STAGES + 1):
            x = pos[h1] + _rotate(pos[r] - pos[h1], u, ang_r * i / RAISE_STAGES)
            for h in (h1, h2):
                out += _hinge(_strut_between(h, r), h, x - pos[h], u)
            if top == r:
                out += vehicle(TOP, top, nf + 0.2 * up, {**pos, r: x}, op)
            out += SYNC
        # the rear node turned with its face: its free arm's direction turned with it
        on, d = free[op]
        free[op] = (on, _rotate(d, u, ang_r))
        if top == r:
            free[TOP] = (top, _rotate(free[TOP][1], u, ang_r))
        pos[r] = roll.r_new
        # 4. close: the arm points at p' and captures it; the apex strut stands up
        out += _vehicle(op, r, roll.p_new - roll.r_new) + SYNC
        del free[op]
        out += _magnet(op, p, free_side, 0.0)
        out += _change("connect", op, free_side, p) + SYNC
    return out


def expected_advance(rolls: int = 4) -> tuple[float, float]:
    """``(forward, sideways)`` m: the base centroid's travel over ``rolls`` rolls (geometry)."""
    pos = {k: v.copy() for k, v in NODES.items()}
    start = np.mean([pos[n] for n in ("a", "b", "c")], axis=0)
    for roll in plan(pos, rolls):
        pos[roll.apex], pos[roll.rear] = roll.p_new, roll.r_new
    base = [n for n in pos if pos[n][2] < 0.1]
    d = np.mean([pos[n] for n in base], axis=0) - start
    return float(d[0]), float(d[1])


if __name__ == "__main__":
    print(behaviour_toml(), end="")
