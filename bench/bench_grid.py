"""Grid primitives: SAC conversions and point location, per point, batch of 10,000."""

from __future__ import annotations

import time

import numpy as np

from freesn_agent.grid import grid


def _rate(fn, n: int, reps: int = 5) -> float:
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n / best


def run() -> dict:
    g = grid()
    rng = np.random.default_rng(0)
    p = rng.standard_normal((10_000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    k = g.locate(p)
    mu = g.cart_to_sac(p, k)
    return {
        "locate_points_per_s": round(_rate(lambda: g.locate(p), len(p))),
        "cart_to_sac_points_per_s": round(_rate(lambda: g.cart_to_sac(p, k), len(p))),
        "sac_to_cart_points_per_s": round(_rate(lambda: g.sac_to_cart(mu, k), len(p))),
    }
