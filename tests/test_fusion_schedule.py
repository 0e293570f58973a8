"""When the coordinator fuses (Alg. 1 + Eq. 20): every ``fusion_interval`` s (2 Hz) while the
structure stands still, every ``moving_fusion_interval`` s (the struts' 20 Hz report period)
while it moves, so a moving strut's fused pose is never older than one report period.

The fusion itself is counted, not run (its accuracy is tested in the other fusion tests): the
core here is the real one with its ``fuse`` recording the times it is called."""

from __future__ import annotations

import itertools

from freesn_coordinator.core import CoordinatorCore, NodeView, StrutView
from protocol import messages as pm


class _CountingCore(CoordinatorCore):
    def __init__(self) -> None:
        super().__init__(optimise=False)
        self.fused: list[float] = []

    def fuse(self, now: float) -> None:
        self.fused.append(now)
        self.fused_at = now


def _report(wheel: float) -> pm.StrutReport:
    on = (pm.ModuleId.node(1), None)
    return pm.StrutReport(0, on[0], (1.0, 0.0, 0.0, 0.0), 3, (0.0, 0.0), None, on, (wheel,) * 4, ())


def _tick(core: CoordinatorCore, t0: float, t1: float, dt: float = 0.01) -> None:
    k = 0
    while t0 + k * dt < t1 - 1e-9:
        core.tick(t0 + k * dt)
        k += 1


def test_fusion_runs_at_2hz_standing_and_at_the_report_rate_while_wheels_turn() -> None:
    core = _CountingCore()
    core.struts[7] = StrutView(report=_report(0.0))
    assert core.fusion_period() == 0.5 and not core.moving()
    _tick(core, 0.0, 5.0)
    assert 9 <= len(core.fused) <= 11, core.fused
    # wheels turning (Eq. 7 drive): 20 Hz, the estimate never older than one report period
    core.struts[7] = StrutView(report=_report(1.0))
    assert core.moving() and core.fusion_period() == 0.05
    n0 = len(core.fused)
    _tick(core, 5.0, 10.0)
    fast = core.fused[n0:]
    assert 98 <= len(fast) <= 101, len(fast)
    gaps = [b - a for a, b in itertools.pairwise(fast)]
    assert max(gaps) < 0.05 + 0.011, max(gaps)
    # still again (below the 0.05 rad/s threshold: encoder noise): back to 2 Hz
    core.struts[7] = StrutView(report=_report(0.01))
    n1 = len(core.fused)
    _tick(core, 10.0, 15.0)
    assert 9 <= len(core.fused) - n1 <= 11


def test_moving_interval_never_exceeds_the_standing_one() -> None:
    core = CoordinatorCore(fusion_interval=0.02, moving_fusion_interval=0.05, optimise=False)
    assert core.moving_fusion_interval == 0.02


def test_a_large_configuration_fuses_no_faster_than_its_cost_allows() -> None:
    core = CoordinatorCore(optimise=False)
    core.struts.update({k: StrutView(report=_report(1.0)) for k in range(1, 601)})
    core.nodes.update({k: NodeView() for k in range(1, 401)})
    assert core.moving()
    assert core.fusion_period() == 0.5  # 1,000 modules: ~62 ms a fusion, not at 20 Hz
    for k in range(101, 601):
        del core.struts[k]
    for k in range(51, 401):
        del core.nodes[k]
    assert abs(core.fusion_period() - 150 * 6e-4) < 1e-12  # 150 modules: 11 Hz
