"""Geometry of the Fig. 17 self-reconfiguration: the start configuration (scenario ``fig17``) and
the behaviour ``fig17-reconfigure`` (library meta-tasks, Sec. V-B), written out as
``freesn_sim/scenarios/fig17.toml`` and ``freesn_coordinator/behaviours/fig17-reconfigure.toml``.

Sec. VII-A gives the counts and the story, not the geometry: seven struts and four nodes are
assembled by hand and identified; "the modules converge towards the center, completing two
connections and one disconnection to form the three-legged vehicle configuration"; the vehicle
"stands up and then moves forward using the wheels".  Read here (an assumption, stated so that it
can be replaced when the figure's geometry is known):

* **start** (Fig. 17 (a)–(c)): everything on the table — nodes ``a b c`` a triangle of edge
  ``a_e = 2 l_S`` (struts ``s1 a→b``, ``s3 c→a``), node ``d`` beyond the edge ``b–c`` (struts
  ``s5 b→d``, ``s6 c→d``); strut ``s2`` on ``b``, free, 12° above the line ``b–c`` (its end
  41 mm off ``c``); strut ``s4`` on ``a``, free, raised 30° from the vertical towards the edge
  ``b–c``;
  strut ``s7``, the mast, on ``d``, 25° from upright forward (+x): a strut standing exactly
  upright has its spin about its own axis unobservable (gravity and its array direction both lie
  along it), so with raw accelerometers (the paper's Eq. 12 correction) its estimate started
  146° off in spin and its first lean ran away; tilted, gravity fixes the spin at rest;
* **connection 1** (d): the two free ends lift their magnets (10 mm), ``s2`` swings down to
  point at ``c`` and lowers them (the attraction pulls it on);
* **stand up** (e)–(f): the mast ``s7`` leans forward over ``d``, the free ``s4`` leans towards
  the edge ``b–c`` only as far as keeps it 65° from the legs ``s1``, ``s3`` on ``a`` (the node's
  localizer separates arrays ≥ 55° apart, Sec. III-B: lying horizontal, 30° from both, it let
  the legs' heading estimates drift and the stand-up overshoot), and the triangle ``a b c`` turns
  about the edge ``b–c`` (hinge turns of ``s1`` on ``b`` and ``s3`` on ``c``) until ``a`` stands
  over ``b c d`` — the tetrahedron's three legs ``s1 s3 s4`` meet at ``a``;
* **connection 2** (g): the free ``s4`` points at ``d`` and captures it;
* **disconnection**: the mast ``s7`` lays itself down ahead of ``d`` and lets go, so that the
  feet ``b c d`` carry only the vehicle's own struts — the *three-legged vehicle*: body node
  ``a`` on the legs ``s1 s3 s4``, feet ``b c d`` braced by ``s2 s5 s6``;
* **drive** (h)–(i): the feet roll on the table as its wheels: every vehicle on a foot (nine)
  turns its strut about the rolling axis ``−y`` relative to the foot by ``D / r_n`` (a hinge
  task by angle: heading normal to the axis, constant Eq. 26 wheel speeds), so the struts
  translate and the vehicle moves ``D`` forward (+x).  ``D`` = 0.30 m; the vehicle's own centre
  of mass moves the same, the whole world's less (the mast stays behind).

Run ``python -m freesn_lab.reconfiguring scenario|behaviour`` to print the files.
"""

from __future__ import annotations

import math
import sys

import numpy as np
from numpy.typing import NDArray

from freesn_agent.spec import SPEC

from .rolling import EDGE, MIN_SEPARATION_DEG, SYNC, _change, _hinge_angle, _unit

F64 = NDArray[np.float64]

R_N = 0.06  # m, node centre height on the table (r_n, Table I)
DRIVE_M = 0.30  # m, forward travel of the drive
DRIVE_RATE_DEG_S = 14.0  # hinge rate of the nine foot vehicles while driving
NODE_IDS = {"a": 1, "b": 2, "c": 3, "d": 4}
NODES = {
    "a": np.array([-EDGE * math.sqrt(3) / 2, 0.0, R_N]),
    "b": np.array([0.0, -EDGE / 2, R_N]),
    "c": np.array([0.0, EDGE / 2, R_N]),
    "d": np.array([EDGE * math.sqrt(3) / 2, 0.0, R_N]),
}
#: strut name -> (id, lower node, upper node or None) in the start configuration
STRUTS: dict[str, tuple[int, str, str | None]] = {
    "s1": (1, "a", "b"),
    "s2": (2, "b", None),  # free end on c, magnets lifted
    "s3": (3, "c", "a"),
    "s4": (4, "a", None),
    "s5": (5, "b", "d"),
    "s6": (6, "c", "d"),
    "s7": (7, "d", None),  # the mast
}
LIFTED = 0.010  # m, magnet height of a free end on its way to a node (above the 5 mm capture)
S2_TILT_DEG = 12.0  # s2 starts this far above the line b–c (its free end 41 mm off c)
MAST_TILT_DEG = 25.0  # s7 starts this far from upright, towards +x (its spin observable)


def _side_on(strut: str, node: str) -> str:
    _, lo, up = STRUTS[strut]
    if lo == node:
        return "lower"
    if up == node or strut in ("s2", "s4"):  # the free ends that connect
        return "upper"
    raise KeyError((strut, node))


def _vec(v: F64) -> str:
    return ", ".join(f"{c:.6f}" for c in _unit(v))


def _vehicle(strut: str, node: str, target: F64) -> str:
    return (
        f'[[task]]\nkind = "vehicle"\nstrut = "{strut}"\nside = "{_side_on(strut, node)}"\n'
        f'target = [{_vec(target)}]\nframe = "H"\n'
    )


def _hinge(strut: str, node: str, axis: F64, target: F64 | None = None,
           angle_deg: float | None = None, rate_deg_s: float | None = None) -> str:  # fmt: skip
    out = f'[[task]]\nkind = "hinge"\nstrut = "{strut}"\nside = "{_side_on(strut, node)}"\n'
    out += f"axis = [{_vec(axis)}]\n"
    if target is not None:
        out += f"target = [{_vec(target)}]\n"
    else:
        out += f"angle_deg = {angle_deg:.4f}\n"
    if rate_deg_s is not None:
        out += f"rate_deg_s = {rate_deg_s:g}\n"
    return out + 'frame = "H"\n'


def lowest_clear(
    toward: F64, up: F64, others: list[F64], min_deg: float = MIN_SEPARATION_DEG
) -> F64:
    """``(3,)`` unit: the direction of the plane spanned by unit ``toward`` and ``up`` (normal
    to each other) that rises least above ``toward`` while keeping ``min_deg`` from every unit
    vector of ``others`` (searched in 0.05° steps of elevation up to ``up``)."""
    c = math.cos(math.radians(min_deg))
    o = np.array(others)
    for e in np.radians(np.arange(0.0, 90.0001, 0.05)):
        v = math.cos(e) * toward + math.sin(e) * up
        if float((o @ v).max()) <= c:
            return _unit(v)
    raise ValueError(f"no direction between {toward} and {up} {min_deg} deg clear of {others}")


def _magnet(strut: str, side: str, h: float) -> str:
    return f'[[task]]\nkind = "magnet"\nstrut = "{strut}"\nside = "{side}"\nheight_m = {h}\n'


def scenario_toml() -> str:
    """The ``fig17`` scenario's text (the start configuration above)."""
    out = [
        'name = "fig17"',
        'description = "Fig. 17 self-reconfiguration start: seven struts and four nodes laid on '
        'the table by hand"',
        'reference = "Sec. VII-A, Fig. 17(a)-(c)"',
        'notes = """',
        "Generated by `python -m freesn_lab.reconfiguring scenario` (the reading of Fig. 17 is in",
        "freesn_lab/reconfiguring.py).  Nodes 1-3 (a, b, c) a triangle of edge 2 l_S = 0.197 m,",
        "node 4 (d) beyond its edge 2-3, all resting on the table; struts 1 (1->2), 3 (3->1),",
        "5 (2->4), 6 (3->4) lie flat; strut 2 on node 2 is free, 12 deg above the line 2-3 (its",
        "end 41 mm off node 3); strut 4 on node 1 is free, 30 deg from upright towards the edge",
        "2-3; strut 7 stands on node 4, 25 deg from upright towards +x.  The behaviour",
        "`fig17-reconfigure` connects strut 2 to node 3, stands node 1 up over 2-3-4, connects",
        'strut 4 to node 4, lets strut 7 go and drives the vehicle 0.3 m along +x."""',
        "",
    ]
    for n, p in NODES.items():
        xyz = ", ".join(repr(float(c)) for c in p)
        out += ["[[nodes]]", f"id = {NODE_IDS[n]}", f"position = [{xyz}]", "fixed = true", ""]
    for _, (sid, _, _) in STRUTS.items():
        out += ["[[struts]]", f"id = {sid}"]
    out.append("")
    up12 = np.array([0.0, math.cos(math.radians(S2_TILT_DEG)), math.sin(math.radians(S2_TILT_DEG))])
    free_dir = {"s2": up12, "s4": np.array([0.5, 0.0, 0.866]),
                "s7": np.array([math.sin(math.radians(MAST_TILT_DEG)), 0.0,
                                math.cos(math.radians(MAST_TILT_DEG))])}  # fmt: skip
    for name, (sid, lo, up) in STRUTS.items():
        out += ["[[connections]]", f"strut = {sid}", 'side = "lower"', f"node = {NODE_IDS[lo]}"]
        if up is None:
            out.append(f"p_n = [{_vec(free_dir[name])}]")
        else:
            out += ["[[connections]]", f"strut = {sid}", 'side = "upper"', f"node = {NODE_IDS[up]}"]
        out.append("")
    return "\n".join(out)


def behaviour_toml(drive_m: float = DRIVE_M) -> str:
    """The ``fig17-reconfigure`` behaviour's text."""
    pos = {k: v.copy() for k, v in NODES.items()}
    up = np.array([0.0, 0.0, 1.0])
    nf = np.array([1.0, 0.0, 0.0])  # forward: the hinge b–c's outward normal, towards d
    lines = [
        "# Generated by `python -m freesn_lab.reconfiguring behaviour` (the reading of Fig. 17 is",
        "# in freesn_lab/reconfiguring.py).  Fig. 17 self-reconfiguration on the fig17 scenario.",
        "[behaviour]",
        'name = "reconfigure"',
        'description = "Fig. 17: two connections and one disconnection into the three-legged '
        'vehicle, which stands up and drives forward"',
        "step_timeout_s = 120.0",
        'front = ["d"]  # leads when it drives (+x): picks the mapping (library.toward)',
        "",
        "[configuration]",
        'nodes = ["a", "b", "c", "d"]',
        "struts = [",
    ]
    for name, (_, lo, hi) in STRUTS.items():
        upper = f', upper = "{hi}"' if hi else ""
        lines.append(f'  {{ name = "{name}", lower = "{lo}"{upper} }},')
    lines += ["]", ""]
    out = "\n".join(lines) + "\n"
    # connection 1: the free ends lift their magnets, s2 swings down onto c and lets them down
    out += "# ---- connection 1: s2 onto c\n"
    out += _magnet("s2", "upper", LIFTED) + _magnet("s4", "upper", LIFTED) + SYNC
    out += _vehicle("s2", "b", pos["c"] - pos["b"]) + SYNC
    out += _magnet("s2", "upper", 0.0) + _change("connect", "s2", "upper", "c") + SYNC
    # stand up: the mast leans forward, the arm leans towards the hinge, a turns over b-c
    out += "# ---- stand up: a turns about b-c over b c d\n"
    out += _vehicle("s7", "d", up + 0.3 * nf)
    # the arm leans towards the hinge (less moment about it) only as far as node a's localizer
    # still tells it from the legs s1, s3 (Sec. III-B: arrays >= 55 deg apart; MIN_SEPARATION_DEG
    # leaves room for control error).  Horizontal (nf) it sat 30 deg from both: s1's estimate
    # (from a's localizer) drifted 0.9 -> 4.3 deg while s1 lay still, the hinge turn overshot
    # on it (a 6 mm past the apex) and s4's end came to 7.8 mm of d, at the 8 mm capture limit.
    legs = [_unit(pos["b"] - pos["a"]), _unit(pos["c"] - pos["a"])]
    out += _vehicle("s4", "a", lowest_clear(nf, up, legs)) + SYNC
    out += _vehicle("s7", "d", nf + 0.2 * up) + SYNC
    u = _unit(pos["c"] - pos["b"])
    tri = (pos["b"] + pos["c"] + pos["d"]) / 3
    a_new = tri + np.array([0.0, 0.0, EDGE * math.sqrt(2.0 / 3.0)])
    assert abs(_hinge_angle(pos["b"], u, pos["a"], a_new)) > 1.0
    out += _hinge("s1", "b", u, a_new - pos["b"]) + _hinge("s3", "c", u, a_new - pos["c"]) + SYNC
    pos["a"] = a_new
    # connection 2: the free s4 points at d and captures it
    out += "# ---- connection 2: s4 onto d\n"
    out += _vehicle("s4", "a", pos["d"] - pos["a"]) + SYNC
    out += _magnet("s4", "upper", 0.0) + _change("connect", "s4", "upper", "d") + SYNC
    # disconnection: the mast lies down ahead of d and lets go
    out += "# ---- disconnection: s7 lies down and lets go of d\n"
    out += _vehicle("s7", "d", nf - 0.12 * up) + SYNC
    out += _magnet("s7", "lower", 0.010) + _change("disconnect", "s7", "lower") + SYNC
    # drive: the nine vehicles on the feet roll them about -y (strut w.r.t. foot: -ω ŷ)
    out += f"# ---- drive {drive_m:g} m forward on the feet b c d\n"
    angle = math.degrees(drive_m / SPEC.node_radius)
    axis = np.array([0.0, -1.0, 0.0])
    for foot in ("b", "c", "d"):
        for name, (_, lo, hi) in STRUTS.items():
            ends = {lo, hi, {"s2": "c", "s4": "d"}.get(name)}
            if foot in ends and name != "s7":
                out += _hinge(name, foot, axis, angle_deg=angle, rate_deg_s=DRIVE_RATE_DEG_S)
    out += SYNC
    out += '[[task]]\nkind = "wait"\nseconds = 2.0\n'
    return out


def expected_edges_final() -> list[tuple[int, int | None, int | None]]:
    """``(strut, lower, upper)`` of the three-legged vehicle (ids), with the mast let go."""
    ends = {"s2": "c", "s4": "d"}
    out: list[tuple[int, int | None, int | None]] = []
    for name, (sid, lo, up) in STRUTS.items():
        if name == "s7":
            out.append((sid, None, None))
            continue
        hi = up or ends[name]
        out.append((sid, NODE_IDS[lo], NODE_IDS[hi]))
    return sorted(out)


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "behaviour"
    print(scenario_toml() if what == "scenario" else behaviour_toml(), end="")
