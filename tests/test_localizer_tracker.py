"""Tracker under a turning node frame (freesn_agent/localizer/tracker.py): arrays that hold their
directions in W while the node sphere rolls under them move over the node together; with the
node's gyro rotation the tracker keeps every identity, without it a sudden tip loses them."""

from __future__ import annotations

import math

import numpy as np

from freesn_agent import quat
from freesn_agent.localizer.tracker import Tracker

FRAME_S = 0.05  # 20 Hz localizer


def _directions(rng: np.random.Generator, n: int) -> np.ndarray:
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def _tip(
    rate_deg_s: float, use_gyro: bool, seed: int, frames: int = 30
) -> tuple[Tracker, int, int, float]:
    """Three arrays fixed in W; the node at rest, then turning at ``rate_deg_s`` about a random
    axis from frame 5 (a tip: no ramp).  Localisation noise 0.5° per axis.  Returns the tracker,
    the number of ``appear`` events after the first frame, ``vanish`` events, and the largest
    angle (rad) between a track and its array's true direction (node frame)."""
    rng = np.random.default_rng(seed)
    p_w = _directions(rng, 3)
    axis = _directions(rng, 1)[0]
    tr = Tracker(vanish_after_s=1.0)
    q_w_n = np.array([1.0, 0.0, 0.0, 0.0])
    appear = vanish = 0
    worst = 0.0
    for k in range(frames):
        w = math.radians(rate_deg_s) if k >= 5 else 0.0
        dq = quat.from_rotvec(axis * w * FRAME_S)  # the gyro's integral over the frame
        q_w_n = quat.mul(q_w_n, dq)
        p_n = quat.rotate(quat.conj(q_w_n), p_w)
        noisy = p_n + rng.normal(scale=math.radians(0.5), size=p_n.shape)
        ev = tr.update(k * FRAME_S, noisy, q_prev_now=dq if use_gyro else None)
        if k:
            appear += sum(e.kind == "appear" for e in ev)
            vanish += sum(e.kind == "vanish" for e in ev)
        for t in tr.tracks:
            worst = max(worst, float(np.min(np.arccos(np.clip(p_n @ t.p_n, -1.0, 1.0)))))
    return tr, appear, vanish, worst


def test_gyro_rotation_keeps_tracks_through_a_sudden_tip() -> None:
    for seed in range(5):
        tr, appear, vanish, worst = _tip(200.0, use_gyro=True, seed=seed)
        assert appear == 0 and vanish == 0, (seed, appear, vanish)
        assert [t.track_id for t in tr.tracks] == [0, 1, 2]
        assert worst < math.radians(3.0)  # the fixes follow the arrays (noise only)


def test_without_the_gyro_a_sudden_tip_loses_the_tracks() -> None:
    # 200°/s is 10° a frame, over the gate (1 rad/s · 0.05 s + 5° = 7.9°) at the first frame
    lost = sum(_tip(200.0, use_gyro=False, seed=s)[1] for s in range(5))
    assert lost >= 5 * 3


def test_rotate_frame_is_exact_for_fixed_arrays_and_carries_omega() -> None:
    rng = np.random.default_rng(7)
    p_w = _directions(rng, 4)
    tr = Tracker()
    tr.update(0.0, p_w)
    dq = quat.from_rotvec([0.0, 0.0, math.radians(30.0)])
    tr.tracks[0].omega = np.array([0.1, 0.0, 0.0])
    tr.rotate_frame(dq)
    want = quat.rotate(quat.conj(dq), p_w)
    got = np.array([t.p_n for t in tr.tracks])
    assert np.allclose(got, want, atol=1e-12)
    assert np.allclose(tr.tracks[0].omega, quat.rotate(quat.conj(dq), [0.1, 0.0, 0.0]))
    # the identity leaves them alone
    tr.rotate_frame([1.0, 0.0, 0.0, 0.0])
    assert np.allclose(np.array([t.p_n for t in tr.tracks]), want, atol=1e-12)


def test_an_array_hidden_next_to_another_is_occluded_not_lost() -> None:
    """Two arrays still, a third driven towards one of them and back (a free arm turning
    towards its node's base struts, Fig. 18): the localizer sees it only while it is ≥ 45°
    from the others (one detection for two closer ones).  The tracker keeps its identity while
    hidden, flags it, and gives it back its detection when it comes out; an array lifted off
    far from the others still vanishes."""
    rng = np.random.default_rng(3)
    a = np.array([1.0, 0.0, 0.0])
    b = np.array([0.0, 1.0, 0.0])
    tr = Tracker(vanish_after_s=1.0, occlusion_angle=math.radians(50.0))
    events = []
    flagged = 0
    for k in range(200):  # 10 s: the arm from 90° off a to 20° and back, 28°/s
        phase = math.radians(90.0 - 70.0 * (1.0 - abs(k - 100) / 100.0))
        arm = np.array([math.cos(phase), 0.0, math.sin(phase)])
        dets = [a, b] + ([arm] if phase >= math.radians(45.0) else [])
        noisy = np.array(dets) + rng.normal(scale=math.radians(0.3), size=(len(dets), 3))
        events += [e for e in tr.update(k * FRAME_S, noisy) if e.kind != "move"]
        flagged += any(t.occluded for t in tr.tracks)
    assert [e.kind for e in events] == ["appear"] * 3  # the first frame only
    assert [t.track_id for t in tr.tracks] == [0, 1, 2]
    assert not any(t.occluded for t in tr.tracks)
    assert 60 <= flagged <= 120  # hidden while under 45°: ≈ 90 frames
    # the arm's track has its array back
    assert float(tr.tracks[2].p_n @ np.array([0.0, 0.0, 1.0])) > 0.99
    # lifted off, alone: gone after vanish_after_s
    gone = []
    for k in range(200, 230):
        gone += [e for e in tr.update(k * FRAME_S, np.array([a, b])) if e.kind == "vanish"]
    assert [e.track_id for e in gone] == [2]


def test_predict_many_is_rodrigues_per_track() -> None:
    """The vectorised prediction equals the scalar Rodrigues rotation of each track, and a track
    without angular velocity keeps its fix exactly."""
    from freesn_agent.localizer.tracker import predict_many

    rng = np.random.default_rng(11)
    p = _directions(rng, 6)
    omega = np.cross(p, rng.normal(size=(6, 3))) * 0.3  # perpendicular to p, rad/s
    omega[2] = 0.0
    dt = rng.uniform(0.0, 0.2, 6)
    got = predict_many(p, omega, dt)
    for i in range(6):
        w = math.sqrt(float(omega[i] @ omega[i]))
        if w * dt[i] < 1e-12:
            assert np.array_equal(got[i], p[i])
            continue
        a, axis = w * dt[i], omega[i] / w
        ref = p[i] * math.cos(a) + np.cross(axis, p[i]) * math.sin(a)
        assert np.allclose(got[i], ref / np.linalg.norm(ref), atol=1e-15)


def test_ambiguous_gates_take_the_minimum_total_angle_pairing() -> None:
    """Two tracks 10° apart, two detections each inside both gates: the pairing is the one with
    the least total angle (7° + 6°), not the nearest-first one (4° + 17°)."""

    def at(deg: float) -> list[float]:
        return [math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.0]

    tr = Tracker(max_angular_speed=10.0)  # gate 10 · 0.05 s + 5° ≈ 33.6°
    tr.update(0.0, [at(0.0), at(10.0)])
    ev = tr.update(FRAME_S, [at(4.0), at(-7.0)])
    moves = {e.track_id: e.p_n for e in ev if e.kind == "move"}
    assert sorted(moves) == [0, 1] and not [e for e in ev if e.kind != "move"]
    assert np.allclose(moves[0], at(-7.0), atol=1e-12)
    assert np.allclose(moves[1], at(4.0), atol=1e-12)
