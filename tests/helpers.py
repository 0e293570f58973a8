"""Small helpers shared by tests."""

from __future__ import annotations

from typing import Any

import numpy as np

from freesn_sim.response import TableGrid

#: a coarse response-table grid (1°/4° in θ, 3° in φ, two gap segments): tables in seconds,
#: for tests of data generation and training, not of accuracy
FAST_TABLE_GRID = TableGrid(
    dtheta_fine=1.0, dtheta_coarse=4.0, dphi=3.0, gap_segments=((0.004, 0.001), (0.011, 0.0035))
)

#: a behaviour file's ``[configuration]``: the tetrahedron a-b-c-apex with a free strut on the apex
#: (as ``tetra-roll-step`` and the fig18 scenario)
TETRA_APEX: dict[str, Any] = {
    "nodes": ["a", "b", "c", "apex"],
    "struts": [
        {"name": "ab", "lower": "a", "upper": "b"},
        {"name": "bc", "lower": "b", "upper": "c"},
        {"name": "ca", "lower": "c", "upper": "a"},
        {"name": "a_up", "lower": "a", "upper": "apex"},
        {"name": "b_up", "lower": "b", "upper": "apex"},
        {"name": "c_up", "lower": "c", "upper": "apex"},
        {"name": "top", "lower": "apex"},
    ],
}


def random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` uniformly distributed unit vectors ``(n, 3)``."""
    v = rng.standard_normal((n, 3))
    out: np.ndarray = v / np.linalg.norm(v, axis=1, keepdims=True)
    return out


class TruthLocalizer:
    """A stand-in for a node's localizer in fake-swarm tests that are not about the localizer:
    the world's true connector directions on ``node`` (use as ``localizer_factory``)."""

    def __init__(self, swarm: Any, node: int) -> None:
        self.w = swarm.world
        self.node = node

    def locate(self, readings: Any, dead: Any) -> Any:
        from freesn_agent.localizer.postprocess import Detections

        p = np.array([self.w.p_n(s, side) for s, side in self.w.connectors_on(self.node)])
        p = p.reshape(-1, 3)
        return Detections(p, np.ones(len(p)), np.zeros(len(p), dtype=np.int64))
