"""The simulated hardware: what each module's ``sim`` HAL backend reads and drives.

:class:`SwarmWorldPort` owns the sensor chips of every module (:mod:`.chips`: the MLX90393
arrays over the pose field model, :class:`~freesn_sim.swarm.fields.FieldTables`, the MPU6050s
and the wheel encoders) and forwards wheel and lifter commands to the world.  No agent gets it:
each agent's HAL gets a facade bound to its own module (:meth:`SwarmWorldPort.facade`) —
:class:`NodePort` (implements :class:`freesn_agent.hal.sim.NodeSimPort`) or :class:`StrutPort`
(implements :class:`freesn_agent.hal.sim.StrutSimPort`) — which exposes that module's sensors
and actuators and nothing else.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec

from .chips import NodeChips, StrutChips
from .fields import FieldTables

F64 = NDArray[np.float64]


class SwarmWorldPort:
    """The simulated hardware of every module, addressed by module id."""

    def __init__(
        self,
        world: Any,
        seed: int = 0,
        spec: ModuleSpec = SPEC,
        swing: float = 0.35e-3,
        l_max: int = 96,
        cache_dir: str | Path | None = None,
        key_extra: str = "",
    ) -> None:
        self.world = world
        self.spec = spec
        # the connector tables serve any pose: neither the identification swing nor the
        # scenario (key_extra) enters them (FieldTables docstring)
        self.fields = FieldTables(world, spec, l_max=l_max, cache_dir=cache_dir)
        # each module's own chips (seeded by module id: the same readings in a worker process)
        self.node_chips = {n: NodeChips(seed, n) for n in world.node_ids}
        self.strut_chips = {s: StrutChips(seed, s) for s in world.strut_ids}

    def prepare(self) -> None:
        """Build (or load) every node's field table now."""
        self.fields.prepare()

    def facade(self, kind: str, module_id: int) -> NodePort | StrutPort:
        """The hardware of module ``module_id`` alone, for its agent's ``HalContext.sim``."""
        if kind == "node":
            if module_id not in self.world.node_ids:
                raise KeyError(f"no node {module_id} in this world")
            return NodePort(self, module_id)
        if kind == "strut":
            if module_id not in self.world.strut_ids:
                raise KeyError(f"no strut {module_id} in this world")
            return StrutPort(self, module_id)
        raise ValueError(f"module kind must be 'node' or 'strut', got {kind!r}")

    # ---------------------------------------------------------------- sensors
    def node_magnetometers(self, node_id: int) -> F64:
        """(42, 3) T, sensor frames M_m (sensor model applied: noise, LSB, clipping)."""
        return self.node_chips[node_id].magnetometers(self.fields.field_n(node_id))

    def node_imu(self, node_id: int) -> tuple[F64, F64]:
        """(accel m/s², gyro rad/s) of the node body."""
        w = self.world
        return self.node_chips[node_id].imu(
            w.omega_n(node_id), w.specific_force_n(node_id), float(w.time)
        )

    def strut_imu(self, strut_id: int) -> tuple[F64, F64]:
        """(accel m/s², gyro rad/s) of the strut body."""
        w = self.world
        return self.strut_chips[strut_id].imu(
            w.omega_s(strut_id), w.specific_force_s(strut_id), float(w.time)
        )

    def strut_encoders(self, strut_id: int) -> F64:
        """(2, 2) cumulative wheel angles, rad, [side, (left, right)]."""
        w = self.world
        ang = [w.wheel_angles(strut_id, side) for side in Side]
        return self.strut_chips[strut_id].encoders(np.asarray(ang, dtype=np.float64))

    # ---------------------------------------------------------------- actuators
    def strut_set_wheels(self, strut_id: int, side: Side, left: float, right: float) -> None:
        self.world.set_wheel_speeds(strut_id, side, left, right)

    def strut_set_magnet_target(self, strut_id: int, side: Side, height: float) -> None:
        self.world.set_magnet_height(strut_id, side, height)

    def strut_magnet_height(self, strut_id: int, side: Side) -> float:
        return float(self.world.magnet_height(strut_id, side))


class NodePort:
    """One node's simulated hardware: its magnetometer array and IMU, nothing else."""

    __slots__ = ("_id", "_port")

    def __init__(self, port: SwarmWorldPort, node_id: int) -> None:
        self._port = port
        self._id = node_id

    @property
    def module_id(self) -> int:
        return self._id

    def magnetometers(self) -> F64:
        return self._port.node_magnetometers(self._id)

    def imu(self) -> tuple[F64, F64]:
        return self._port.node_imu(self._id)

    def __repr__(self) -> str:
        return f"NodePort(node {self._id})"


class StrutPort:
    """One strut's simulated hardware: its IMU, wheel encoders, wheel motors and lifters."""

    __slots__ = ("_id", "_port")

    def __init__(self, port: SwarmWorldPort, strut_id: int) -> None:
        self._port = port
        self._id = strut_id

    @property
    def module_id(self) -> int:
        return self._id

    def imu(self) -> tuple[F64, F64]:
        return self._port.strut_imu(self._id)

    def encoders(self) -> F64:
        return self._port.strut_encoders(self._id)

    def set_wheels(self, side: Side, left: float, right: float) -> None:
        self._port.strut_set_wheels(self._id, side, left, right)

    def set_magnet_target(self, side: Side, height: float) -> None:
        self._port.strut_set_magnet_target(self._id, side, height)

    def magnet_height(self, side: Side) -> float:
        return self._port.strut_magnet_height(self._id, side)

    def __repr__(self) -> str:
        return f"StrutPort(strut {self._id})"
