"""Localisation sources for the filter evaluation: ``truth+noise`` and the real node path.

A source is a callable ``measure(world, node_id, conns, predicted=None)`` returning one ``p_n``
(unit vector, node frame) or ``None`` (no fix this frame) per connector ``(strut_id, side)`` of
``conns``.  ``world`` is anything with the :class:`freesn_sim.world.WorldView` queries the
source uses (``p_n``, ``arrays``, ``r_w_n``, ``time``; :class:`~.base.MovingRig` has them);
``predicted`` (optional, one ``p_n`` or ``None`` per connector) is where the filters believe each
connector is — the coordinator's pose search uses it to give new tracks an identity.

:func:`localizer_measure` is the node agent's own path: the world's arrays →
:class:`freesn_sim.posefield.PoseFieldModel` (magpylib + saturating shell + earth field, rotated
with the node) → :class:`freesn_sim.sensors.Mlx90393ArrayModel` readings →
:class:`freesn_agent.node.NodeCore` (the shipped localizer, then its
:class:`~freesn_agent.localizer.tracker.Tracker` with re-linking).  Each connector takes the
fix of the *track carrying its identity*, whatever it points at — no truth gate.  Identities
come the way the coordinator gives them (``AssignTrack``): a track without one gets the identity
of the connector whose *predicted* position (the filters' estimate) lies within
``identify_deg``; before a connector's filter has an estimate, its identity is what the bit
decoder would find (Sec. III-C: the connector nearest to the track's true position within
``identify_deg`` — the one place the truth is used, and counted as ``decoded``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.ids import Side

from .plant import LocalizationNoise

F64 = NDArray[np.float64]
Measure = Callable[..., list[F64 | None]]


def truth_noise_measure(rng: np.random.Generator) -> Measure:
    """Localisation by ``truth+noise`` (:class:`LocalizationNoise`): one bias field per strut."""
    models: dict[int, LocalizationNoise] = {}

    def measure(
        world: Any,
        node_id: int,
        conns: Sequence[tuple[int, Side]],
        predicted: Sequence[F64 | None] | None = None,
    ) -> list[F64 | None]:
        out: list[F64 | None] = []
        for sid, side in conns:
            if sid not in models:
                models[sid] = LocalizationNoise(rng)
            out.append(models[sid].measure(world.p_n(sid, side, node_id)))
        return out

    return measure


def truth_noise_info() -> dict[str, Any]:
    return {
        "model": "smooth position-dependent bias field + white tangent noise "
        "(freesn_lab.filters.plant.LocalizationNoise)",
        "bias_rms_deg": math.degrees(LocalizationNoise.BIAS_RMS),
        "white_sigma_per_axis_deg": math.degrees(LocalizationNoise.WHITE_SIGMA),
    }


def _angle(a: F64, b: F64) -> float:
    return math.acos(max(-1.0, min(1.0, float(np.dot(a, b)))))


class TrackedLocalizer:
    """The node path with tracker identities (module docstring); ``stats`` counts what happened:
    ``frames``, ``fixes`` (connector-frames with a fix), ``misses``, ``decoded`` and
    ``pose_search`` (identities given), ``far_fixes`` (fixes more than 20° from the truth: the
    track followed something else — used anyway, counted for the report)."""

    def __init__(
        self, rng: np.random.Generator, localizer: Any, identify_deg: float = 10.0
    ) -> None:
        from freesn_sim.posefield import PoseFieldModel

        self.rng = rng
        self.localizer = localizer
        self.identify = math.radians(identify_deg)
        self.field_model = PoseFieldModel()  # one for every node: tables are per connector
        self.mlx: dict[int, Any] = {}
        self.cores: dict[int, Any] = {}
        self.stats = dict.fromkeys(
            ("frames", "fixes", "misses", "decoded", "pose_search", "far_fixes"), 0
        )

    def _core(self, node_id: int) -> Any:
        from freesn_agent.node import NodeCore
        from freesn_sim.sensors import Mlx90393ArrayModel

        if node_id not in self.cores:
            self.mlx[node_id] = Mlx90393ArrayModel(self.rng)
            self.cores[node_id] = NodeCore(node_id, self.localizer, decode_unknown=False)
        return self.cores[node_id]

    def __call__(
        self,
        world: Any,
        node_id: int,
        conns: Sequence[tuple[int, Side]],
        predicted: Sequence[F64 | None] | None = None,
    ) -> list[F64 | None]:
        from protocol import messages as pm

        core = self._core(node_id)
        now = float(world.time)
        b = self.field_model.field_at_sensors(world.arrays(node_id), world.r_w_n(node_id))
        readings, _dead = self.mlx[node_id].read(b)
        core.on_magnetometers(now, readings)
        core.outbox.clear()
        self.stats["frames"] += 1
        live = {t.track_id: t for t in core.tracker.tracks}
        held = {(ts.strut_id, ts.side) for ts in core.tracks.values() if ts.strut_id is not None}
        for tid, ts in core.tracks.items():  # identities for new tracks (AssignTrack)
            if ts.strut_id is not None or tid not in live:
                continue
            best: tuple[float, int, str] | None = None
            for k, (sid, side) in enumerate(conns):
                if (sid, side) in held:
                    continue
                pred = None if predicted is None else predicted[k]
                how = "pose_search" if pred is not None else "decoded"
                ref = pred if pred is not None else world.p_n(sid, side, node_id)
                a = _angle(live[tid].p_n, np.asarray(ref, dtype=float))
                if a < self.identify and (best is None or a < best[0]):
                    best = (a, k, how)
            if best is not None:
                sid, side = conns[best[1]]
                core.on_message(now, core.coordinator, pm.AssignTrack(1, tid, sid, side))
                held.add((sid, side))
                self.stats[best[2]] += 1
        out: list[F64 | None] = []
        for sid, side in conns:
            mine = [
                live[tid]
                for tid, ts in core.tracks.items()
                if ts.strut_id == sid and ts.side is side and tid in live
            ]
            fresh = [t for t in mine if t.last_seen == now]
            if not fresh:
                out.append(None)
                self.stats["misses"] += 1
                continue
            p = np.asarray(max(fresh, key=lambda t: t.hits).p_n, dtype=float)
            self.stats["fixes"] += 1
            if _angle(p, world.p_n(sid, side, node_id)) > math.radians(20.0):
                self.stats["far_fixes"] += 1
            out.append(p)
        return out


def localizer_measure(
    rng: np.random.Generator, localizer: Any, identify_deg: float = 10.0
) -> TrackedLocalizer:
    """The real node path (:class:`TrackedLocalizer`) around ``localizer``."""
    return TrackedLocalizer(rng, localizer, identify_deg)
