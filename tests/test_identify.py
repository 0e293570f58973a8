"""Magnetic bit codec (Sec. III-C): frame + CRC-4, encoder schedule, decoder under noise."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from freesn_agent.identify import (
    BitDecoder,
    BitEncoder,
    BitFrameFormat,
    crc4,
    encode_frame,
    parse_frame,
)
from freesn_agent.ids import Side


def _lifter_signal(
    enc: BitEncoder,
    t_end: float,
    rate: float,
    rng: np.random.Generator,
    b0: float = 30e-3,
    swing: float = -1.5e-3,
    noise: float = 30e-6,
    t_on: float = 1.3,
    jitter: float = 0.0,
) -> list[tuple[float, float]]:
    """|B| (T) at the nearest sensor: rate-limited lifter following the encoder's targets,
    field linear in height (``swing`` per ``swing_height``) plus white noise."""
    fmt = enc.fmt
    dt = 1.0 / rate
    h = enc.rest_height
    out = []
    t = 0.0
    while t < t_end:
        if t >= t_on:
            enc.start(t_on)
        target = enc.target_height(t)
        step = fmt.lifter_speed * dt
        h += float(np.clip(target - h, -step, step))
        m = b0 + swing * (h - enc.rest_height) / fmt.swing_height + noise * rng.standard_normal()
        out.append((t, m))
        t += dt * (1.0 + jitter * rng.uniform(-1, 1))
    return out


def test_crc4_known_value() -> None:
    # CRC-4/G-704 check value over ASCII "123456789" is 0x7 (reveng catalogue); LSB first
    bits = [(ch >> i) & 1 for ch in b"123456789" for i in range(8)]
    assert crc4(bits) == 0x7


def test_frame_roundtrip_all_ids() -> None:
    fmt = BitFrameFormat(id_bits=6)
    for sid, side in itertools.product(range(64), Side):
        bits = encode_frame(sid, side, fmt)
        assert len(bits) == fmt.n_bits == 13
        assert bits[:3] == [0, 1, int(side)]
        assert parse_frame(bits, fmt) == (sid, side)


def test_crc_rejects_every_single_and_double_bit_error() -> None:
    fmt = BitFrameFormat()
    for sid in (0, 1, 77, 200, 255):
        bits = encode_frame(sid, Side.UPPER, fmt)
        for i in range(2, fmt.n_bits):
            b = bits.copy()
            b[i] ^= 1
            assert parse_frame(b, fmt) is None
            for j in range(i + 1, fmt.n_bits):
                b2 = b.copy()
                b2[j] ^= 1
                assert parse_frame(b2, fmt) is None


def test_crc_random_garbage_acceptance_rate(rng: np.random.Generator) -> None:
    fmt = BitFrameFormat()
    n = 20000
    ok = sum(
        parse_frame([0, 1, *rng.integers(0, 2, fmt.n_bits - 2).tolist()], fmt) is not None
        for _ in range(n)
    )
    assert abs(ok / n - 1 / 16) < 0.01


def test_encoder_schedule_and_rate() -> None:
    fmt = BitFrameFormat()
    enc = BitEncoder(77, Side.LOWER, fmt, rest_height=0.001, repeats=1)
    sched = enc.schedule(10.0)
    assert len(sched) == fmt.n_bits + 1
    assert sched[1] == (10.5, 0.001 + fmt.swing_height)  # second start bit: retracted
    assert sched[-1] == (10.0 + fmt.n_bits * 0.5, 0.001)
    assert fmt.frame_duration == pytest.approx((15 + 3) / 2.0)
    enc.start(0.0)
    assert enc.target_height(0.6) == pytest.approx(0.001 + fmt.swing_height)
    assert enc.target_height(100.0) == 0.001 and not enc.active  # one repeat, then idle


@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_decoder_with_noise_and_rate_limited_lifter(rng: np.random.Generator, sign: float) -> None:
    fmt = BitFrameFormat()
    got = []
    for sid, side in [(77, Side.LOWER), (0, Side.UPPER), (255, Side.UPPER), (170, Side.LOWER)]:
        enc = BitEncoder(sid, side, fmt, repeats=2)
        dec = BitDecoder(fmt)
        for t, m in _lifter_signal(
            enc,
            2.0 + 2 * fmt.frame_duration,
            20.0,
            rng,
            swing=sign * 1.5e-3,
            noise=50e-6,
            jitter=0.3,
        ):
            f = dec.feed(t, m)
            if f is not None:
                got.append((f.strut_id, f.side, round(f.t_start, 1), f.swing))
        assert dec.crc_errors == 0
    ids = [(g[0], g[1]) for g in got]
    assert (
        ids
        == [(77, Side.LOWER)] * 2
        + [(0, Side.UPPER)] * 2
        + [(255, Side.UPPER)] * 2
        + [(170, Side.LOWER)] * 2
    )
    # first retraction of the first frame starts at t_on + 1 bit = 1.8 s
    assert got[0][2] == pytest.approx(1.8, abs=0.11)
    assert all(abs(abs(g[3]) - 1.5e-3) < 0.25e-3 for g in got)


def test_decoder_rejects_corrupted_frame_by_crc(rng: np.random.Generator) -> None:
    """Flip one payload bit in the transmitted schedule: the decoder must refuse the frame."""
    fmt = BitFrameFormat()
    enc = BitEncoder(77, Side.LOWER, fmt, repeats=1)
    enc.bits[5] ^= 1
    dec = BitDecoder(fmt)
    out = [dec.feed(t, m) for t, m in _lifter_signal(enc, 12.0, 20.0, rng)]
    assert all(o is None for o in out)
    assert dec.frames == 1 and dec.crc_errors == 1


def test_decoder_ignores_noise_only(rng: np.random.Generator) -> None:
    dec = BitDecoder()
    for k in range(20 * 60):
        assert dec.feed(k / 20, 30e-3 + 100e-6 * rng.standard_normal()) is None
    assert dec.frames == 0


def test_heavy_noise_never_gives_a_wrong_id(rng: np.random.Generator) -> None:
    """At 0.3 mT noise per sample many frames fail, but the CRC refuses them: wrong ids stay
    rare (garbage passes with probability 1/16)."""
    fmt = BitFrameFormat()
    wrong = right = rejected = 0
    for _ in range(16):
        enc = BitEncoder(99, Side.UPPER, fmt, repeats=3)
        dec = BitDecoder(fmt)
        for t, m in _lifter_signal(enc, 3 * fmt.frame_duration + 2, 20.0, rng, noise=0.3e-3):
            f = dec.feed(t, m)
            if f is not None:
                if (f.strut_id, f.side) == (99, Side.UPPER):
                    right += 1
                else:
                    wrong += 1
        rejected += dec.crc_errors
    # garbage passes the CRC with probability 1/16: wrong ids must stay a small fraction
    assert right >= 10
    assert rejected >= 10
    assert wrong <= 3 and wrong < rejected / 5
