"""Recording and replay in MCAP (issue 15, item 4): every message type survives its JSON record;
the recorder's channels, schemas and counts read back with the ``mcap`` reader; ``freesn replay``
re-runs a fresh core from the recorded inputs alone and reproduces the recorded estimates (a
scripted core here; ``fig9`` as a fake swarm in the slow test); bad input is one line, status 2."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from freesn_agent.cli import main
from freesn_agent.ids import Side
from freesn_coordinator.core import CoordinatorCore
from freesn_coordinator.record import class_schema, datagram_schema, message_from_json
from protocol import messages as pm
from protocol.examples import EXAMPLES
from protocol.link import Received

EXTRA = ("foxglove", "mcap", "orjson")


def _need_viz() -> None:
    for mod in EXTRA:
        pytest.importorskip(mod, reason=f"the 'viz' extra is not installed (no {mod})")


def _messages() -> list[pm.Message]:
    out = [ex.message for ex in EXAMPLES]
    out += [
        pm.Hello("freesn-agent 0.1", 0.5, int(pm.Capability.FUSION), True),
        pm.BitStreamStart(7, Side.UPPER, 2.0, 15, 0x1234, 0, 0.25),
        pm.BitStreamStop(7, None, pm.StopReason.IDENTIFIED),
        pm.AttachSide(3, Side.LOWER, pm.ModuleId.node(2), 4, True),
        pm.StatusQuery(9),
    ]
    return out


def test_every_message_round_trips_through_its_json_record() -> None:
    _need_viz()
    import orjson

    from freesn_coordinator.record import to_json

    for m in _messages():
        d = json.loads(orjson.dumps(to_json(m)))
        assert set(d) == set(class_schema(type(m))["properties"])
        back = message_from_json(type(m).__name__, d)
        assert back == m and type(back) is type(m)
    for cls in pm.MESSAGE_TYPES.values():  # a schema for every type, with its field names
        props = datagram_schema(cls)["properties"]["msg"]["properties"]
        assert list(props) == [f.name for f in cls.WIRE_FIELDS]
        json.dumps(datagram_schema(cls))


def _scripted_run(rec: Any) -> dict[str, Any]:
    """Nodes 1 and 2 and strut 5 (lower on node 1, upper on node 2, both decoded) for 3 s at
    20 Hz, reports every 0.1 s with slowly turning orientations: the core fuses."""
    core = CoordinatorCore()
    svc = SimpleNamespace(core=core, observers=[], tick_hz=20.0)
    rec.attach(svc)
    counter = {1: 0, 2: 0, 5: 0}

    def rx(t: float, m: pm.ModuleId, msg: pm.Message) -> None:
        counter[m.num] += 1
        ev = Received(m, ("127.0.0.1", 40000 + m.num), msg, 7, counter[m.num], core.me)
        for o in svc.observers:
            o.received(t, ev)
        core.on_message(t, m, msg, 7)
        core.drain()

    n1, n2, s5 = pm.ModuleId.node(1), pm.ModuleId.node(2), pm.ModuleId.strut(5)
    for m in (n1, n2, s5):
        rx(0.0, m, pm.Hello("test", 0.5, 0, False))
    for k in range(60):
        t = 0.05 * k
        if k % 2 == 0:
            a = 0.01 * k
            q = (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))
            for node, side in ((n1, Side.LOWER), (n2, Side.UPPER)):
                p_n = (1.0, 0.0, 0.0) if node is n1 else (-1.0, 0.0, 0.0)
                tr = pm.Track(0, p_n, 0.9, 5, side, pm.IdSource.DECODED, False)
                rx(t, node, pm.NodeReport(k, q, (0.0, 0.0, 0.0), 0, (tr,)))
            q_s = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)
            att = (n1, n2)
            rx(t, s5, pm.StrutReport(k, n1, q_s, 3, (0.0, 0.0), 0.0, att, (0.0,) * 4))
        core.tick(t)
        for o in svc.observers:
            o.ticked(t)
        core.drain()
    rec.close()
    return {"fusion_runs": core.fusion_runs, "poses": core.poses()}


def test_recorder_channels_and_replay_of_a_scripted_core(tmp_path: Path, capsys: Any) -> None:
    _need_viz()
    from freesn_coordinator.record import Recorder, channel_counts

    path = tmp_path / "scripted.mcap"
    ran = _scripted_run(Recorder(str(path), meta={"source": "test"}, scene=True))
    assert ran["fusion_runs"] >= 5 and len(ran["poses"]) == 3
    counts = channel_counts(str(path))
    assert counts["/coordinator/rx/Hello"] == 3
    assert (
        counts["/coordinator/rx/NodeReport"] == 60 and counts["/coordinator/rx/StrutReport"] == 30
    )
    assert counts["/coordinator/tick"] == 60
    for t in ("/coordinator/topology", "/coordinator/poses"):
        assert counts[t] == ran["fusion_runs"], t
    for t in ("/scene", "/tf", "/health"):  # the live view's channels: every 4th fusion
        assert counts[t] == (ran["fusion_runs"] + 3) // 4, t
    assert "/truth" not in counts  # no truth outside the simulator
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    encodings = {ch.topic: ch.message_encoding for ch in summary.channels.values()}
    assert encodings["/coordinator/rx/NodeReport"] == "json"
    assert encodings["/scene"] == "protobuf"
    schemas = {s.name: s.encoding for s in summary.schemas.values()}
    assert schemas["freesn.ReceivedNodeReport"] == "jsonschema"

    rc = main(["replay", str(path), "--json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0 and res["agrees"] is True
    assert res["estimates_compared"] == res["estimates_recorded"] == ran["fusion_runs"]
    assert res["topology_mismatches"] == 0 and res["max_position_diff_m"] == 0.0
    assert res["datagrams"] == 93 and res["ticks"] == 60 and "truth" not in res


def test_replay_detects_a_tampered_estimate(tmp_path: Path) -> None:
    _need_viz()
    from freesn_coordinator.record import Recorder
    from freesn_coordinator.replay_cli import agrees, read, replay

    path = tmp_path / "scripted.mcap"
    _scripted_run(Recorder(str(path)))
    rec = read(str(path))
    seq = max(rec.poses)
    rec.poses[seq]["poses"][0]["position"][0] += 2e-6
    rec.topology[min(rec.topology)]["edges"][0]["upper"] = None
    res = replay(rec)
    assert res["topology_mismatches"] == 1 and res["first_mismatch_seq"] == min(rec.topology)
    assert res["max_position_diff_m"] == pytest.approx(2e-6, rel=1e-6)
    assert not agrees(res, 1e-6) and agrees(dict(res, topology_mismatches=0), 1e-5)


def test_bad_recordings_and_a_missing_extra_are_one_line_status_2(
    tmp_path: Path, capsys: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    bad = tmp_path / "not.mcap"
    bad.write_bytes(b"this is not an MCAP file")
    for path in (bad, tmp_path / "missing.mcap"):
        assert main(["replay", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("freesn: error:") and str(path) in err[0]
    # without the extra: the recorder names it
    monkeypatch.setitem(sys.modules, "foxglove", None)
    from freesn_agent.errors import ConfigError
    from freesn_coordinator.record import Recorder

    with pytest.raises(ConfigError, match=r"'viz' extra .*freesn\[viz\]"):
        Recorder(str(tmp_path / "x.mcap"))


@pytest.mark.slow
def test_fig9_recording_channels_counts_and_exact_replay(tmp_path: Path, capsys: Any) -> None:
    """``freesn swarm --record`` of fig9: the channels and counts below; ``freesn replay``
    reproduces every recorded topology exactly and the poses to 1e-6 m, and its comparison with
    the recorded truth matches what the swarm itself reported."""
    _need_viz()
    from freesn_coordinator.record import channel_counts

    path = tmp_path / "fig9.mcap"
    rc = main(["swarm", "--scenario", "fig9", "--seed", "1", "--record", str(path), "--json"])
    swarm = json.loads(capsys.readouterr().out)
    assert rc == 0 and swarm["identified"]
    runs = swarm["fusion_runs"]
    counts = channel_counts(str(path))
    rx = {t.rsplit("/", 1)[1]: n for t, n in counts.items() if t.startswith("/coordinator/rx/")}
    assert set(rx) == {"Hello", "Heartbeat", "NodeReport", "StrutReport", "BitStreamStart"}
    assert rx["Hello"] == swarm["modules"] == 11  # one per module, no loss
    assert min(rx.values()) > 0 and rx["NodeReport"] > 4 * 5 * swarm["identification_time_s"]
    per_fusion = ["/coordinator/topology", "/coordinator/poses", "/truth"]
    for t in per_fusion:
        assert counts[t] == runs, (t, counts[t], runs)
    rx_topics = {f"/coordinator/rx/{k}" for k in rx}  # and not the live view's channels
    assert set(counts) == rx_topics | set(per_fusion) | {"/coordinator/tick"}
    # 20 Hz ticks while the coordinator ran: it starts with the run, after the field tables
    # (up to ~0.4 s, 8 ticks, late), and the recording ends where the evaluation did
    ticks = counts["/coordinator/tick"] - 20.0 * swarm["sim_time_s"]
    assert -8.0 <= ticks <= 3.0, ticks

    rc = main(["replay", str(path), "--json"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0 and res["agrees"] is True, res
    assert res["datagrams"] == sum(rx.values()) and res["ticks"] == counts["/coordinator/tick"]
    assert res["estimates_compared"] == res["estimates_recorded"] == runs
    assert res["topology_mismatches"] == 0 and res["pose_module_mismatches"] == 0
    assert res["max_position_diff_m"] <= 1e-6 and res["max_orientation_diff_rad"] <= 1e-6
    assert res["fusion_runs"] == runs and res["edges"] == 7
    tr = res["truth"]
    assert tr["identified"] and tr["poses_compared"] == swarm["poses_compared"] == 11
    assert tr["position_rms_mm"] == pytest.approx(swarm["position_rms_mm"], abs=0.05)
    assert tr["orientation_rms_deg"] == pytest.approx(swarm["orientation_rms_deg"], abs=0.05)
