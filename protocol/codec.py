"""Datagram codec: fixed binary header, msgpack payload, HMAC tag (SPEC.md "Datagram layout").

::

    offset size  field
    0      2     magic  b"FS"
    2      1     version (1)
    3      1     type (message type byte, messages.MESSAGE_TYPES)
    4      1     key_id (which swarm key signed it)
    5      1     flags (bit 0 SIGNED, other bits 0)
    6      2     src  packed ModuleId (kind << 12 | num), big-endian
    8      2     dst  packed ModuleId
    10     4     epoch   u32 big-endian (sender boot epoch)
    14     8     counter u64 big-endian (per sender and epoch, +1 per datagram)
    22     n     payload: one msgpack array, the message fields in order
    22+n   16    tag = HMAC-SHA256(key, bytes[0 : 22+n])[:16]   (present iff SIGNED)

Every datagram is at most ``MAX_DATAGRAM`` = 1,200 bytes, so at most ``MAX_PAYLOAD`` = 1,162
bytes of payload.  Floats are packed as float32 (see :mod:`protocol.messages`).

The receive side is split so that nothing is parsed before it is authenticated:
:func:`parse_frame` checks only length, magic, version and the SIGNED flag; the link then checks
the tag (:meth:`KeyRing.verify`), the addressing and the replay window, and only then
:func:`decode_payload` runs msgpack with strict limits and the message validators.  Every failure
raises a :class:`~protocol.errors.ProtocolError` subclass whose ``reason`` is the drop counter.
"""

from __future__ import annotations

import hmac
import struct
from collections.abc import Sequence
from typing import Any, NamedTuple

import msgpack

from .errors import (
    BadMagic,
    BadTag,
    Malformed,
    MessageTooLarge,
    Oversized,
    ProtocolError,
    Truncated,
    UnknownKey,
    UnknownType,
    Unsigned,
    UnsupportedVersion,
)
from .messages import (
    MAX_LIST,
    MESSAGE_TYPES,
    BehaviourState,
    Message,
    ModuleId,
    ModuleState,
    PoseRecord,
    StateSnapshot,
    TopologyEdge,
)
from .signing import TAG_LEN, KeyRing, SwarmKey

MAGIC = b"FS"
VERSION = 1
#: versions this implementation decodes
SUPPORTED_VERSIONS = frozenset({1})
FLAG_SIGNED = 0x01
MAX_DATAGRAM = 1200
HEADER = struct.Struct(">2sBBBBHHIQ")
HEADER_LEN = HEADER.size  # 22
OVERHEAD = HEADER_LEN + TAG_LEN  # 38
MAX_PAYLOAD = MAX_DATAGRAM - OVERHEAD  # 1162

#: msgpack decoder limits (a payload is a few nested arrays of numbers and short strings)
MAX_STR_LEN = 128
MAX_BIN_LEN = 0
MAX_ARRAY_LEN = 64
MAX_MAP_LEN = 0
MAX_EXT_LEN = 0

_packer = msgpack.Packer(use_single_float=True, autoreset=True)
_tuple_new: Any = tuple.__new__


class Frame(NamedTuple):
    """A datagram split by :func:`parse_frame`; nothing in it is authenticated yet."""

    version: int
    type: int
    key_id: int
    flags: int
    src: int  # packed module id
    dst: int
    epoch: int
    counter: int
    signed: memoryview  # header + payload: the bytes the tag covers
    payload: memoryview
    tag: memoryview


def encode_payload(msg: Message) -> bytes:
    """The msgpack payload of ``msg`` (float32 floats)."""
    out: bytes = _packer.pack(msg.to_wire())
    return out


def encode(
    msg: Message,
    *,
    src: ModuleId,
    dst: ModuleId,
    epoch: int,
    counter: int,
    key: SwarmKey | KeyRing | None,
) -> bytes:
    """Encode and sign one datagram.  ``key=None`` builds an *unsigned* datagram (refused by every
    receiver; for diagnostics and tests only).

    Raises :class:`~protocol.errors.MessageTooLarge` (a ``ValueError``) when the datagram would
    exceed ``MAX_DATAGRAM``, naming the message and its size -- nothing is sent.
    """
    if key is not None:
        sk = key.send_key if isinstance(key, KeyRing) else key
        return encode_signed(msg, src.packed, dst.packed, epoch, counter, sk)
    payload: bytes = _packer.pack(msg.to_wire())
    if len(payload) + HEADER_LEN > MAX_DATAGRAM:
        raise _too_large(msg, len(payload) + HEADER_LEN, len(payload))
    raw: bytes = (
        HEADER.pack(MAGIC, VERSION, msg.TYPE, 0, 0, src.packed, dst.packed, epoch, counter)
        + payload
    )
    return raw


def _too_large(msg: Message, n: int, payload: int) -> MessageTooLarge:
    return MessageTooLarge(
        f"{type(msg).__name__} encodes to {n} bytes, over the {MAX_DATAGRAM}-byte datagram "
        f"limit (payload {payload} > {MAX_PAYLOAD}); split it (StateSnapshot: use "
        f"snapshot_chunks) or send fewer elements"
    )


def encode_signed(
    msg: Message, src: int, dst: int, epoch: int, counter: int, key: SwarmKey
) -> bytes:
    """:func:`encode` with packed ids and one key, positionally (the link's send path)."""
    return sign_payload(msg.TYPE, signable_payload(msg), src, dst, epoch, counter, key)


def signable_payload(msg: Message) -> bytes:
    """The payload of ``msg`` (:func:`encode_payload`), refused with
    :class:`~protocol.errors.MessageTooLarge` when it cannot fit a datagram."""
    payload: bytes = _packer.pack(msg.to_wire())
    if len(payload) > MAX_PAYLOAD:
        raise _too_large(msg, len(payload) + OVERHEAD, len(payload))
    return payload


def sign_payload(
    mtype: int, payload: bytes, src: int, dst: int, epoch: int, counter: int, key: SwarmKey
) -> bytes:
    """One signed datagram around a :func:`signable_payload` of a message of type ``mtype``:
    the same bytes as :func:`encode_signed` (a link sending one message to several receivers
    packs it once; each copy has its own header and tag)."""
    head = (
        HEADER.pack(MAGIC, VERSION, mtype, key.key_id, FLAG_SIGNED, src, dst, epoch, counter)
        + payload
    )
    out: bytes = head + key.tag(head)
    return out


def parse_frame(data: bytes | bytearray | memoryview) -> Frame:
    """Split a received datagram; checks length, magic, version and the SIGNED flag only.

    Raises :class:`Oversized`, :class:`Truncated`, :class:`BadMagic`, :class:`UnsupportedVersion`
    or :class:`Unsigned`.
    """
    n = len(data)
    if n > MAX_DATAGRAM:
        raise Oversized(f"{n} bytes > {MAX_DATAGRAM}")
    if n < HEADER_LEN:
        raise Truncated(f"{n} bytes, shorter than the {HEADER_LEN}-byte header")
    mv = memoryview(data)
    magic, version, mtype, key_id, flags, src, dst, epoch, counter = HEADER.unpack_from(mv)
    if magic != MAGIC:
        raise BadMagic(f"magic {bytes(magic)!r}")
    if version not in SUPPORTED_VERSIONS:
        raise UnsupportedVersion(
            f"version {version}, this side speaks {sorted(SUPPORTED_VERSIONS)}"
        )
    if not flags & FLAG_SIGNED:
        raise Unsigned("datagram is not signed")
    if flags & ~FLAG_SIGNED:
        raise Malformed(f"reserved flag bits set ({flags:#04x})")
    if n < OVERHEAD + 1:
        raise Truncated(f"{n} bytes, shorter than header + tag + 1-byte payload")
    end = n - TAG_LEN
    # tuple.__new__ directly: the NamedTuple's Python-level __new__ costs ~0.3 µs per datagram
    frame: Frame = _tuple_new(
        Frame,
        (
            version,
            mtype,
            key_id,
            flags,
            src,
            dst,
            epoch,
            counter,
            mv[:end],
            mv[HEADER_LEN:end],
            mv[end:],
        ),
    )
    return frame


def decode_payload(mtype: int, payload: bytes | memoryview) -> Message:
    """Decode and validate the payload of a message of type ``mtype``.

    Raises :class:`UnknownType` or :class:`Malformed` (incl. :class:`InvalidField`).
    """
    cls = MESSAGE_TYPES.get(mtype)
    if cls is None:
        raise UnknownType(f"type {mtype:#04x}")
    try:
        wire: Any = msgpack.unpackb(
            payload,
            use_list=False,
            raw=False,
            strict_map_key=True,
            max_str_len=MAX_STR_LEN,
            max_bin_len=MAX_BIN_LEN,
            max_array_len=MAX_ARRAY_LEN,
            max_map_len=MAX_MAP_LEN,
            max_ext_len=MAX_EXT_LEN,
        )
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise Malformed(f"{cls.__name__}: msgpack: {type(exc).__name__}: {exc}") from None
    if type(wire) is not tuple:
        raise Malformed(f"{cls.__name__}: payload is {type(wire).__name__}, not an array")
    return cls.from_wire(wire)


class Decoded(NamedTuple):
    """Result of :func:`decode`."""

    src: ModuleId
    dst: ModuleId
    epoch: int
    counter: int
    key_id: int
    message: Message


def decode(data: bytes | bytearray | memoryview, key: SwarmKey | KeyRing) -> Decoded:
    """Parse, authenticate and decode one datagram -- *without* replay protection (that state
    lives in :class:`protocol.link.Link`).  Raises a :class:`ProtocolError` subclass."""
    f = parse_frame(data)
    if isinstance(key, KeyRing):
        key.verify(f.key_id, f.signed, f.tag)
    elif f.key_id != key.key_id:
        raise UnknownKey(f"no key with id {f.key_id}")
    elif not hmac.compare_digest(key.tag(f.signed), f.tag):
        raise BadTag("HMAC tag does not verify")
    try:
        src = ModuleId.from_packed(f.src)
        dst = ModuleId.from_packed(f.dst)
    except ProtocolError as exc:
        raise Malformed(f"header: {exc}") from None
    return Decoded(src, dst, f.epoch, f.counter, f.key_id, decode_payload(f.type, f.payload))


def snapshot_chunks(
    *,
    query_id: int,
    snapshot_id: int,
    stamp_ns: int,
    root: ModuleId | None,
    modules: Sequence[ModuleState] = (),
    edges: Sequence[TopologyEdge] = (),
    poses: Sequence[PoseRecord] = (),
    drops: tuple[int, ...] = (),
    max_datagram: int = MAX_DATAGRAM,
    behaviours: Sequence[BehaviourState] = (),
) -> list[StateSnapshot]:
    """Split a state snapshot into self-contained :class:`StateSnapshot` chunks that each encode
    to at most ``max_datagram`` bytes (and at most ``MAX_LIST`` records per list); ``drops`` (the
    sender's link drops) travel in every chunk.

    Records keep their order (modules, then edges, then poses, then behaviours) and are packed
    greedily; the size
    bound is computed with worst-case msgpack headers (and any ``query_id``), so every chunk fits
    whatever its final ``chunk``/``chunk_count`` and whatever query it answers.  Always returns at
    least one chunk.
    """
    budget = max_datagram - OVERHEAD
    # fixed part at its largest: 5-byte u32s, 3-byte u16s, 9-byte u64, 3-byte root, 3 list heads
    base = 1 + 5 + 5 + 3 + 3 + 9 + 3 + 3 * 3
    if drops:
        base += len(_packer.pack(list(drops)))
    if behaviours:  # the added list's head, and an empty ``drops`` before it
        base += 3 + (0 if drops else 1)
    Lists = tuple[list[ModuleState], list[TopologyEdge], list[PoseRecord], list[BehaviourState]]
    chunks: list[Lists] = []
    cur: Lists = ([], [], [], [])
    size = base
    records: list[tuple[int, ModuleState | TopologyEdge | PoseRecord | BehaviourState]] = [
        *((0, m) for m in modules),
        *((1, e) for e in edges),
        *((2, p) for p in poses),
        *((3, b) for b in behaviours),
    ]
    for which, rec in records:
        n = len(_packer.pack(rec.to_wire()))
        if n > budget - base:
            raise MessageTooLarge(f"a {type(rec).__name__} record alone exceeds a datagram")
        lst: list[Any] = cur[which]
        if size + n > budget or len(lst) >= MAX_LIST:
            chunks.append(cur)
            cur = ([], [], [], [])
            size = base
            lst = cur[which]
        lst.append(rec)
        size += n
    chunks.append(cur)
    count = len(chunks)
    return [
        StateSnapshot(
            query_id,
            snapshot_id,
            i,
            count,
            stamp_ns,
            root,
            tuple(m),
            tuple(e),
            tuple(p),
            drops,
            tuple(b),
        )
        for i, (m, e, p, b) in enumerate(chunks)
    ]
