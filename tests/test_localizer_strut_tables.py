"""Per-strut refinement tables: an identified strut's calibrated table beats the nominal one."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from freesn_agent.errors import ConfigError
from freesn_agent.ids import Side
from freesn_agent.localizer.model import Localizer
from freesn_agent.localizer.options import DEFAULT_RESPONSE, strut_tables_dir
from freesn_agent.localizer.refine import Refiner, RefineSettings
from freesn_agent.localizer.response_model import ResponseModel
from freesn_agent.localizer.strut_tables import StrutTables, table_name
from freesn_lab.localizer.conditions import NOMINAL, case
from freesn_lab.localizer.response_file import strut_model
from freesn_lab.localizer.train import match_metrics

STRUT, POPULATION = 100, 1  # an unseen strut of the evaluation's population


@pytest.fixture(scope="module")
def shipped() -> ResponseModel:
    return ResponseModel.load(DEFAULT_RESPONSE)


def _locate_all(loc: Localizer, d: Any, identified: bool) -> dict[str, Any]:
    est = []
    for i in range(len(d.readings)):
        side = int(d.side[i, 0])
        # what the node tells its localizer once the track is identified (paper Sec. III-C)
        loc.identify([(d.p_n[i, 0], STRUT, Side(side))] if identified else [])
        est.append(loc.locate(d.readings[i].astype(np.float64), d.dead[i]).p_n)
    return match_metrics(est, d)


def test_a_strut_table_beats_the_nominal_one_on_its_strut(
    tmp_path: Path, shipped: ResponseModel
) -> None:
    d = case(NOMINAL, 1, 30, 4901, (STRUT,), POPULATION, 8)
    for side in Side:  # the calibrated tables, as files in the node's state directory
        strut_model(STRUT, POPULATION, side).save(tmp_path / table_name(STRUT, side))
    # the strut's variation is real: its table differs from the nominal one by more than noise
    own = ResponseModel.load(tmp_path / table_name(STRUT, Side.LOWER))
    v = np.array([[0.0, 0.3, 1.0]]) / np.linalg.norm([0.0, 0.3, 1.0])
    diff = np.abs(own.lookup(v, np.array([1e-3])) - shipped.lookup(v, np.array([1e-3]))).max()
    assert diff > 50e-6  # T, against 1.5–2.5 µT of sensor noise

    ref = Refiner(shipped, replace(RefineSettings.from_meta(shipped.meta), warm_deg=0.0))
    loc = Localizer.load(threads=1, refiner=ref, strut_tables=StrutTables(tmp_path))
    nominal = _locate_all(loc, d, identified=False)
    calibrated = _locate_all(loc, d, identified=True)
    assert calibrated["f1"] == nominal["f1"] == 1.0
    assert calibrated["rms_deg"] < 0.6 * nominal["rms_deg"], (calibrated, nominal)
    assert calibrated["rms_deg"] < 0.2, calibrated


def test_tables_are_looked_up_by_identity_and_missing_ones_are_nominal(tmp_path: Path) -> None:
    tables = StrutTables(tmp_path)
    assert tables.get(7, Side.UPPER) is None  # not calibrated: the refiner's nominal model
    p = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    assert tables.models_for(p, [(p[0], 7, Side.UPPER), (p[1], None, None)]) is None
    m = strut_model(STRUT, POPULATION, Side.UPPER)
    tables = StrutTables(tables={(STRUT, int(Side.UPPER)): m})
    near = np.array([0.05, 0.0, 1.0]) / np.linalg.norm([0.05, 0.0, 1.0])  # 2.9° from p[0]
    got = tables.models_for(p, [(near, STRUT, Side.UPPER)])
    assert got is not None and got[0] is m and got[1] is None
    far = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0])  # 16.7°: another array
    assert tables.models_for(p, [(far, STRUT, Side.UPPER)]) is None
    (tmp_path / table_name(3, Side.LOWER)).write_bytes(b"not a table")
    with pytest.raises(ConfigError, match="not a response model"):
        StrutTables(tmp_path).get(3, Side.LOWER)


def test_tables_live_in_the_state_directory(tmp_path: Path) -> None:
    from freesn_agent.localizer.options import parse_options

    class Cfg:
        epoch_file = str(tmp_path / "state" / "node-1.epoch")

    opts = parse_options({"refine": True}, "node.toml", tmp_path)
    assert strut_tables_dir(Cfg(), opts) == tmp_path / "state" / "struts"
    assert strut_tables_dir(object(), opts) == tmp_path / "struts"


def test_the_node_tells_its_localizer_the_identified_tracks() -> None:
    from freesn_agent.localizer.postprocess import Detections
    from freesn_agent.node import NodeCore
    from protocol import messages as pm

    class Loc:
        def __init__(self) -> None:
            self.seen: list[list[Any]] = []

        def locate(self, readings: Any, dead: Any) -> Detections:
            return Detections(np.array([[0.0, 0.0, 1.0]]), np.ones(1), np.zeros(1, dtype=np.int64))

        def identify(self, identities: Any) -> None:
            self.seen.append(list(identities))

    loc = Loc()
    node = NodeCore(1, loc)
    node.start(0.0)
    b = np.full((42, 3), 1e-5)
    for k in range(5):
        node.on_magnetometers(0.05 * k, b)
    assert node.tracks and all(s is None for _, s, _ in loc.seen[-1])  # not identified yet
    tid = next(iter(node.tracks))
    ack = node.on_message(0.3, node.coordinator, pm.AssignTrack(5, tid, 7, Side.UPPER))
    assert ack is None or ack.status is pm.AckStatus.OK
    node.on_magnetometers(0.35, b)
    (p, strut, side), *_ = loc.seen[-1]
    assert (strut, side) == (7, Side.UPPER) and np.allclose(p, [0.0, 0.0, 1.0])
