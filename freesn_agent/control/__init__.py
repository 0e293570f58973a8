"""Vehicle kinematics and controllers (paper Sec. IV-A Eq. 7/13, Sec. V-A Eq. 21–26).

Sans-IO: orientations, targets, encoder counts and ``dt`` in; wheel speeds / motor duties out.
"""

from __future__ import annotations

from .arc import ArcCommand, ArcController, ArcGains, Phase, vehicle_axes
from .kinematics import body_to_wheel, odometry_omega, wheel_to_body
from .lifter import LifterCommand, LifterController, LifterState
from .pid import EncoderSpeed, Pid, PidOutput, WheelPid

__all__ = [
    "ArcCommand",
    "ArcController",
    "ArcGains",
    "EncoderSpeed",
    "LifterCommand",
    "LifterController",
    "LifterState",
    "Phase",
    "Pid",
    "PidOutput",
    "WheelPid",
    "body_to_wheel",
    "odometry_omega",
    "vehicle_axes",
    "wheel_to_body",
]
