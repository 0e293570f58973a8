"""Geometry of the Fig. 18 rolling behaviour: rolls of a strut tetrahedron over a base edge as
library meta-tasks (Sec. V-B), written out as ``freesn_coordinator/behaviours/fig18-rolling.toml``.

One roll over the hinge edge ``(h1, h2)`` with rear base node ``r`` and apex ``p`` (Sec. VII-B,
Fig. 18 (b)-(d), as read here); the *apex strut* stands on ``p`` with one side free:

1. **open**: the strut ``r–p`` lets go of ``p`` (its magnet raised to 10 mm; the "double-arm
   configuration": it and the apex strut are the two free arms); the freed arm leans back;
2. **lower the front arm**: the triangle ``h1 h2 p`` turns about the hinge line until ``p`` lies on
   the table at ``p'``, the mirror image of ``r`` across the hinge (struts ``h1–p`` and ``h2–p``
   driven from ``h1`` and ``h2`` through waypoints on the circle about the hinge — a great-circle
   arc from each end would not keep the triangle's shape); the apex strut leans back with it;
3. **raise the rear arm**: the apex strut shifts forward over ``p'`` and the free arm on ``r``
   towards the hinge, so that the centre of mass is over the new base when ``r`` leaves the
   table; the triangle ``h1 h2 r`` turns about the hinge up to the new apex ``r'``;
4. **close**: the free arm stands up on ``r'`` — the next roll's apex strut — and the apex strut
   points from ``p'`` at ``r'`` and lowers its magnet: the tetrahedron is closed one face further
   on, the edge ``r'–p'`` now made by the old apex strut.

**Stability margin** (:func:`balances`, :class:`Balance`).  With the tetrahedron's nodes and
struts fixed by the geometry, the only masses a roll can move are its two free struts (0.43 kg
each of 4.25 kg).  Landed (``p'`` down, ``r`` still down) the structure is symmetric about the
hinge, so the side the centre of mass falls on is decided by those two alone.  Lowering needs it
behind the hinge, the rear's lift-off in front of it.  The apex strut rides on the front node, so
it lies behind while the front comes down (leaning back) and well in front when the rear lifts
(leaning forward): margins of 10.3–10.6 mm (lowering) and 14.3–14.5 mm (lift-off) in every
roll, ratios of the gravity moments 1.24 and 1.34 (19.7 mm and 1.53 with the free arm
horizontal).  The earlier plan kept one strut as *the* apex strut: from roll 2 on it sat on a
hinge node (lever ≤ l_S), with the other free arm on the rear node (lever ≥ 0.072 m behind),
and no direction of the two gives more than +2.7 mm at lift-off (0.2–0.5 mm as shipped, ratio
1.01): the front turned back about the hinge instead of the rear rising, the swarm's roll-2
failure.  Closing with the apex strut keeps a strut on the apex at every roll.  Every hinge
task carries ``tip_max_deg`` (:data:`TIP_MAX_DEG`): its node should not move, so a node that
tilts more fails the step instead of flipping the structure.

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
32° from the two front struts, and the node's localizer merged them.  So is the free arm's shift
towards the hinge (:data:`ARM_CLEAR_DEG`): horizontal it lay 30° from both base struts of its
node; cleared it rises ≈ 61° and the truth-driven run keeps every pair of connectors on a node
≥ 57° apart.  The apex strut's closing direction is the tetrahedron's own edge, 60° from the
others, and is not cleared.

Run ``python -m freesn_lab.rolling`` to print the behaviour file.  Targets are unit vectors in the
H frame of the node a vehicle sits on, taken as aligned with W (a node's H frame follows its yaw
only, and every hinge here is horizontal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from freesn_agent.spec import SPEC, ModuleSpec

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


#: connectivity as the rolls change it: strut -> [lower node, upper node] (None: free)
Conn = dict[str, list[str | None]]


def initial_conn() -> Conn:
    """The fig18 scenario's connectivity (:data:`STRUTS`) as a mutable :data:`Conn`."""
    return {name: [lo, up] for name, (lo, up) in STRUTS.items()}


@dataclass
class Roll:
    """One roll: hinge nodes, rear node, apex, the strut opened (rear–apex), the apex strut
    (standing on the apex; it closes the tetrahedron onto the risen rear node) and where
    everything goes."""

    h1: str
    h2: str
    rear: str
    apex: str
    opened: str  # the strut rear–apex: lets go of the apex, becomes the next apex strut
    top: str  # the apex strut: on the apex, captures the rear node at r'
    p_new: F64  # apex's landing place p'
    r_new: F64  # rear node's new apex place r'
    normal: F64  # hinge's outward horizontal normal (forward of this roll)


def _strut_between(conn: Conn, x: str, y: str) -> str:
    for name, ends in conn.items():
        if set(ends) == {x, y}:
            return name
    raise KeyError((x, y))


def _side_on(conn: Conn, strut: str, node: str) -> str:
    return "lower" if conn[strut][0] == node else "upper"


def _free_side(conn: Conn, strut: str) -> str:
    return "lower" if conn[strut][0] is None else "upper"


def _apex_strut(conn: Conn, node: str) -> str:
    """The strut held on ``node`` alone (the apex strut)."""
    return next(s for s, ends in conn.items() if node in ends and None in ends)


def _roll_conn(conn: Conn, roll: Roll) -> None:
    """The connectivity after ``roll``: the opened strut off the apex, the apex strut on the
    rear node."""
    conn[roll.opened][0 if _side_on(conn, roll.opened, roll.apex) == "lower" else 1] = None
    conn[roll.top][0 if _free_side(conn, roll.top) == "lower" else 1] = roll.rear


def plan(pos: dict[str, F64], rolls: int = 4) -> list[Roll]:
    """The rolls from positions ``pos`` (m): each over the base edge whose outward normal points
    most along +x (the one just crossed excluded), the ±60° edges taken alternately."""
    pos = {k: v.copy() for k, v in pos.items()}
    conn = initial_conn()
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
        roll = Roll(
            h1, h2, r, apex, _strut_between(conn, r, apex), _apex_strut(conn, apex),
            p_new, r_new, nrm,
        )  # fmt: skip
        out.append(roll)
        _roll_conn(conn, roll)
        pos[apex], pos[r] = p_new, r_new
    return out


#: clearance (deg) of the free arm's shift towards the hinge from its node's base struts
#: (None: not cleared — horizontal towards the hinge, 30° from them, where the node's localizer
#: merges their arrays; cleared it rises ≈ 61°, which costs 5 mm of the lift-off margin)
ARM_CLEAR_DEG: float | None = MIN_SEPARATION_DEG

#: the most a hinge node may tilt during a hinge turn (deg): it should not move at all (the
#: side it holds stays on the table), so more means that side is turning instead of the far
#: one — the step fails rather than flipping the structure
TIP_MAX_DEG = 10.0

#: the stated least stability margin (m) of every roll's two phases in the shipped plan: the
#: centre of mass at least this far on the safe side of the hinge line (:func:`balances`)
MIN_MARGIN = 0.008


@dataclass(frozen=True)
class Balance:
    """Static balance of one phase of a roll about its hinge line (the gravity moments of the
    whole structure, Table I masses; strut centres ``l_S`` from their nodes).

    ``phase``: ``"lower"`` — the front triangle at its lowest waypoint, on the table: the centre
    of mass must stay *behind* the hinge, else the whole structure tips forward over it;
    ``"raise"`` — the rear node at lift-off: the centre of mass must be *in front of* the hinge
    (over the new base), else the front triangle turns back about the hinge instead of the rear
    rising.  ``com_offset`` (m): the centre of mass's horizontal distance from the hinge line
    along the roll's forward normal; ``margin`` (m): that distance on the safe side (> 0 safe);
    ``ratio``: the safe side's gravity moment over the other side's."""

    roll: int
    phase: str
    com_offset: float
    margin: float
    ratio: float


def balance(
    pos: dict[str, F64],
    free: dict[str, tuple[str, F64]],
    hinge: F64,
    normal: F64,
    conn: Conn,
    spec: ModuleSpec = SPEC,
) -> tuple[float, float, float]:
    """``(com_offset, forward, back)``: the centre of mass's signed horizontal distance (m) from
    the hinge line through ``hinge`` along the unit horizontal ``normal``, and the structure's
    gravity moments (kg·m) in front of and behind that line.  Nodes at ``pos``; a strut held at
    both ends (``conn``) at the midpoint of its nodes; a free arm (``free``: strut -> (its node,
    its direction)) ``l_S`` along its direction."""
    reach = EDGE / 2.0
    items = [(spec.node_mass, pos[n]) for n in pos]
    for name, (lo, up) in conn.items():
        if name in free:
            on, d = free[name]
            items.append((spec.strut_mass, pos[on] + reach * _unit(d)))
        elif lo is not None and up is not None:
            items.append((spec.strut_mass, (pos[lo] + pos[up]) / 2.0))
    fwd = back = mass = 0.0
    for m, x in items:
        lever = float((x - hinge) @ normal)
        mass += m
        fwd += m * max(lever, 0.0)
        back += m * max(-lever, 0.0)
    return (fwd - back) / mass, fwd, back


def _check(roll: int, phase: str, moments: tuple[float, float, float]) -> Balance:
    off, fwd, back = moments
    if phase == "lower":
        return Balance(roll, phase, off, -off, back / fwd if fwd > 0 else math.inf)
    return Balance(roll, phase, off, off, fwd / back if back > 0 else math.inf)


def _hinge_angle(h: F64, u: F64, x: F64, y: F64) -> float:
    """Signed angle (rad) about unit ``u`` through ``h`` from point ``x`` to point ``y``."""
    a, b = x - h, y - h
    a, b = a - u * (u @ a), b - u * (u @ b)
    return math.atan2(float(u @ np.cross(a, b)), float(a @ b))


def _vehicle(strut: str, side: str, target: F64) -> str:
    t = ", ".join(f"{c:.6f}" for c in _unit(target))
    return (
        f'[[task]]\nkind = "vehicle"\nstrut = "{strut}"\nside = "{side}"\n'
        f'target = [{t}]\nframe = "H"\n'
    )


def _hinge(strut: str, side: str, target: F64, axis: F64) -> str:
    t = ", ".join(f"{c:.6f}" for c in _unit(target))
    a = ", ".join(f"{c:.6f}" for c in _unit(axis))
    return (
        f'[[task]]\nkind = "hinge"\nstrut = "{strut}"\nside = "{side}"\n'
        f'target = [{t}]\naxis = [{a}]\nframe = "H"\ntip_max_deg = {TIP_MAX_DEG:g}\n'
    )


def _magnet(strut: str, side: str, h: float) -> str:
    return f'[[task]]\nkind = "magnet"\nstrut = "{strut}"\nside = "{side}"\nheight_m = {h}\n'


SYNC = '[[task]]\nkind = "sync"\n'


def _change(kind: str, strut: str, side: str, node: str | None = None) -> str:
    """A ``connect`` / ``disconnect`` task: the wait for the re-identified topology."""
    extra = f'node = "{node}"\n' if node else ""
    return f'[[task]]\nkind = "{kind}"\nstrut = "{strut}"\nside = "{side}"\n{extra}'


def _others_on(
    node: str, moving: str, pos: dict[str, F64], free: dict[str, tuple[str, F64]], conn: Conn
) -> list[F64]:
    """Directions (unit, W ≈ H) of the connectors on ``node`` other than ``moving``'s: a strut
    held at both ends points at its other node, a free arm (``free``: strut -> (its node, its
    last target)) along its target."""
    out = []
    for name, (lo, up) in conn.items():
        if name == moving or node not in (lo, up):
            continue
        if name in free:
            on, d = free[name]
            if on == node:
                out.append(d)
            continue
        other = up if lo == node else lo
        if other is not None:
            out.append(_unit(pos[other] - pos[node]))
    return out


def behaviour_toml(rolls: int = 4, waypoints: int = WAYPOINTS) -> str:
    """The behaviour file's text: configuration plus ``rolls`` rolls of meta-tasks."""
    return _generate(rolls, waypoints)[0]


def balances(rolls: int = 4, waypoints: int = WAYPOINTS) -> list[Balance]:
    """The plan's :class:`Balance` checks, two per roll (``"lower"``, then ``"raise"``)."""
    return _generate(rolls, waypoints)[1]


def _generate(
    rolls: int, waypoints: int, arm_clear_deg: float | None = ARM_CLEAR_DEG
) -> tuple[str, list[Balance]]:
    """The behaviour file's text and the balance of every roll's two phases; ``arm_clear_deg``:
    the clearance of the free arm's shift towards the hinge (None: not cleared)."""
    pos = {k: v.copy() for k, v in NODES.items()}
    conn = initial_conn()
    checks: list[Balance] = []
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
    up = np.array([0.0, 0.0, 1.0])
    # free arms: strut -> (its node, its target)
    free: dict[str, tuple[str, F64]] = {TOP: (STRUTS[TOP][0], up)}

    def vehicle(
        strut: str, node: str, target: F64, at: dict[str, F64], min_deg: float = MIN_SEPARATION_DEG
    ) -> str:
        """A vehicle task whose target keeps ``min_deg`` clear of the node's other connectors
        (at the plan positions ``at``)."""
        t = clear_target(target, _others_on(node, strut, at, free, conn), min_deg)
        free[strut] = (node, t)
        return _vehicle(strut, _side_on(conn, strut, node), t)

    for k, roll in enumerate(plan(pos, rolls)):
        h1, h2, r, p = roll.h1, roll.h2, roll.rear, roll.apex
        nf, op, top = roll.normal, roll.opened, roll.top
        assert free[top][0] == p
        out += f"# ---- roll {k + 1}: over the edge {h1}-{h2}, {r} rises, {p} comes down\n"
        # 1. open: the rear–apex strut lets go of the apex (the apex strut's free magnet, which
        #    closes the roll, is raised too)
        free_side = _side_on(conn, op, p)
        out += _magnet(op, free_side, 0.010)
        if k == 0:
            out += _magnet(top, _free_side(conn, top), 0.010)
        out += _change("disconnect", op, free_side) + SYNC
        conn[op][0 if free_side == "lower" else 1] = None
        free[op] = (r, _unit(pos[p] - pos[r]))
        # the freed arm leans back (centre of mass behind the hinge while the front comes down)
        arm_dir = _unit(pos[p] - pos[r])
        back = _unit(-abs(arm_dir @ nf) * nf + (arm_dir @ up) * up)
        out += vehicle(op, r, back, pos) + SYNC
        # 2. lower the front arm: p about the hinge through waypoints
        u = _unit(pos[h2] - pos[h1])
        ang = _hinge_angle(pos[h1], u, pos[p], roll.p_new)
        lows: list[tuple[float, float, float]] = []
        for i in range(1, waypoints + 1):
            x = pos[h1] + _rotate(pos[p] - pos[h1], u, ang * i / waypoints)
            for h in (h1, h2):
                s = _strut_between(conn, h, p)
                out += _hinge(s, _side_on(conn, s, h), x - pos[h], u)
            # the apex strut stays upright while p is behind the hinge, then leans back
            behind = (x - pos[h1]) @ nf < 0.0
            at = {**pos, p: x}
            out += vehicle(top, p, up if behind else -nf + 0.2 * up, at) + SYNC
            lows.append(balance(at, free, pos[h1], nf, conn))
        checks.append(_check(k + 1, "lower", max(lows)))  # the CoM farthest forward
        pos[p] = roll.p_new
        # 3. the apex strut shifts over the front, the free arm towards the hinge (horizontal is
        #    the least moment the rear must lift, but 30° from the base struts on its node: it
        #    is raised clear of them, ARM_CLEAR_DEG)
        ang_r = _hinge_angle(pos[h1], u, pos[r], roll.r_new)
        out += vehicle(top, p, up + 0.3 * nf, pos)
        if arm_clear_deg is None:
            out += _vehicle(op, _side_on(conn, op, r), nf) + SYNC
            free[op] = (r, nf)
        else:
            out += vehicle(op, r, nf, pos, arm_clear_deg) + SYNC
        out += vehicle(top, p, nf + 0.2 * up, pos) + SYNC
        checks.append(_check(k + 1, "raise", balance(pos, free, pos[h1], nf, conn)))
        # raise the rear arm: r about the hinge up to the new apex (hinge turns, constant
        # Eq. 26 wheel speeds with x_V normal to the rear face)
        for i in range(1, RAISE_STAGES + 1):
            x = pos[h1] + _rotate(pos[r] - pos[h1], u, ang_r * i / RAISE_STAGES)
            for h in (h1, h2):
                s = _strut_between(conn, h, r)
                out += _hinge(s, _side_on(conn, s, h), x - pos[h], u)
            out += SYNC
        # the rear node turned with its face: its free arm's direction turned with it
        free[op] = (r, _rotate(free[op][1], u, ang_r))
        pos[r] = roll.r_new
        # 4. close: the free arm stands up on r' (the next roll's apex strut); the apex strut
        #    points from p' at r' (the tetrahedron's edge, 60° from p's others: not cleared)
        #    and captures it — the tetrahedron one face further on
        out += vehicle(op, r, up, pos) + SYNC
        top_side = _free_side(conn, top)
        out += _vehicle(top, _side_on(conn, top, p), pos[r] - pos[p]) + SYNC
        del free[top]
        out += _magnet(top, top_side, 0.0)
        out += _change("connect", top, top_side, r) + SYNC
        conn[top][0 if top_side == "lower" else 1] = r
    return out, checks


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
