"""Small helpers shared by tests."""

from __future__ import annotations

import numpy as np


def random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` uniformly distributed unit vectors ``(n, 3)``."""
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)
