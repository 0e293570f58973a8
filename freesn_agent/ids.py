"""Identifiers shared by agents, coordinator and simulator (DESIGN.md names table)."""

from __future__ import annotations

import enum


class Side(enum.IntEnum):
    """A strut's connector: ``LOWER`` (vehicle V^n, parallel to S_j) or ``UPPER`` (V^u, y and z
    flipped).  The strut z axis points from the lower connector's node towards the upper's."""

    LOWER = 0
    UPPER = 1

    @property
    def other(self) -> Side:
        return Side.UPPER if self is Side.LOWER else Side.LOWER

    @property
    def z_sign(self) -> float:
        """``N z_S = z_sign · N p`` for the array on this side (Sec. IV-A): +1 lower, −1 upper."""
        return 1.0 if self is Side.LOWER else -1.0
