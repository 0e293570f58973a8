"""Liveness judged on the arrivals read (issue 16): a coordinator behind its socket by ``lag``
s times nobody out whose datagrams wait unread (registry, core tick, link), and a module that
really went silent is still declared dead ``timeout`` after its last datagram on that clock."""

from __future__ import annotations

from freesn_coordinator.core import CoordinatorCore
from freesn_coordinator.registry import Registry
from protocol import messages as pm
from protocol.examples import TEST_KEY
from protocol.link import Link, PeerDown


def test_registry_judges_silence_on_the_socket_clock() -> None:
    r = Registry(timeout=1.5)
    a, b = pm.ModuleId.node(1), pm.ModuleId.strut(2)
    r.seen(0.0, a)
    r.seen(0.0, b)
    r.seen(2.0, b)
    # at 3.0 the coordinator is 1.0 s behind: arrivals up to 2.0 have been read; a's last
    # datagram (0.0) is 2.0 s old on that clock -> dead; b's (2.0) is fresh
    assert r.expire(3.0, lag=1.0) == [a]
    r.seen(3.1, a)
    # 2.5 s behind at 5.5: nothing read after 3.0 yet, so nobody is silent for 1.5 s
    assert r.expire(5.5, lag=2.5) == []
    # without the lag both would have died at 5.5
    assert sorted(r.expire(5.5)) == [a, b]
    assert r.modules[a].deaths == 2 and r.modules[b].deaths == 1


def test_a_negative_lag_is_no_lag() -> None:
    r = Registry(timeout=1.0)
    r.seen(0.0, pm.ModuleId.node(1))
    assert r.expire(0.9, lag=-5.0) == []
    assert r.expire(1.1, lag=-5.0) == [pm.ModuleId.node(1)]


def _heartbeat_from(peer: Link, me: Link, now: float) -> list[object]:
    hb = pm.Heartbeat(now, pm.Health(pm.HealthStatus.OK))
    peer.send(hb, ("me", 1), me.me)
    out: list[object] = []
    for data, _ in peer.datagrams_to_send(now):
        out += me.receive_datagram(data, ("peer", 1), now)
    return out


def test_core_tick_keeps_modules_whose_datagrams_wait() -> None:
    core = CoordinatorCore()
    for k in range(1, 4):
        core.on_message(0.0, pm.ModuleId.node(k), pm.Heartbeat(0.0, pm.Health(pm.HealthStatus.OK)))
    core.tick(0.05)
    # the loop stalled 3 s (a starved process); its socket holds 3 s of datagrams
    core.tick(3.05, lag=3.0)
    assert all(e.alive for e in core.registry.modules.values())
    assert not any("down" in text for _, text in core.events)
    # the backlog read: node 1 and 2 spoke during the stall, node 3 did not
    core.on_message(3.2, pm.ModuleId.node(1), pm.Heartbeat(2.9, pm.Health(pm.HealthStatus.OK)))
    core.on_message(3.2, pm.ModuleId.node(2), pm.Heartbeat(2.9, pm.Health(pm.HealthStatus.OK)))
    core.tick(3.25, lag=0.1)  # caught up to 3.15: node 3 silent since 0.0
    assert [m for m, e in core.registry.modules.items() if not e.alive] == [pm.ModuleId.node(3)]
    # a tick long after, with no lag: the plain timeout (what the sans-IO tests rely on)
    core.tick(10.0)
    assert not any(e.alive for e in core.registry.modules.values())


def test_link_peer_timeout_waits_for_the_arrivals_read() -> None:
    me = Link(pm.ModuleId.coordinator(), TEST_KEY, 1, now=0.0)
    peer = Link(pm.ModuleId.node(4), TEST_KEY, 1, now=0.0)
    _heartbeat_from(peer, me, 0.0)
    assert me.peer(peer.me) is not None and me.peer(peer.me).alive  # type: ignore[union-attr]
    me.receive_lag = 2.0  # 2 s behind its socket
    assert me.handle_timer(3.0) == []  # 3.0 - 2.0 = 1.0 < 1.5: not silent on that clock
    nxt = me.next_timer()
    assert nxt is not None and nxt > 3.0  # re-armed ahead, not at now (no busy timer)
    me.receive_lag = 0.0
    events = me.handle_timer(3.0)
    assert [type(e) for e in events] == [PeerDown]
