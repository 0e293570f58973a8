"""Identification rounds (Fig. 6, second branch) at the message level: who is asked what.

A strut answers every request whose tilt fits with one ``BitStreamStart``, and one bit frame
serves them all; so while it is still sending that frame it is not asked again about the
requests it answered (issue 16: at fig9 x 10 those answers were 70 % of the swarm's datagrams).
Also the link's count of datagrams by type and destination kind.
"""

from __future__ import annotations

import math
import os
from dataclasses import replace

import numpy as np

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_coordinator.identification import Identifier, _rotate_unit
from protocol import messages as pm
from protocol.codec import decode_payload, encode_payload
from protocol.link import Link
from protocol.signing import SwarmKey


def _open(ident: Identifier, now: float, tracks: list[tuple[int, int]]) -> None:
    for node, tid in tracks:
        ident.open(now, node, tid, (0.0, 0.6, 0.8), (1.0, 0.0, 0.0, 0.0))


def _asked(out: list[tuple[pm.ModuleId, pm.Message]], strut: int) -> list[int]:
    """The request ids sent to ``strut`` in one round (every item of every datagram)."""
    rids: list[int] = []
    for dst, msg in out:
        if dst == pm.ModuleId.strut(strut):
            assert isinstance(msg, pm.IdentifyRequest)
            rids += [part.request_id for part in msg.split()]
    return rids


def _answer(ident: Identifier, now: float, strut: int, side: Side, rid: int) -> None:
    # the reference strut's announcement: a 19-bit frame, 3 repeats, 2 bit/s
    ident.answered(now, strut, pm.BitStreamStart(rid, side, 2.0, 19, 0, 3, 0.0))


def test_a_strut_sending_its_frame_is_not_asked_again_until_it_ends() -> None:
    ident = Identifier()
    _open(ident, 0.0, [(1, 0), (1, 1), (2, 0)])
    first = ident.round(0.0, [5, 6])
    rids = _asked(first, 5)
    assert rids == _asked(first, 6) and len(rids) == 3
    assert [d for d, _ in first].count(pm.ModuleId.node(1)) == 1  # nodes: their own tracks
    _answer(ident, 0.2, 5, Side.LOWER, rids[0])
    _answer(ident, 0.2, 5, Side.LOWER, rids[2])
    # strut 5 sends its frame (its reports say ENCODING): asked only what it did not answer
    run = 3 * (19 + 3) / 2.0  # 33 s: three frames of 19 bits and 3 idle bits at 2 bit/s
    out = ident.round(1.0, [5, 6], encoding={5})
    assert _asked(out, 5) == [rids[1]] and _asked(out, 6) == rids
    assert ident.not_reasked == 2
    # asked again one broadcast interval before its frames end (so it restarts as before)
    t = 0.2 + run - ident.broadcast_interval - 0.05
    assert _asked(ident.round(t, [5, 6], encoding={5}), 5) == [rids[1]]
    assert _asked(ident.round(t + 1.0, [5, 6], encoding={5}), 5) == rids
    # a new answer after the end starts a new run
    _answer(ident, t + 1.2, 5, Side.LOWER, rids[0])
    assert _asked(ident.round(t + 2.2, [5, 6], encoding={5}), 5) == rids[1:]


def test_a_strut_that_stopped_or_was_identified_is_asked_everything() -> None:
    ident = Identifier()
    _open(ident, 0.0, [(1, 0), (2, 0)])
    rids = _asked(ident.round(0.0, [5]), 5)
    _answer(ident, 0.1, 5, Side.UPPER, rids[0])
    assert _asked(ident.round(1.0, [5], encoding={5}), 5) == rids[1:]
    # its reports no longer say ENCODING (stopped, restarted): everything, and the run is gone
    assert _asked(ident.round(2.0, [5], encoding=set()), 5) == rids
    assert _asked(ident.round(3.0, [5], encoding={5}), 5) == rids
    _answer(ident, 3.1, 5, Side.UPPER, rids[0])
    ident.stopped(5, Side.UPPER)  # that side was identified (AttachSide, BitStreamStop)
    assert _asked(ident.round(4.0, [5], encoding={5}), 5) == rids


def test_round_order_without_answers_is_chunk_by_chunk() -> None:
    """With nothing answered a round is what it was: each chunk of 33 tracks to every strut,
    then each node its own."""
    ident = Identifier()
    _open(ident, 0.0, [(n, t) for n in range(1, 8) for t in range(6)])  # 42 tracks: 2 chunks
    out = ident.round(0.0, [3, 4])
    dsts = [d for d, _ in out]
    s3, s4 = pm.ModuleId.strut(3), pm.ModuleId.strut(4)
    assert dsts[:4] == [s3, s4, s3, s4]
    assert out[0][1] is out[1][1] and out[2][1] is out[3][1]  # one request object per chunk
    assert [len(m.split()) for _, m in out[:4] if isinstance(m, pm.IdentifyRequest)] == [
        33,
        33,
        9,
        9,
    ]
    assert dsts[4:] == [pm.ModuleId.node(n) for n in range(1, 8)]
    assert ident.datagrams == len(out) == 11


def test_rotate_unit_is_quat_rotate_normalised(rng: np.random.Generator) -> None:
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        v = rng.normal(size=3)
        z = quat.rotate(q, v)
        want = z / np.linalg.norm(z)
        got = _rotate_unit((q[0], q[1], q[2], q[3]), (v[0], v[1], v[2]))
        assert np.allclose(got, want, rtol=0, atol=1e-15)
    rx, ry, rz = _rotate_unit((math.cos(0.5), 0.0, 0.0, math.sin(0.5)), (1.0, 0.0, 0.0))
    assert abs(rx - math.cos(1.0)) < 1e-15 and abs(ry - math.sin(1.0)) < 1e-15 and rz == 0.0


def test_link_counts_datagrams_by_type_and_destination_kind() -> None:
    key = SwarmKey(os.urandom(32), 1)
    link = Link(pm.ModuleId.node(1), key, epoch=7)
    rep = pm.NodeReport(1, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, ())
    addr = ("127.0.0.1", 9)
    link.send(rep, addr, pm.ModuleId.coordinator())
    link.send(rep, addr, pm.ModuleId.strut(3))
    link.send(rep, addr, pm.ModuleId.strut(4))
    link.handle_timer(0.0)  # no heartbeat targets: nothing
    assert len(link.datagrams_to_send(0.0)) == 3
    assert link.stats.as_dict()["sent_by_type"] == {
        "NodeReport>STRUT": 2,
        "NodeReport>COORDINATOR": 1,
    }
    assert sum(link.stats.sent_by_type.values()) == link.stats.sent == 3


def test_split_equals_one_request_per_track_built_by_the_constructor(
    rng: np.random.Generator,
) -> None:
    """``split`` copies slots instead of re-validating: the same requests, bytes and hashes as
    ``dataclasses.replace`` per item, for a request as received."""

    def unit() -> tuple[float, float, float]:
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        return (float(v[0]), float(v[1]), float(v[2]))

    more = tuple(pm.IdentifyItem(k + 2, pm.ModuleId.node(k % 5 + 1), k, unit()) for k in range(32))
    sent = pm.IdentifyRequest(1, pm.ModuleId.node(1), 0, unit(), 0.2, 3, (3, 4), 2.0, 19, more)
    req = decode_payload(sent.TYPE, encode_payload(sent))
    assert isinstance(req, pm.IdentifyRequest)
    first = replace(req, more=())
    want = [first] + [
        replace(first, request_id=i.request_id, node=i.node, track_id=i.track_id, z_est_h=i.z_est_h)
        for i in req.more
    ]
    got = req.split()
    assert got == want and [hash(g) for g in got] == [hash(w) for w in want]
    assert [encode_payload(g) for g in got] == [encode_payload(w) for w in want]
    assert first.split() == [first] and first.split()[0] is first
