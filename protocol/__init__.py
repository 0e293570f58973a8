"""FreeSN wire protocol: signed msgpack-over-UDP (SPEC.md).

Layers: :mod:`protocol.messages` (typed messages, module ids), :mod:`protocol.codec` (datagram
layout, msgpack limits), :mod:`protocol.signing` (keys, HMAC tags, epochs, replay window),
:mod:`protocol.link` (sans-IO link state machine), :mod:`protocol.aio` (asyncio endpoint),
:mod:`protocol.faults` (seeded fault injection).
"""

from .codec import MAX_DATAGRAM, VERSION, decode, encode
from .errors import ProtocolError
from .link import Link, LinkConfig
from .messages import ModuleId, ModuleKind
from .signing import EpochStore, SwarmKey, generate_key_file, load_key

__all__ = [
    "MAX_DATAGRAM",
    "VERSION",
    "EpochStore",
    "Link",
    "LinkConfig",
    "ModuleId",
    "ModuleKind",
    "ProtocolError",
    "SwarmKey",
    "decode",
    "encode",
    "generate_key_file",
    "load_key",
]
