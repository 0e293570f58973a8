"""Enumerations and bit flags carried in message fields (values are part of the wire format).

Enums travel as their integer value; flags as a plain unsigned integer of the listed bits.  The
SPEC tables list the values from these classes (``python -m protocol.spec_tables``).
"""

from __future__ import annotations

import enum

__all__ = [
    "AckStatus",
    "BehaveAction",
    "BehaviourPhase",
    "Capability",
    "EdgeSource",
    "ErrorCode",
    "Fault",
    "HealthStatus",
    "IdSource",
    "SideMask",
    "StopReason",
    "StrutFlags",
    "TargetFrame",
]


class HealthStatus(enum.IntEnum):
    OK = 0
    DEGRADED = 1  # running, some sensor/bus faults (see ``faults``)
    FAULT = 2  # a main function is not available
    STARTING = 3


class Fault(enum.IntFlag):
    """Bits of ``Health.faults`` / ``ModuleState.faults``."""

    SENSOR = 1 << 0  # at least one magnetometer not answering or out of range
    BUS = 1 << 1  # an I2C/SPI/serial bus error (retried)
    IMU = 1 << 2
    ENCODER = 1 << 3
    LIFTER = 1 << 4
    MOTOR = 1 << 5
    LOCALIZER = 1 << 6  # inference failed or too slow
    LOOP_OVERRUN = 1 << 7  # a periodic loop missed its deadline
    LOW_BATTERY = 1 << 8
    NO_COORDINATOR = 1 << 9  # no datagram from the coordinator within the peer timeout


class Capability(enum.IntFlag):
    """Bits of ``Hello.capabilities``."""

    LOCALIZER = 1 << 0
    DECODER = 1 << 1  # magnetic bit-frame decoder (node)
    ENCODER = 1 << 2  # magnetic bit-frame encoder (strut)
    LIFTER = 1 << 3
    VEHICLE = 1 << 4
    FUSION = 1 << 5  # coordinator
    STATUS = 1 << 6  # answers StatusQuery


class IdSource(enum.IntEnum):
    """How a track's strut identity is known."""

    NONE = 0
    DECODED = 1  # from the magnetic bit frame (Sec. III-C)
    ASSIGNED = 2  # told by the coordinator (AssignTrack), e.g. after the pose search of Fig. 6


class StrutFlags(enum.IntFlag):
    """Bits of ``StrutReport.flags``."""

    LOWER_ATTACHED = 1 << 0
    UPPER_ATTACHED = 1 << 1
    MOVING = 1 << 2
    LIFTING = 1 << 3
    ENCODING = 1 << 4  # a magnetic bit frame is being sent
    TARGET_REACHED = 1 << 5
    FILTER_CONVERGED = 1 << 6
    STALL = 1 << 7


class SideMask(enum.IntFlag):
    """Bits of ``IdentifyRequest.sides``."""

    LOWER = 1 << 0
    UPPER = 1 << 1
    BOTH = LOWER | UPPER


class StopReason(enum.IntEnum):
    DONE = 0  # the requested repetitions were sent
    IDENTIFIED = 1  # the coordinator confirmed the identity; stop encoding
    ABORTED = 2
    TIMEOUT = 3


class TargetFrame(enum.IntEnum):
    """Frame of ``VehicleTarget.target`` (Sec. V-A: H_i may be replaced with N_i)."""

    H = 0  # horizontal frame of the node the vehicle sits on
    N = 1  # body frame of that node


class AckStatus(enum.IntEnum):
    OK = 0  # accepted / done
    REJECTED = 1  # understood but refused (out of range, wrong state); see detail
    UNSUPPORTED = 2  # this module does not implement the command
    BUSY = 3
    FAILED = 4


class BehaveAction(enum.IntEnum):
    """``Behave.action``: what an operator asks of the coordinator's behaviour runner."""

    START = 0  # start the named behaviour on the live topology (Fig. 11)
    STOP = 1  # cancel the running behaviour (its struts are sent StopAll)


class BehaviourPhase(enum.IntEnum):
    """``BehaviourState.phase``: a behaviour that matches the topology, or a run's state."""

    MATCHES = 0  # not running; its configuration matches the live topology (can be started)
    RUNNING = 1
    DONE = 2
    FAILED = 3  # ``detail`` says which step and why
    CANCELLED = 4  # stopped by the operator (Behave STOP)


class EdgeSource(enum.IntEnum):
    """How the coordinator knows a topology edge."""

    NONE = 0
    DECODED = 1  # magnetic bit frame
    SEARCH = 2  # pose search in the known group (Fig. 6, first branch)
    RECOVERED = 3  # from agents' reports after a coordinator restart


class ErrorCode(enum.IntEnum):
    UNSUPPORTED_VERSION = 1
    UNKNOWN_TYPE = 2
    BAD_REQUEST = 3
    NOT_READY = 4
    INTERNAL = 5
    UNKNOWN_PEER = 6
