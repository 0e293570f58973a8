"""Eq. 7 / Eq. 26 / Eq. 13: vehicle kinematics on the node sphere."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent.control.kinematics import body_to_wheel, odometry_omega, wheel_to_body
from freesn_agent.ids import Side
from freesn_agent.spec import SPEC, ModuleSpec


def test_eq7_and_eq26_are_inverse(rng: np.random.Generator) -> None:
    for spec in (SPEC, ModuleSpec(wheel_interval=0.03, wheel_radius=0.012)):
        for wl, wr in rng.uniform(-3.0, 3.0, (200, 2)):
            f, s = wheel_to_body(wl, wr, spec)
            l2, r2 = body_to_wheel(f, s, spec)
            assert l2 == pytest.approx(wl, abs=1e-12)
            assert r2 == pytest.approx(wr, abs=1e-12)
        for f, s in rng.uniform(-1.0, 1.0, (200, 2)):
            assert wheel_to_body(*body_to_wheel(f, s, spec), spec) == pytest.approx(
                (f, s), abs=1e-12
            )


def test_eq7_geometry() -> None:
    r_w, l_w, r_n = SPEC.wheel_radius, SPEC.wheel_interval, SPEC.node_radius
    # both wheels forward: the contact points sit sqrt(r_n² − l_w²/4) from the rolling axis
    f, s = wheel_to_body(1.0, 1.0)
    assert s == 0.0
    assert f * math.sqrt(r_n**2 - l_w**2 / 4) == pytest.approx(r_w * 1.0)
    # right wheel forward, left back: positive steering about the outward normal
    f, s = wheel_to_body(-1.0, 1.0)
    assert f == 0.0
    assert s == pytest.approx(2.0 * r_w / l_w)


def test_eq13_sides_are_flipped() -> None:
    lo = odometry_omega(0.4, 1.1, Side.LOWER)
    up = odometry_omega(0.4, 1.1, Side.UPPER)
    f, s = wheel_to_body(0.4, 1.1)
    assert lo == (0.0, f, s)
    assert up == (0.0, -f, -s)
