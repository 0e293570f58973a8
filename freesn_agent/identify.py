"""Magnetic module identification (paper Sec. III-C, Fig. 6): strut-side encoder, node-side decoder.

The strut sends a short frame to the node it touches by moving its magnet array: the lifter
retracts the magnets by ``swing_height`` for a ``1`` and returns them to the rest height for a
``0``; the node reads the field magnitude of the sensor nearest to the tracked array and slices the
bits.  The paper's frame is two start bits, the magnet-side bit and the strut id ("01001101" in
Fig. 6); it has no error detection.  Here a CRC-4 (ITU, x⁴+x+1, as in G.704) over the side and id
bits follows the id, which detects every single- and double-bit error and every burst of ≤ 4 bits
and lets through only 1/16 of random garbage.  The bit rate is a parameter (default
``SPEC.bit_rate`` ≈ 2 bit/s, limited by the 0.87 mm/s lifter).

Frame (MSB first)::

    0 1 | side | id (id_bits) | crc4(side ‖ id)

Idle is the rest height (``0``), so the first start bit is indistinguishable from idle and the
second one (the first retraction) marks the frame; the two start bits also give the decoder its two
reference levels (``0`` and ``1``) whatever the absolute field and the sign of the swing.

Both classes are sans-IO: they take ``now`` (s) and data and return data.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass

from .ids import Side
from .spec import SPEC, ModuleSpec

CRC4_POLY_REFLECTED = 0xC  # x^4 + x + 1 (CRC-4/G-704: poly 0x3, init 0, refin/refout)


def crc4(bits: list[int]) -> int:
    """CRC-4/G-704 (ITU) of a bit sequence in transmission order, 0..15.

    Reflected register: bytes fed LSB first give the catalogue check value 0x7 for "123456789".
    """
    reg = 0
    for b in bits:
        reg ^= b & 1
        reg = (reg >> 1) ^ CRC4_POLY_REFLECTED if reg & 1 else reg >> 1
    return reg


@dataclass(frozen=True)
class BitFrameFormat:
    """Frame layout and timing shared by encoder and decoder.

    ``bit_rate`` bit/s; ``swing_height`` (m) the lifter retraction for a ``1``; ``lifter_speed``
    (m/s) how fast the magnets move (the edge takes ``swing_height / lifter_speed`` s);
    ``gap_bits`` idle bits between repeated frames.
    """

    id_bits: int = 8
    bit_rate: float = SPEC.bit_rate
    swing_height: float = 0.3e-3
    lifter_speed: float = SPEC.lifter_speed
    gap_bits: int = 3

    def __post_init__(self) -> None:
        if not 1 <= self.id_bits <= 24:
            raise ValueError("id_bits must be in 1..24")
        if not self.bit_rate > 0:
            raise ValueError("bit_rate must be > 0")
        if self.swing_height / self.lifter_speed > 0.9 / self.bit_rate:
            raise ValueError(
                "bit_rate too high for the lifter: one edge takes "
                f"{self.swing_height / self.lifter_speed:.3f} s of a {1 / self.bit_rate:.3f} s bit"
            )

    @property
    def n_bits(self) -> int:
        """Bits in one frame: 2 start + 1 side + id + 4 CRC."""
        return 3 + self.id_bits + 4

    @property
    def bit_period(self) -> float:
        return 1.0 / self.bit_rate

    @property
    def frame_duration(self) -> float:
        """Seconds for one frame plus its trailing idle gap."""
        return (self.n_bits + self.gap_bits) * self.bit_period

    @property
    def edge_time(self) -> float:
        """Seconds the lifter needs for one edge (rest ↔ retracted)."""
        return self.swing_height / self.lifter_speed

    @classmethod
    def from_spec(cls, spec: ModuleSpec = SPEC, **kw: float | int) -> BitFrameFormat:
        return cls(bit_rate=spec.bit_rate, lifter_speed=spec.lifter_speed, **kw)  # type: ignore[arg-type]


DEFAULT_FORMAT = BitFrameFormat()


def encode_frame(strut_id: int, side: Side, fmt: BitFrameFormat = BitFrameFormat()) -> list[int]:
    """Bits of the identification frame for ``strut_id``'s ``side`` connector."""
    if not 0 <= strut_id < (1 << fmt.id_bits):
        raise ValueError(f"strut_id {strut_id} does not fit in {fmt.id_bits} bits")
    payload = [int(side)] + [(strut_id >> (fmt.id_bits - 1 - i)) & 1 for i in range(fmt.id_bits)]
    c = crc4(payload)
    return [0, 1, *payload, *[(c >> (3 - i)) & 1 for i in range(4)]]


def parse_frame(bits: list[int], fmt: BitFrameFormat = BitFrameFormat()) -> tuple[int, Side] | None:
    """(strut_id, side) of a received frame, or ``None`` if the start bits or the CRC are wrong."""
    if len(bits) != fmt.n_bits or bits[0] != 0 or bits[1] != 1:
        return None
    payload = bits[2 : 3 + fmt.id_bits]
    crc_rx = 0
    for b in bits[3 + fmt.id_bits :]:
        crc_rx = (crc_rx << 1) | (b & 1)
    if crc4(payload) != crc_rx:
        return None
    sid = 0
    for b in payload[1:]:
        sid = (sid << 1) | (b & 1)
    return sid, Side(payload[0])


class BitEncoder:
    """Strut side: turns a frame into a magnet-height schedule for one lifter.

    ``rest_height`` (m) is the magnet height while idle (the connected height, ≈ 0).  After
    :meth:`start` the frame is sent ``repeats`` times (``0`` = until :meth:`stop`), each followed by
    ``gap_bits`` idle bits, so a decoder that starts late catches the next repetition.
    """

    def __init__(
        self,
        strut_id: int,
        side: Side,
        fmt: BitFrameFormat = BitFrameFormat(),
        rest_height: float = 0.0,
        repeats: int = 0,
    ) -> None:
        self.fmt = fmt
        self.side = side
        self.bits = encode_frame(strut_id, side, fmt)
        self.rest_height = rest_height
        self.repeats = repeats
        self._t0: float | None = None

    @property
    def active(self) -> bool:
        return self._t0 is not None

    def start(self, now: float) -> None:
        """Begin sending at ``now`` (s); no effect while already sending."""
        if self._t0 is None:
            self._t0 = now

    def stop(self) -> None:
        self._t0 = None

    def bit_at(self, now: float) -> int:
        """The bit being sent at ``now`` (0 while idle); ends the schedule after ``repeats``."""
        if self._t0 is None:
            return 0
        per = self.fmt.n_bits + self.fmt.gap_bits
        k = math.floor((now - self._t0) * self.fmt.bit_rate)
        if k < 0:
            return 0
        if self.repeats and k >= per * self.repeats:
            self._t0 = None
            return 0
        k %= per
        return self.bits[k] if k < self.fmt.n_bits else 0

    def target_height(self, now: float) -> float:
        """Magnet height (m) the lifter should move to at ``now``: rest, or rest + swing for 1."""
        return self.rest_height + self.fmt.swing_height * self.bit_at(now)

    def schedule(self, t0: float) -> list[tuple[float, float]]:
        """One frame as (time s, target height m) steps starting at ``t0``, ending at rest."""
        out = []
        for k, b in enumerate(self.bits):
            out.append((t0 + k * self.fmt.bit_period, self.rest_height + b * self.fmt.swing_height))
        out.append((t0 + self.fmt.n_bits * self.fmt.bit_period, self.rest_height))
        return out


@dataclass
class DecodedFrame:
    strut_id: int
    side: Side
    t_start: float  # s, estimated start of the first retraction (second start bit)
    swing: float  # T, level(1) − level(0) measured on the start bits


class BitDecoder:
    """Node side: slices one track's nearest-sensor field magnitude |B| (T) into frames.

    Feed ``(now, magnitude)`` at ≥ 8 samples per bit (20 Hz at 2 bit/s).  While idle the decoder
    keeps a baseline (median of the last bit); a departure of more than ``detect`` (T) in either
    direction, on two consecutive samples, starts a frame.  The edge time is refined as the crossing
    of the mid level between baseline and the first retracted bit; each bit is the mean of the
    samples in ``window`` (fractions of the bit period, after the lifter edge) compared against the
    two start-bit levels.  Returns a :class:`DecodedFrame` when one passes the CRC; rejected frames
    are counted in ``crc_errors``.
    """

    def __init__(
        self,
        fmt: BitFrameFormat = BitFrameFormat(),
        detect: float = 0.4e-3,
        window: tuple[float, float] = (0.72, 0.98),
        min_swing: float = 0.25e-3,
    ) -> None:
        self.fmt = fmt
        self.detect = detect
        self.window = window
        self.min_swing = min_swing
        self.frames = 0
        self.crc_errors = 0
        self.weak = 0
        self._hist: deque[tuple[float, float]] = deque()
        self._collect: list[tuple[float, float]] | None = None
        self._t_edge = 0.0
        self._above = 0
        self._holdoff_until = -math.inf

    def reset(self) -> None:
        """Forget everything (e.g. the nearest sensor changed)."""
        self._hist.clear()
        self._collect = None
        self._above = 0

    def _baseline(self, before: float) -> float | None:
        vals = sorted(m for t, m in self._hist if t <= before)
        if len(vals) < 3:
            return None
        return vals[len(vals) // 2]

    def feed(self, now: float, magnitude: float) -> DecodedFrame | None:
        T = self.fmt.bit_period
        if self._collect is not None:
            self._collect.append((now, magnitude))
            end = self._t_edge + (self.fmt.n_bits - 1) * T + 0.5 * self.fmt.edge_time
            if now >= end + self.window[1] * T:
                return self._finish()
            return None
        self._hist.append((now, magnitude))
        while self._hist and self._hist[0][0] < now - 1.5 * T:
            self._hist.popleft()
        if now < self._holdoff_until:
            return None
        base = self._baseline(now - 0.25 * T)
        if base is None:
            return None
        if abs(magnitude - base) > self.detect:
            self._above += 1
        else:
            self._above = 0
        if self._above >= 2:
            self._above = 0
            self._t_edge = self._hist[-2][0]
            self._collect = list(self._hist)
        return None

    def _mean(self, pts: list[tuple[float, float]], t0: float, t1: float) -> float | None:
        vals = [m for t, m in pts if t0 <= t <= t1]
        return sum(vals) / len(vals) if vals else None

    def _finish(self) -> DecodedFrame | None:
        pts = self._collect or []
        self._collect = None
        T = self.fmt.bit_period
        w0, w1 = self.window
        # reference levels: idle/first start bit before the edge, retracted second start bit after
        l0 = self._mean(pts, self._t_edge - 0.9 * T, self._t_edge - 0.1 * T)
        l1 = self._mean(pts, self._t_edge + 0.3 * T, self._t_edge + 0.6 * T)
        if l0 is None or l1 is None or abs(l1 - l0) < self.min_swing:
            self.weak += 1
            self._holdoff_until = pts[-1][0] if pts else -math.inf
            return None
        # refine the edge: first crossing of the mid level near the detection (linear interp.)
        mid = 0.5 * (l0 + l1)
        sgn = 1.0 if l1 > l0 else -1.0
        t_mid = self._t_edge
        for (ta, ma), (tb, mb) in itertools.pairwise(pts):
            if ta < self._t_edge - 0.5 * T:
                continue
            if sgn * (ma - mid) < 0 <= sgn * (mb - mid):
                t_mid = ta + (tb - ta) * (mid - ma) / (mb - ma) if mb != ma else tb
                break
        t_b = t_mid - 0.5 * self.fmt.edge_time  # start of the second start bit
        l1 = self._mean(pts, t_b + w0 * T, t_b + w1 * T) or l1
        bits = [0, 1]
        for k in range(2, self.fmt.n_bits):
            s = t_b + (k - 1) * T
            m = self._mean(pts, s + w0 * T, s + w1 * T)
            if m is None:
                bits.append(0)
                continue
            bits.append(1 if abs(m - l1) < abs(m - l0) else 0)
        self.frames += 1
        # the frame ends at rest; wait for the lifter to settle before looking for the next one
        self._holdoff_until = t_b + (self.fmt.n_bits - 1) * T + self.fmt.edge_time
        self._hist.clear()
        got = parse_frame(bits, self.fmt)
        if got is None:
            self.crc_errors += 1
            return None
        return DecodedFrame(strut_id=got[0], side=got[1], t_start=t_b, swing=l1 - l0)
