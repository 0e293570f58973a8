"""Identification of newly tracked connectors (paper Fig. 6, Sec. III-C).

For every track a node reports without an identity:

1. **search the known group**: if the node's pose is known (it is in a fused group), every strut of
   that group with a free connector predicts where a node centre on that connector would be
   (``free_end_position``, the virtual node of Fig. 9b).  Exactly one within ``search_radius`` whose
   direction also matches the track's ``p_n`` → assign it (``AssignTrack`` to the node,
   ``AttachSide`` to the strut); no magnetic frame needed.
2. otherwise **broadcast** ``IdentifyRequest`` with the estimated strut axis ``z_est_h = R_h_n p_n``
   every ``broadcast_interval`` s until identified; struts whose tilt fits answer by sending their
   bit frame, which the node decodes and reports (``IdSource.DECODED``).

Sans-IO: :meth:`Identifier.step` takes the latest reports and returns messages to send.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from freesn_agent import quat
from freesn_agent.ids import Side
from protocol import messages as pm


@dataclass
class Pending:
    request_id: int
    node: int
    track_id: int
    first: float
    last_sent: float = -math.inf
    sent: int = 0


@dataclass
class Identifier:
    broadcast_interval: float = 1.0
    tolerance_rad: float = math.radians(12.0)
    search_radius: float = 0.03  # m
    search_angle: float = math.radians(15.0)
    bit_rate: float = 2.0
    frame_bits: int = 15
    pending: dict[tuple[int, int], Pending] = field(default_factory=dict)
    _next_id: int = 1
    searched: int = 0
    broadcasts: int = 0

    def forget_node(self, node: int) -> None:
        for k in [k for k in self.pending if k[0] == node]:
            del self.pending[k]

    def resolved(self, node: int, track_id: int) -> Pending | None:
        return self.pending.pop((node, track_id), None)

    def search(
        self,
        node: int,
        p_n: tuple[float, float, float],
        node_pos: dict[int, np.ndarray],
        node_q: dict[int, np.ndarray],
        free_ends: dict[int, tuple[Side, np.ndarray, np.ndarray]],
    ) -> tuple[int, Side] | None:
        """Fig. 6 first branch.  ``free_ends``: strut -> (free side, predicted node centre (3,),
        strut centre (3,)), all in the group's root frame; ``node_q``: q_Hr_N of fused nodes."""
        if node not in node_pos:
            return None
        d = quat.rotate(node_q[node], np.asarray(p_n))
        hits = []
        for sid, (side, centre, strut_c) in free_ends.items():
            if np.linalg.norm(centre - node_pos[node]) > self.search_radius:
                continue
            v = strut_c - node_pos[node]
            ang = math.acos(max(-1.0, min(1.0, float(d @ v / (np.linalg.norm(v) + 1e-12)))))
            if ang <= self.search_angle:
                hits.append((sid, side))
        self.searched += 1
        return hits[0] if len(hits) == 1 else None

    def due(self, now: float, node: int, track_id: int) -> bool:
        """Whether (node, track) needs a broadcast now (none yet, or the last one is old)."""
        p = self.pending.get((node, track_id))
        return p is None or now - p.last_sent >= self.broadcast_interval

    def broadcast(
        self,
        now: float,
        node: int,
        track_id: int,
        p_n: tuple[float, float, float],
        q_h_n: tuple[float, float, float, float],
        unidentified: list[int],
    ) -> list[tuple[pm.ModuleId, pm.Message]]:
        """IdentifyRequest for (node, track) if due: to all struts and to the node."""
        key = (node, track_id)
        p = self.pending.get(key)
        if p is None:
            p = self.pending[key] = Pending(self._next_id, node, track_id, now)
            self._next_id += 1
        if now - p.last_sent < self.broadcast_interval:
            return []
        p.last_sent = now
        p.sent += 1
        self.broadcasts += 1
        z = quat.rotate(np.asarray(q_h_n), np.asarray(p_n))
        z = z / np.linalg.norm(z)
        req = pm.IdentifyRequest(
            request_id=p.request_id,
            node=pm.ModuleId.node(node),
            track_id=track_id,
            z_est_h=(float(z[0]), float(z[1]), float(z[2])),
            tolerance_rad=self.tolerance_rad,
            sides=int(pm.SideMask.BOTH),
            candidates=tuple(unidentified[: pm.MAX_LIST]),
            bit_rate_hz=self.bit_rate,
            frame_bits=self.frame_bits,
        )
        return [(pm.ModuleId.broadcast(pm.ModuleKind.STRUT), req), (pm.ModuleId.node(node), req)]
