"""A strut answers an aggregated IdentifyRequest (protocol 1.1, ``more``) exactly as it answers
the same tracks sent one by one (``IdentifyRequest.split``, each checked with
:meth:`StrutCore.fits`): same sides, same request ids, same order, same BitStreamStarts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent.frames import vehicle_matrix
from freesn_agent.ids import Side
from freesn_agent.strut import StrutCore
from protocol import messages as pm

G = 9.80665
COORD = pm.ModuleId.coordinator()


def _strut(z: np.ndarray, sid: int = 42) -> StrutCore:
    c = StrutCore(sid)
    R_w_s = vehicle_matrix(z / np.linalg.norm(z), np.array(0.4))
    c.on_imu(0.0, R_w_s.T @ np.array([0.0, 0.0, G]), np.zeros(3))
    return c


def _unit(rng: np.random.Generator, near: np.ndarray | None = None) -> tuple[float, float, float]:
    v = rng.normal(size=3) if near is None else near + rng.normal(scale=0.15, size=3)
    v = v / np.linalg.norm(v)
    return (float(v[0]), float(v[1]), float(v[2]))


def _request(rng: np.random.Generator, z: np.ndarray, n: int, sides: int) -> pm.IdentifyRequest:
    """``n`` tracks, about half of them near ``±z`` (a fit for one side or the other)."""
    zs = []
    for _ in range(n):
        u = rng.random()
        zs.append(_unit(rng, z if u < 0.25 else -z if u < 0.5 else None))
    more = tuple(
        pm.IdentifyItem(100 + k, pm.ModuleId.node(1 + k % 5), k, zs[k]) for k in range(1, n)
    )
    return pm.IdentifyRequest(
        100, pm.ModuleId.node(1), 0, zs[0], math.radians(12.0), sides, (), 2.0, 0, more
    )


def _one_by_one(c: StrutCore, req: pm.IdentifyRequest) -> list[tuple[int, Side]]:
    """The reference: every part of ``req.split()``, every allowed side not attached, fits()."""
    out = []
    for part in req.split():
        for side in Side:
            allowed = part.sides & (1 << int(side)) and c.sides[side].node is None
            if allowed and c.fits(part, side):
                out.append((part.request_id, side))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_aggregated_request_answers_as_one_by_one(seed: int) -> None:
    rng = np.random.default_rng(seed)
    z = np.array(_unit(rng))
    for sides in (1, 2, 3):
        c = _strut(z)
        if seed % 3 == 1:  # the lower side attached: only the upper may answer
            c.sides[Side.LOWER].node = pm.ModuleId.node(9)
        if seed % 3 == 2:  # the upper magnets lifted beyond capture: it fits nothing
            c.sides[Side.UPPER].height_est = 5e-3
        req = _request(rng, z, 1 + pm.MAX_MORE, sides)
        want = _one_by_one(c, req)
        c.on_message(1.0, COORD, req)
        got = [(rid, side) for _t, rid, side in c.answered]
        assert got == want
        starts = [m for _, m in c.drain() if isinstance(m, pm.BitStreamStart)]
        assert [(m.request_id, m.side) for m in starts] == want
        for side in Side:  # the side's frame runs for the last request it answered
            last = [rid for rid, sd in want if sd is side]
            st = c.sides[side]
            assert (st.encoder is not None) == bool(last)
            if last:
                assert st.request_id == last[-1]
    assert any(_one_by_one(_strut(z), _request(rng, z, 33, 3)) for _ in range(3))


def test_candidates_and_no_tilt() -> None:
    rng = np.random.default_rng(7)
    z = np.array([0.0, 0.0, 1.0])
    c = _strut(z, sid=5)
    req = _request(rng, z, 10, 3)
    other = pm.IdentifyRequest(
        1, pm.ModuleId.node(1), 0, (0.0, 0.0, 1.0), 0.2, 3, (6, 7), 2.0, 0, req.more
    )
    c.on_message(0.0, COORD, other)  # this strut is not a candidate
    assert c.answered == [] and c.drain() == []
    blind = StrutCore(5)  # no accelerometer sample yet: no tilt, no answer
    blind.on_message(0.0, COORD, req)
    assert blind.answered == []
