"""Localizer pieces that need no trained model: features, SAC decoding, NMS, tracker."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freesn_agent.errors import ConfigError
from freesn_agent.frames import frames
from freesn_agent.grid import grid, site_bits
from freesn_agent.localizer.features import (
    N_FEATURES,
    Normalisation,
    check_mask,
    check_readings,
    features,
)
from freesn_agent.localizer.postprocess import Detections, decode, nms, sac_to_cart
from freesn_agent.localizer.tracker import Tracker
from freesn_agent.quat import central_angle
from tests.helpers import random_unit


def test_features_match_vertex_frames_and_normalisation(rng: np.random.Generator) -> None:
    b = rng.normal(0.0, 2e-3, (5, 42, 3))
    norm = Normalisation(b0=1e-3, scale=0.7)
    f, alive = features(b, None, norm)
    assert f.shape == (5, 80, N_FEATURES) and f.dtype == np.float32
    ref = np.arcsinh(frames().sensor_to_vertex(b) / 1e-3).reshape(5, 80, 9) * 0.7
    np.testing.assert_allclose(f[..., :9], ref, rtol=1e-5, atol=1e-5)
    assert alive.all() and np.all(f[..., 9:12] == 1.0)
    np.testing.assert_array_equal(f[0, :, 12:], grid().one_hot_types)


def test_dead_and_nan_sensors_are_zeroed_and_flagged(rng: np.random.Generator) -> None:
    b = rng.normal(0.0, 2e-3, (2, 42, 3))
    b[0, 7, 1] = np.nan
    dead = np.zeros((2, 42), dtype=bool)
    dead[1, 3] = True
    f, alive = features(b, dead, Normalisation())
    assert not alive[0, 7] and not alive[1, 3] and alive.sum() == 84 - 2
    assert np.all(np.isfinite(f))
    tri = grid().triangles
    for s, site in ((0, 7), (1, 3)):
        k, v = np.nonzero(tri == site)
        assert len(k) >= 5
        for kk, vv in zip(k, v, strict=True):
            assert np.all(f[s, kk, 3 * vv : 3 * vv + 3] == 0.0)
            assert f[s, kk, 9 + vv] == 0.0
    # other vertices keep their values
    assert np.count_nonzero(f[..., 9:12] == 0.0) == len(np.nonzero(tri == 7)[0]) + len(
        np.nonzero(tri == 3)[0]
    )


def test_one_frame_mask_and_sensor_bits(rng: np.random.Generator) -> None:
    """A (42,) dead mask for one frame gives the same features as its (1, 42) form, and
    ``site_bits`` (a report's ``sensor_ok``) sets bit m exactly for the live sensors m."""
    b = rng.normal(0.0, 2e-3, (1, 42, 3))
    dead = rng.random(42) < 0.2
    m = check_mask(dead, 1)
    assert m is not None and m.shape == (1, 42) and np.array_equal(m[0], dead)
    f1, a1 = features(b, m, Normalisation())
    f2, a2 = features(b, dead[None].copy(), Normalisation())
    assert np.array_equal(f1, f2) and np.array_equal(a1, a2)
    assert site_bits(~dead) == sum(1 << k for k in range(42) if not dead[k])
    assert (
        site_bits(np.ones(42, dtype=bool)) == (1 << 42) - 1 and site_bits(~np.ones(42, bool)) == 0
    )


def test_bad_shapes_raise_config_error() -> None:
    with pytest.raises(ConfigError, match=r"\(42, 3\)"):
        check_readings(np.zeros((41, 3)), batch=False)
    with pytest.raises(ConfigError, match=r"\(B, 42, 3\)"):
        check_readings(np.zeros((42, 3)), batch=True)
    with pytest.raises(ConfigError, match="dead_mask"):
        check_mask(np.zeros(40, dtype=bool), 1)
    assert check_mask(np.zeros(42, dtype=bool), 3).shape == (3, 42)  # type: ignore[union-attr]


def test_sac_decoding_matches_eq3_and_round_trips(rng: np.random.Generator) -> None:
    g = grid()
    p = random_unit(rng, 500)
    k = g.locate(p)
    mu = g.cart_to_sac(p, k)
    np.testing.assert_allclose(sac_to_cart(mu, k), p, atol=1e-12)
    np.testing.assert_allclose(sac_to_cart(mu, k), g.sac_to_cart(mu, k), atol=1e-12)
    # a point just outside a triangle (negative SAC component) decodes too: training labels it
    nb = g.adjacency_edge[k, 0]
    mu_nb = g.cart_to_sac(p, nb)
    close = np.einsum("nc,nec->ne", p, g.edge_normals[nb]).min(-1) > -math.sin(math.radians(3))
    assert close.sum() > 5
    np.testing.assert_allclose(sac_to_cart(mu_nb[close], nb[close]), p[close], atol=1e-9)
    # vertices of the SAC simplex are the triangle's vertices
    np.testing.assert_allclose(sac_to_cart(np.eye(3), np.full(3, 17)), g.vertex_positions[17])


def _border_output(p: np.ndarray, c1: float, c2: float) -> tuple[np.ndarray, int, int]:
    """Network output (80, 4) with the same centre ``p`` claimed by two neighbours."""
    g = grid()
    k1 = int(g.locate(p))
    k2 = int(g.adjacency_edge[k1, 0])
    out = np.zeros((80, 4), dtype=np.float32)
    out[:, 1:] = 1.0 / 3.0
    out[k1, 0], out[k1, 1:] = c1, g.cart_to_sac(p, k1)
    out[k2, 0], out[k2, 1:] = c2, g.cart_to_sac(p, k2)
    return out, k1, k2


def test_nms_merges_duplicates_across_a_triangle_border() -> None:
    g = grid()
    k = 5
    v = g.vertex_positions[k]
    mid = v[1] + v[2]  # on the edge opposite vertex 0 -> neighbour adjacency_edge[k, 0]
    p = 0.98 * mid / np.linalg.norm(mid) + 0.02 * v[0]
    p /= np.linalg.norm(p)
    out, k1, k2 = _border_output(p, 0.97, 0.95)
    det = decode(out)
    assert len(det) == 1
    assert det.triangle[0] == k1 and det.score[0] == pytest.approx(0.97)
    assert central_angle(det.p_n[0], p) < 1e-5
    # both above threshold but far apart -> both kept; below threshold -> dropped
    q = -p
    kq = int(g.locate(q))
    out[kq, 0], out[kq, 1:] = 0.93, g.cart_to_sac(q, kq)
    assert len(decode(out)) == 2
    out[k1, 0] = out[k2, 0] = 0.5
    assert len(decode(out)) == 1


def test_nms_keeps_arrays_exactly_min_angle_apart(rng: np.random.Generator) -> None:
    p = random_unit(rng, 1)[0]
    axis = np.cross(p, [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    ang = math.radians(55.5)
    q = p * math.cos(ang) + np.cross(axis, p) * math.sin(ang)
    keep = nms(np.stack([p, q]), np.array([0.95, 0.99]))
    assert list(keep) == [1, 0]
    keep = nms(np.stack([p, q]), np.array([0.95, 0.99]), min_angle=math.radians(60))
    assert list(keep) == [1]
    # two arrays at the smallest separation (55°) whose estimates came out 2° too close: the
    # default NMS (45°, postprocess docstring) keeps both; the paper's 55° would drop one
    ang = math.radians(53.0)
    q = p * math.cos(ang) + np.cross(axis, p) * math.sin(ang)
    assert len(nms(np.stack([p, q]), np.array([0.95, 0.99]))) == 2
    assert len(nms(np.stack([p, q]), np.array([0.95, 0.99]), math.radians(55.0))) == 1


def test_empty_output_gives_no_detections() -> None:
    out = np.zeros((80, 4), dtype=np.float32)
    det = decode(out)
    assert len(det) == 0 and det.p_n.shape == (0, 3)


def _rot(p: np.ndarray, axis: np.ndarray, a: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return (
        p * math.cos(a)
        + np.cross(axis, p) * math.sin(a)
        + axis * np.dot(axis, p) * (1 - math.cos(a))
    )


def test_tracker_keeps_identities_and_reports_appear_vanish(rng: np.random.Generator) -> None:
    g = grid()
    start = g.sites[:5]  # icosahedron vertices: ≥ 63° apart
    axes = random_unit(rng, 5)
    tr = Tracker(max_angular_speed=0.5, vanish_after_s=0.3)
    ids: dict[int, int] = {}
    dt = 0.05
    for step in range(100):
        t = step * dt
        p = np.array([_rot(start[i], axes[i], 0.2 * t) for i in range(5)])
        p += rng.normal(0.0, 0.004, p.shape)  # ~0.2° localisation noise
        order = rng.permutation(5)  # detections arrive in any order
        ev = tr.update(t, p[order], np.full(5, 0.99))
        if step == 0:
            assert sorted(e.kind for e in ev) == ["appear"] * 5
            for e in ev:
                j = int(np.argmax(p[order] @ e.p_n))
                ids[int(order[j])] = e.track_id
        else:
            assert all(e.kind == "move" for e in ev) and len(ev) == 5
            for e in ev:
                j = int(order[int(np.argmax(p[order] @ e.p_n))])
                assert ids[j] == e.track_id
    assert len(tr.tracks) == 5
    # array 2 leaves; it vanishes after vanish_after_s, the others keep their ids
    t_end = 100 * dt
    keep = [0, 1, 3, 4]
    p_last = np.array([_rot(start[i], axes[i], 0.2 * t_end) for i in keep])
    kinds = []
    for j in range(10):
        t = t_end + j * dt
        ev = tr.update(t, p_last)
        kinds += [(e.kind, e.track_id) for e in ev if e.kind != "move"]
    assert kinds == [("vanish", ids[2])]
    assert sorted(t.track_id for t in tr.tracks) == sorted(ids[i] for i in keep)
    # a new array appears with a fresh id
    new = -g.sites[0]
    ev = tr.update(t_end + 1.0, np.vstack([p_last, new]))
    appear = [e for e in ev if e.kind == "appear"]
    assert len(appear) == 1 and appear[0].track_id == 5


def test_tracker_gate_rejects_jumps_and_checks_input() -> None:
    tr = Tracker(max_angular_speed=0.2, vanish_after_s=1.0, gate_margin=math.radians(2))
    p = np.array([[0.0, 0.0, 1.0]])
    tr.update(0.0, p)
    far = np.array([[math.sin(0.3), 0.0, math.cos(0.3)]])  # 17° in 0.1 s: faster than 0.2 rad/s
    ev = tr.update(0.1, far)
    assert [e.kind for e in ev] == ["appear"]
    assert len(tr.tracks) == 2
    with pytest.raises(ConfigError, match="backwards"):
        tr.update(0.05, p)
    with pytest.raises(ConfigError, match="score"):
        tr.update(0.2, p, [0.9, 0.9])
    with pytest.raises(ConfigError):
        Tracker(max_angular_speed=0.0)
    det = Detections(p, np.array([0.95]), np.array([3]))
    ev = tr.update(0.2, det)
    assert [e.kind for e in ev] == ["move"] and ev[0].track_id == 0
