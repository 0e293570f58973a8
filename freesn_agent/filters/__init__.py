"""Module filters (paper Sec. IV-B, Fig. 8): node and strut orientation, adjacent-node yaw.

Sans-IO estimators on scalar floats (they run on the modules' 32-bit ARM computers): samples and
``dt`` in, a small frozen dataclass with a :class:`Status` out.
"""

from __future__ import annotations

from .common import Status
from .node import NodeEstimate, NodeFilter, tilt_quat
from .strut import (
    Correction,
    OmegaSource,
    StrutEstimate,
    StrutFilter,
    initial_orientation,
    select_reference,
    z_meas_h,
)
from .yaw import YawEstimate, YawFilter, yaw_measurement, yaw_rate_input

__all__ = [
    "Correction",
    "NodeEstimate",
    "NodeFilter",
    "OmegaSource",
    "Status",
    "StrutEstimate",
    "StrutFilter",
    "YawEstimate",
    "YawFilter",
    "initial_orientation",
    "select_reference",
    "tilt_quat",
    "yaw_measurement",
    "yaw_rate_input",
    "z_meas_h",
]
