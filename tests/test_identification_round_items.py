"""One identification round builds each open track's ``IdentifyItem`` once and shares it among
every strut's requests: the datagrams are the ones built track by track (equal messages, equal
payload bytes), for struts asked everything and struts left some requests they are answering."""

from __future__ import annotations

import math

import numpy as np

from freesn_agent.ids import Side
from freesn_coordinator.identification import Identifier, Pending
from protocol import messages as pm
from protocol.codec import encode_payload


def _fresh(
    ident: Identifier, by_id: dict[int, Pending], msg: pm.IdentifyRequest
) -> pm.IdentifyRequest:
    """``msg`` rebuilt from the identifier's open tracks, every item constructed anew."""
    parts = [by_id[r] for r in [msg.request_id, *(i.request_id for i in msg.more)]]
    head = parts[0]
    return pm.IdentifyRequest(
        request_id=head.request_id,
        node=pm.ModuleId.node(head.node),
        track_id=head.track_id,
        z_est_h=head.z_est_h,
        tolerance_rad=ident.tolerance_rad,
        sides=int(pm.SideMask.BOTH),
        candidates=(),
        bit_rate_hz=ident.bit_rate,
        frame_bits=ident.frame_bits,
        more=tuple(
            pm.IdentifyItem(p.request_id, pm.ModuleId.node(p.node), p.track_id, p.z_est_h)
            for p in parts[1:]
        ),
    )


def test_round_requests_equal_track_by_track_ones() -> None:
    rng = np.random.default_rng(4)
    ident = Identifier()
    for node in range(1, 31):
        for tid in range(2 + node % 3):
            p = rng.normal(size=3)
            p /= np.linalg.norm(p)
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            ident.open(0.0, node, tid, (p[0], p[1], p[2]), (q[0], q[1], q[2], q[3]))
    by_id = {p.request_id: p for p in ident.pending.values()}
    struts = list(range(1, 41))
    rids = sorted(by_id)
    busy = set(struts[::3])
    for s in busy:  # these struts answer a few requests already (their frames still run)
        for r in rng.choice(rids, 1 + s % 7, replace=False):
            ident.answered(0.0, s, pm.BitStreamStart(int(r), Side.LOWER, 2.0, 19, 1, 3, 0.0))
    out = ident.round(1.0, struts, encoding=busy)
    assert len(ident.pending) > 2 * (1 + pm.MAX_MORE)  # several datagrams per strut
    kinds = {dst.kind for dst, _ in out}
    assert kinds == {pm.ModuleKind.STRUT, pm.ModuleKind.NODE}
    assert ident.not_reasked > 0  # some struts were sent fewer tracks
    for _dst, msg in out:
        assert isinstance(msg, pm.IdentifyRequest)
        want = _fresh(ident, by_id, msg)
        assert msg == want
        assert encode_payload(msg) == encode_payload(want)
    assert math.isclose(ident.tolerance_rad, math.radians(12.0))
