"""The live 3D view (issue 15, item 3): the pure scene builder (geometry, identification state as
colour, the truth overlay), the coordinator snapshot, and — with the ``viz`` extra — the Foxglove
WebSocket served by :mod:`freesn_coordinator.viz`, read by a plain ``websockets`` client with the
Foxglove subprotocol, and ``freesn swarm --viz PORT --realtime`` end to end."""

from __future__ import annotations

import asyncio
import json
import math
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from freesn_agent import quat
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC
from freesn_coordinator.core import CoordinatorCore
from freesn_coordinator.scene import (
    STAGING_Y,
    STATE_COLOURS,
    ConfigurationView,
    IdState,
    NodeState,
    Pose,
    StrutState,
    TruthView,
    build_scene,
    build_truth_scene,
    view_of,
)
from protocol import messages as pm

ROOT = Path(__file__).resolve().parent.parent
L = SPEC.strut_reach
H = SPEC.strut_height


def _q_z(angle: float) -> tuple[float, float, float, float]:
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))


def _two_nodes_one_strut() -> ConfigurationView:
    """Nodes 1 and 2 fused 2·l_S apart along x, strut 5 between them (S z along +x, lower on
    node 1, confirmed; upper on node 2, decoded); strut 6 known but not fused."""
    q_s = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # S z -> +x
    nodes = {
        1: NodeState(True, "OK", Pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), 1),
        2: NodeState(True, "OK", Pose((2 * L, 0.0, 0.0), _q_z(0.3)), 1),
    }
    struts = {
        5: StrutState(
            True,
            "OK",
            Pose((L, 0.0, 0.0), q_s),
            1,
            {Side.LOWER: (1, IdState.CONFIRMED), Side.UPPER: (2, IdState.DECODED)},
        ),
        6: StrutState(False, "UNKNOWN", None, None, {}),
    }
    return ConfigurationView(nodes, struts, (1,))


def test_scene_scalar_quaternion_kernels_equal_freesn_agent_quat(rng: np.random.Generator) -> None:
    from freesn_coordinator.scene import _mul

    qs, ps, vs = quat.random(50, rng), quat.random(50, rng), rng.normal(size=(50, 3))
    for q, p, v in zip(qs, ps, vs, strict=True):
        assert quat.rotate3(q, v) == pytest.approx(tuple(quat.rotate(q, v)), abs=1e-14)
        assert quat.rotate3(tuple(q.tolist()), tuple(v.tolist())) == quat.rotate3(q, v)
        assert _mul(p, q) == pytest.approx(tuple(quat.mul(p, q)), abs=1e-14)


def test_scene_geometry_follows_the_spec_and_the_estimate() -> None:
    ents = {e.id: e for e in build_scene(_two_nodes_one_strut())}
    assert set(ents) == {"node/1", "node/2", "strut/5", "strut/6"}
    n2 = ents["node/2"].spheres[0]
    assert n2.diameter == pytest.approx(2 * SPEC.node_radius)
    assert n2.position == pytest.approx((2 * L, 0.0, 0.0))
    assert ents["node/2"].texts[0].text == "N2"
    s5 = ents["strut/5"]
    cyl = s5.cylinders[0]
    assert cyl.length == pytest.approx(H) and cyl.position == pytest.approx((L, 0.0, 0.0))
    # connection points: the two connector faces, H/2 either side of the centre along z_S (+x),
    # coloured by their identification state
    lo, up = s5.spheres
    assert lo.position == pytest.approx((L - H / 2, 0.0, 0.0), abs=1e-12)
    assert up.position == pytest.approx((L + H / 2, 0.0, 0.0), abs=1e-12)
    assert lo.colour == STATE_COLOURS[IdState.CONFIRMED]
    assert up.colour == STATE_COLOURS[IdState.DECODED]
    assert cyl.colour == STATE_COLOURS[IdState.DECODED]  # the weaker side
    # the faces touch the node surfaces (l_S - H/2 = r_n): node 1 at 0, node 2 at 2 l_S
    assert lo.position[0] == pytest.approx(SPEC.node_radius)
    assert 2 * L - up.position[0] == pytest.approx(SPEC.node_radius)
    # a module that is not fused yet is staged below the configuration
    assert ents["strut/6"].cylinders[0].position[1] == pytest.approx(STAGING_Y)
    assert s5.metadata["lower"] == "CONFIRMED node 1"


def test_truth_scene_overlays_the_estimate_in_the_root_frame() -> None:
    view = _two_nodes_one_strut()
    # the world: the estimate's H_r frame rotated by yaw 0.7 about z and moved
    q_w_h = _q_z(0.7)
    p0 = np.array([0.4, -0.2, 0.06])

    def world(p: Pose) -> Pose:
        pw = quat.rotate(q_w_h, p.position) + p0
        qw = quat.mul(q_w_h, p.q)
        return Pose(tuple(float(x) for x in pw), tuple(float(x) for x in qw))  # type: ignore[arg-type]

    truth = TruthView(
        nodes={n: world(v.pose) for n, v in view.nodes.items() if v.pose},
        q_w_h={1: q_w_h, 2: _q_z(1.0)},
        struts={5: world(view.struts[5].pose)},  # type: ignore[arg-type]
        connections={(5, Side.LOWER): 1, (5, Side.UPPER): 2},
    )
    est = {e.id: e for e in build_scene(view)}
    tru = {e.id: e for e in build_truth_scene(truth, view)}
    assert set(tru) == {"truth/node/1", "truth/node/2", "truth/strut/5"}
    for k in ("node/1", "node/2", "strut/5"):
        for a, b in zip(est[k].spheres[:1], tru[f"truth/{k}"].spheres[:1], strict=True):
            assert a.position == pytest.approx(b.position, abs=1e-12)
    assert tru["truth/strut/5"].cylinders[0].position == pytest.approx((L, 0.0, 0.0), abs=1e-12)
    assert all(s.colour[3] < 0.5 for e in tru.values() for s in e.spheres)  # translucent


def _track(tid: int, strut: int | None = None, side: Side | None = None) -> pm.Track:
    src = pm.IdSource.DECODED if strut is not None else pm.IdSource.NONE
    return pm.Track(tid, (0.0, 0.6, 0.8), 0.9, strut, side, src, False)


def test_view_of_a_core_reports_each_identification_state() -> None:
    core = CoordinatorCore()
    t = 10.0
    for m in (pm.ModuleId.node(1), pm.ModuleId.node(2), pm.ModuleId.strut(5)):
        core.on_message(t, m, pm.Hello("test", 0.5, 0, False), 7)
    q = (1.0, 0.0, 0.0, 0.0)
    # node 1 sees an unknown array: a broadcast is pending for it (searching)
    core.on_message(t, pm.ModuleId.node(1), pm.NodeReport(1, q, (0, 0, 0), 0, (_track(0),)), 7)
    # node 2 sees one too; the round asks strut 5, which answers on its lower side ...
    core.on_message(t, pm.ModuleId.node(2), pm.NodeReport(1, q, (0, 0, 0), 0, (_track(3),)), 7)
    core.tick(t)
    rid = core.identifier.pending[(2, 3)].request_id
    start = pm.BitStreamStart(rid, Side.LOWER, 2.0, 19, 0, 3, 0.0)
    core.on_message(t, pm.ModuleId.strut(5), start, 7)
    # ... and node 2 decoded strut 5's lower connector
    rep = pm.NodeReport(1, q, (0, 0, 0), 0, (_track(3, 5, Side.LOWER),))
    core.on_message(t, pm.ModuleId.node(2), rep, 7)
    v = view_of(core, t)
    assert v.struts[5].sides[Side.LOWER] == (2, IdState.DECODED)
    assert v.struts[5].sides[Side.UPPER] == (None, IdState.UNKNOWN)
    assert [d.state for d in v.nodes[1].detections] == [IdState.SEARCHING]
    # the strut confirms the attachment and is sending its frame for the other side
    flags = int(pm.StrutFlags.LOWER_ATTACHED | pm.StrutFlags.ENCODING)
    srep = pm.StrutReport(
        1, pm.ModuleId.node(2), q, flags, (0.0, 0.0), None, (pm.ModuleId.node(2), None), (0,) * 4
    )
    core.on_message(t + 0.1, pm.ModuleId.strut(5), srep, 7)
    v = view_of(core, t + 0.1)
    assert v.struts[5].sides[Side.LOWER] == (2, IdState.CONFIRMED)
    assert v.struts[5].sides[Side.UPPER] == (None, IdState.SEARCHING)
    assert [d.state for d in v.nodes[2].detections] == [IdState.CONFIRMED]
    assert {h["module"] for h in v.health} == {"node:1", "node:2", "strut:5"}
    # nothing fused yet: every module staged, one entity each
    ents = build_scene(v)
    assert {e.id for e in ents} == {"node/1", "node/2", "strut/5"}
    assert all(e.metadata["fused"] == "False" for e in ents)


# --------------------------------------------------------------------------- with the extra
def _need_viz() -> None:
    for mod in ("foxglove", "websockets", "foxglove_schemas_protobuf", "orjson"):
        pytest.importorskip(mod, reason=f"the 'viz' extra is not installed (no {mod})")


def test_layout_file_is_the_generated_layout() -> None:
    _need_viz()
    from freesn_coordinator.viz import foxglove_layout

    text = (ROOT / "deploy" / "foxglove-layout.json").read_text(encoding="utf-8")
    assert text == foxglove_layout()
    doc = json.loads(text)
    topics = set(doc["content"]["items"][0]["content"]["config"]["topics"])
    assert topics == {"/scene", "/truth/scene"}


async def _scene_frames(
    url: str, want: int, deadline: float, poke: Any = None
) -> tuple[dict[str, Any], list[Any]]:
    """Connect to ``url`` with the Foxglove subprotocol, subscribe to ``/scene``, collect
    ``want`` decoded ``SceneUpdate``s (calling ``poke()`` while waiting); bounded by the
    monotonic ``deadline``."""
    import websockets
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    while True:
        try:
            ws = await websockets.connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=2)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.2)
    async with ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        channels: dict[str, Any] = {}
        info: dict[str, Any] = {}
        out: list[Any] = []
        subscribed = False
        while len(out) < want:
            if time.monotonic() > deadline:
                raise TimeoutError(f"{len(out)} scene updates, channels {sorted(channels)}")
            if poke is not None:
                poke()
            try:
                raw = await asyncio.wait_for(ws.recv(), 0.25)
            except TimeoutError:
                continue
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] == "serverInfo":
                    info = msg
                elif msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
                if "/scene" in channels and not subscribed:
                    sub = {"id": 1, "channelId": channels["/scene"]["id"]}
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                    subscribed = True
                continue
            op, sub_id, _stamp = struct.unpack_from("<BIQ", raw)
            assert op == 1 and sub_id == 1
            upd = SceneUpdate()
            upd.ParseFromString(raw[13:])
            out.append(upd)
        info["channels"] = channels
        return info, out


def test_viz_server_serves_the_scene_to_a_websocket_client() -> None:
    _need_viz()
    from freesn_coordinator.viz import VizServer

    server = VizServer("127.0.0.1", 0)
    try:
        view = _two_nodes_one_strut()

        def poke() -> None:
            server.publisher.publish(view)

        info, ups = asyncio.run(
            _scene_frames(server.url, 1, time.monotonic() + 20.0, poke)  # bounded
        )
    finally:
        server.stop()
    ch = info["channels"]["/scene"]
    assert ch["schemaName"] == "foxglove.SceneUpdate" and ch["encoding"] == "protobuf"
    assert {"/truth/scene", "/tf", "/filters", "/health"} <= set(info["channels"])
    ents = {e.id: e for e in ups[0].entities}
    assert set(ents) == {"node/1", "node/2", "strut/5", "strut/6"}
    s = ents["node/2"].spheres[0]
    assert s.size.x == pytest.approx(2 * SPEC.node_radius)
    assert (s.pose.position.x, s.pose.position.y) == pytest.approx((2 * L, 0.0))
    assert ents["strut/5"].cylinders[0].size.z == pytest.approx(H)
    assert ents["node/1"].frame_id == "fused"
    assert ups[0].deletions[0].type == 1  # ALL: each update replaces the scene


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
def test_swarm_viz_realtime_serves_the_scenario_scene() -> None:
    """``freesn swarm --viz PORT --realtime`` on loopback: a real WebSocket client with the
    Foxglove subprotocol gets the scene channel and updates whose entities are fig9's modules."""
    _need_viz()
    from freesn_sim.scenario import load_scenario

    sc = load_scenario("fig9")
    want = {f"node/{n.id}" for n in sc.nodes} | {f"strut/{s.id}" for s in sc.struts}
    port = _free_port()
    cmd = [sys.executable, "-m", "freesn_agent.cli", "swarm", "--scenario", "fig9", "--seed", "1"]
    cmd += ["--viz", str(port), "--realtime", "--duration", "8", "--json"]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT
    )
    try:

        async def until_all_modules() -> tuple[dict[str, Any], set[str], Any]:
            deadline = time.monotonic() + 120.0
            while True:
                info, ups = await _scene_frames(f"ws://127.0.0.1:{port}", 1, deadline)
                ids = {e.id for e in ups[0].entities}
                if ids == want or time.monotonic() > deadline:
                    return info, ids, ups[0]

        info, ids, upd = asyncio.run(until_all_modules())
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert info["channels"]["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert ids == want, (ids, err[-2000:])
    nodes = [e for e in upd.entities if e.id.startswith("node/")]
    assert all(e.spheres[0].size.x == pytest.approx(2 * SPEC.node_radius) for e in nodes)
    assert f"live 3D view on ws://127.0.0.1:{port}" in err
    assert proc.returncode in (0, 1), err[-2000:]  # 1: not identified within 8 s, still fine
    assert json.loads(out)["modules"] == len(want)
