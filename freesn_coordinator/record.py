"""Recording the coordinator in MCAP (issue 15, item 4): every authentic datagram, every tick, the
estimates — and in the fake swarm the truth — so that ``freesn replay`` can re-run it.

:class:`Recorder` is an *observer* of a :class:`~freesn_coordinator.daemon.CoordinatorService`:
the service calls :meth:`Recorder.received` with every authentic message before its core sees
it, and :meth:`Recorder.ticked` after every core tick; the recorder never changes the service.
Those two calls are all the core's inputs (its state is a function of ``on_message`` and
``tick`` calls in order), which is why a replay reproduces the estimates exactly.

Every channel is JSON with a JSON schema (schema encoding ``jsonschema``, message encoding
``json``), so a recording opens in Foxglove (raw messages, plots); with ``scene=True`` it also
has the 3D view's channels (``foxglove.SceneUpdate`` / ``FrameTransforms``, protobuf, as
:mod:`freesn_coordinator.viz` serves them live) for ``deploy/foxglove-layout.json``.

=============================== ==============================================================
topic                           one message per
=============================== ==============================================================
``/coordinator/rx/<Type>``      authentic datagram of that type: ``seq``, receive time ``t``
                                (s, the service's clock), ``src`` (``node:3``), ``epoch``,
                                ``counter``, ``addr`` and the decoded ``msg``, field by field
``/coordinator/tick``           core tick (``seq``, ``t``)
``/coordinator/topology``       fusion run: ``topology_edges()`` of the core after it
``/coordinator/poses``          fusion run: ``poses()`` (H_r of each group's root) and roots
``/truth``                      fusion run, fake swarm only: world poses, H frames, connections
``/scene`` ... ``/health``      with ``scene=True``, every ``scene_every``-th fusion run
                                (default 4th: every 2 s): the live view's channels; off in
                                ``freesn coordinator/swarm --record`` (their CPU, below)
=============================== ==============================================================

``seq`` orders all inputs (datagrams and ticks) as the service saw them; the estimate records
carry the ``seq`` of the tick that produced them.  Log times are ns: the wall clock when the
recording started plus the service clock since (the fake swarm's virtual time runs faster than
the wall clock).  The ``freesn`` metadata record holds the core's settings (for a faithful
replay), the recording's source and its versions.

Cost (``bench/bench_record.py``: about a tenth of the coordinator's own CPU at fig9 rates):
:meth:`Recorder.received` only queues; the queue (datagrams and ticks) is written at every
fusion and at least every ``flush_s`` (0.5 s): one warm batch of ~120 datagrams instead of a
cache-cold one per tick: the recorder's share of the coordinator's CPU on the wall clock at
fig9 rates went from 12.6 % (a write per tick) to 8.8 % (bench, 40 s, two passes each: 7.2 and
10.4 %; the machine's load swings it).  Each datagram goes through a per-type compiled converter
(:func:`datagram_converter`), ``orjson`` and the Foxglove SDK's MCAP writer
(``foxglove.open_mcap``, own ``foxglove.Context``, lz4 chunks) — a few µs a
datagram.  ``foxglove`` and ``orjson`` are the ``viz`` extra.  A recording is finished by
:meth:`Recorder.close` (the services call it on SIGTERM/SIGINT); a killed process leaves it
unreadable.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from protocol import fields as pf
from protocol import fieldseq as pfs
from protocol import messages as pm

if TYPE_CHECKING:
    from protocol.link import Received

TOPIC_RX = "/coordinator/rx/"
TOPIC_TICK = "/coordinator/tick"
TOPIC_TOPOLOGY = "/coordinator/topology"
TOPIC_POSES = "/coordinator/poses"
TOPIC_TRUTH = "/truth"
METADATA = "freesn"
FORMAT = "freesn-recording/1"

#: Identifier settings a replay needs (the rest of its fields is state)
IDENTIFIER_SETTINGS = (
    "broadcast_interval",
    "tolerance_rad",
    "search_radius",
    "search_angle",
    "bit_rate",
    "frame_bits",
)


def _imports() -> tuple[Any, Any]:
    try:
        import foxglove
        import foxglove.mcap
        import orjson
    except ImportError as exc:
        from freesn_agent.errors import ConfigError

        raise ConfigError(
            f"recording needs the 'viz' extra (pip install 'freesn[viz]'): {exc}"
        ) from None
    return foxglove, orjson


# --------------------------------------------------------------------------- JSON of messages
_ID_TEXT: dict[pm.ModuleId, str] = {}


def module_text(m: pm.ModuleId | None) -> str | None:
    """``node:3`` (``str(ModuleId)``), cached: a record holds a few ids per datagram."""
    if m is None:
        return None
    t = _ID_TEXT.get(m)
    if t is None:
        if len(_ID_TEXT) > 70_000:  # at most 2^16 ids exist; never grows past that
            _ID_TEXT.clear()
        t = _ID_TEXT[m] = str(m)
    return t


def module_from_text(text: str) -> pm.ModuleId:
    """The id :func:`module_text` wrote (``node:3``, ``strut:all``)."""
    kind, _, num = text.partition(":")
    return pm.ModuleId(pm.ModuleKind[kind.upper()], pm.ALL if num == "all" else int(num))


_CONVERTERS: dict[type, Callable[[Any], dict[str, Any]]] = {}


def _value_source(f: pf.Field, v: str, ns: dict[str, Any], depth: int = 0) -> str:
    """Source of the JSON-ready value of field ``f`` held in expression ``v``."""
    if isinstance(f, pf.Id):
        return f"_id({v})"
    if isinstance(f, pfs.Pair):
        return f"[{_value_source(f.elem, '_x', ns, depth)} for _x in {v}]"
    if isinstance(f, pfs.Records):  # inline: no call per record
        r = f"_r{depth}"
        return f"[{_dict_source(f.cls, r, ns, depth + 1)} for {r} in {v}]"
    if isinstance(f, pfs.Nested):
        ns[f"_c_{f.cls.__name__}"] = converter(f.cls)
        call = f"_c_{f.cls.__name__}({v})"
        return f"(None if {v} is None else {call})" if f.default is None else call
    return v  # numbers, strings, None, tuples of numbers, enums (orjson writes their value)


def _dict_source(cls: Any, v: str, ns: dict[str, Any], depth: int = 0) -> str:
    items = [f"{f.name!r}: {_value_source(f, f'{v}.{f.name}', ns, depth)}" for f in cls.WIRE_FIELDS]
    return "{" + ", ".join(items) + "}"


def converter(cls: Any) -> Callable[[Any], dict[str, Any]]:
    """A compiled function: a message or record of ``cls`` -> a dict of JSON-ready values with
    its field names (ids as ``node:3``, records as objects, enums as their numbers): what
    ``orjson`` writes as the ``msg`` of a record, 0.3-2 µs per message."""
    fn = _CONVERTERS.get(cls)
    if fn is None:
        ns: dict[str, Any] = {"_id": module_text}
        src = f"def conv(m):\n    return {_dict_source(cls, 'm', ns)}\n"
        exec(compile(src, f"<freesn record {cls.__name__}>", "exec"), ns)
        fn = _CONVERTERS[cls] = ns["conv"]
    return fn


def datagram_converter(cls: Any) -> Callable[[int, float, Received], dict[str, Any]]:
    """Compiled: ``(seq, t, ev)`` -> the ``/coordinator/rx/<cls>`` record of a received message
    of ``cls`` (one call, the message's fields inline)."""
    ns: dict[str, Any] = {"_id": module_text}
    body = _dict_source(cls, "m", ns)
    src = (
        "def rec(seq, t, ev):\n    m = ev.message\n"
        '    return {"seq": seq, "t": t, "src": _id(ev.src), "epoch": ev.epoch, '
        f'"counter": ev.counter, "addr": ev.addr, "msg": {body}}}\n'
    )
    exec(compile(src, f"<freesn datagram record {cls.__name__}>", "exec"), ns)
    fn: Callable[[int, float, Received], dict[str, Any]] = ns["rec"]
    return fn


def to_json(obj: Any) -> dict[str, Any]:
    """A protocol message or record as its JSON-ready dict (:func:`converter`)."""
    return converter(type(obj))(obj)


_ID_SCHEMA = {"type": "string", "description": "module id kind:num, e.g. node:3, strut:7"}


def field_schema(f: pf.Field) -> dict[str, Any]:
    """JSON schema of one declared protocol field (as the recorder writes it)."""
    s: dict[str, Any]
    if isinstance(f, pf.UInt):
        s = {"type": "integer"}
    elif isinstance(f, pf.OptUInt):
        s = {"type": ["integer", "null"]}
    elif isinstance(f, pf.F32):
        s = {"type": ["number", "null"] if f.optional else "number"}
    elif isinstance(f, pf.Floats | pf.Unit):
        s = {"type": "array", "items": {"type": "number"}, "minItems": f.n, "maxItems": f.n}
    elif isinstance(f, pf.Str):
        s = {"type": "string", "maxLength": f.maxlen}
    elif isinstance(f, pf.Bool):
        s = {"type": "boolean"}
    elif isinstance(f, pf.Enum):
        names = ", ".join(f"{int(m)} {m.name}" for m in f.cls)
        s = {"type": ["integer", "null"] if f.optional else "integer", "description": names}
    elif isinstance(f, pf.Id):
        s = dict(_ID_SCHEMA, type=["string", "null"]) if f.optional else dict(_ID_SCHEMA)
    elif isinstance(f, pfs.Pair):
        n = len(f.labels)
        s = {"type": "array", "items": field_schema(f.elem), "minItems": n, "maxItems": n}
    elif isinstance(f, pfs.UInts):
        s = {"type": "array", "items": {"type": "integer"}}
    elif isinstance(f, pfs.Nested):
        s = class_schema(f.cls)
    elif isinstance(f, pfs.Records):
        s = {"type": "array", "items": class_schema(f.cls)}
    else:  # pragma: no cover - a new field kind needs a schema here
        raise TypeError(f"no JSON schema for field kind {type(f).__name__}")
    doc = " ".join(x for x in (f.doc, f"[{f.unit}]" if f.unit else "") if x)
    if doc and "description" not in s:
        s["description"] = doc
    return s


def class_schema(cls: Any) -> dict[str, Any]:
    """JSON schema of a protocol message or record class, from its field declarations."""
    return {
        "type": "object",
        "title": f"freesn.{cls.__name__}",
        "properties": {f.name: field_schema(f) for f in cls.WIRE_FIELDS},
    }


def datagram_schema(cls: Any) -> dict[str, Any]:
    """JSON schema of a ``/coordinator/rx/<Type>`` record."""
    return {
        "type": "object",
        "title": f"freesn.Received{cls.__name__}",
        "properties": {
            "seq": {"type": "integer", "description": "order of the service's inputs"},
            "t": {"type": "number", "description": "receive time, the service's clock [s]"},
            "src": _ID_SCHEMA,
            "epoch": {"type": "integer", "description": "sender's boot epoch"},
            "counter": {"type": "integer", "description": "sender's datagram counter"},
            "addr": {"type": "array", "description": "sender's address"},
            "msg": class_schema(cls),
        },
    }


def _wire_of(f: pf.Field, v: Any) -> Any:
    """The wire value of field ``f`` from its recorded JSON value ``v``."""
    if v is None:
        return None
    if isinstance(f, pf.Id):
        return module_from_text(v).packed
    if isinstance(f, pfs.Pair):
        return tuple(_wire_of(f.elem, x) for x in v)
    if isinstance(f, pfs.Nested):
        return _wire_tuple(f.cls, v)
    if isinstance(f, pfs.Records):
        return tuple(_wire_tuple(f.cls, x) for x in v)
    if isinstance(v, list):
        return tuple(v)
    return v


def _wire_tuple(cls: Any, d: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(_wire_of(f, d[f.name]) for f in cls.WIRE_FIELDS if f.name in d)


def message_from_json(type_name: str, d: dict[str, Any]) -> pm.Message:
    """Rebuild the message a ``/coordinator/rx/<type_name>`` record holds (validated as a
    decoded payload is: ``from_wire``)."""
    cls = next((c for c in pm.MESSAGE_TYPES.values() if c.__name__ == type_name), None)
    if cls is None:
        raise ValueError(f"unknown message type {type_name!r}")
    return cls.from_wire(_wire_tuple(cls, d))


# --------------------------------------------------------------------------- core settings
def core_settings(core: Any) -> dict[str, Any]:
    """The settings of a :class:`~freesn_coordinator.core.CoordinatorCore` a replay needs."""
    ident = core.identifier
    return {
        "me": core.me.packed,
        "heartbeat_timeout": core.registry.timeout,
        "fusion_interval": core.fusion_interval,
        "optimise": core.use_optimiser,
        "leave_grace": core.leave_grace,
        "identifier": {k: getattr(ident, k) for k in IDENTIFIER_SETTINGS},
    }


def core_from_settings(s: dict[str, Any]) -> Any:
    """A fresh :class:`~freesn_coordinator.core.CoordinatorCore` with recorded settings."""
    from .core import CoordinatorCore
    from .identification import Identifier

    core = CoordinatorCore(
        me=pm.ModuleId.from_packed(int(s["me"])),
        heartbeat_timeout=float(s["heartbeat_timeout"]),
        fusion_interval=float(s["fusion_interval"]),
        identifier=Identifier(**s["identifier"]),
        optimise=bool(s["optimise"]),
    )
    core.leave_grace = float(s["leave_grace"])
    return core


def estimate_records(core: Any, seq: int, now: float) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``/coordinator/topology`` and ``/coordinator/poses`` records of ``core`` now."""
    est = core.estimate
    topo = {
        "seq": seq,
        "t": now,
        "fusion_runs": core.fusion_runs,
        "edges": [to_json(e) for e in core.topology_edges()],
    }
    poses = {
        "seq": seq,
        "t": now,
        "fusion_runs": core.fusion_runs,
        "roots": list(est.roots) if est is not None else [],
        "poses": [to_json(p) for p in core.poses()],
    }
    return topo, poses


_TICK_SCHEMA = {
    "type": "object",
    "title": "freesn.Tick",
    "properties": {"seq": {"type": "integer"}, "t": {"type": "number", "description": "[s]"}},
}
_TOPOLOGY_SCHEMA = {
    "type": "object",
    "title": "freesn.Topology",
    "properties": {
        "seq": {"type": "integer", "description": "seq of the tick that fused"},
        "t": {"type": "number"},
        "fusion_runs": {"type": "integer"},
        "edges": {"type": "array", "items": class_schema(pm.TopologyEdge)},
    },
}
_POSES_SCHEMA = {
    "type": "object",
    "title": "freesn.Poses",
    "properties": {
        "seq": {"type": "integer", "description": "seq of the tick that fused"},
        "t": {"type": "number"},
        "fusion_runs": {"type": "integer"},
        "roots": {"type": "array", "items": {"type": "integer"}},
        "poses": {"type": "array", "items": class_schema(pm.PoseRecord)},
    },
}
_TRUTH_SCHEMA = {
    "type": "object",
    "title": "freesn.Truth",
    "description": "the simulated world, frame W (z up); q [w, x, y, z] module -> W",
    "properties": {
        "seq": {"type": "integer"},
        "t": {"type": "number"},
        "nodes": {"type": "array"},
        "struts": {"type": "array"},
        "connections": {"type": "array"},
    },
}


def truth_record(truth: Any) -> dict[str, Any]:
    """A :class:`~freesn_coordinator.viz.TruthView` as the ``/truth`` record's body."""
    return {
        "nodes": [
            {"node": n, "position": list(p.position), "q": list(p.q), "q_w_h": list(truth.q_w_h[n])}
            for n, p in sorted(truth.nodes.items())
        ],
        "struts": [
            {"strut": s, "position": list(p.position), "q": list(p.q)}
            for s, p in sorted(truth.struts.items())
        ],
        "connections": [
            {"strut": s, "side": side.name.lower(), "node": n}
            for (s, side), n in sorted(truth.connections.items())
        ],
    }


# --------------------------------------------------------------------------- the recorder
class Recorder:
    """Writes an MCAP recording of one coordinator service to ``path`` (overwritten).

    ``truth()`` (fake swarm) returns a :class:`~freesn_coordinator.viz.TruthView`, recorded at
    every fusion; ``scene``: also log the live view's channels, every ``scene_every`` fusions
    (the first, the fifth...: every 2 s at the default 0.5 s fusion interval); ``meta``: extra
    strings for the metadata record (scenario, seed...).  :meth:`attach` it to a service before
    or after :meth:`~freesn_agent.service.ServiceShell.start`; :meth:`close` finishes the file.
    """

    def __init__(
        self,
        path: str,
        *,
        truth: Callable[[], Any] | None = None,
        scene: bool = True,
        scene_every: int = 4,
        meta: dict[str, str] | None = None,
        flush_s: float = 0.5,
    ) -> None:
        fx, self._orjson = _imports()
        self._fx = fx
        self.path = str(path)
        self.context = fx.Context()
        try:
            # lz4 chunks: a third of zstd's CPU here, files ~1.7x larger (~1.5 MB per fig9 minute)
            opts = fx.mcap.MCAPWriteOptions(compression=fx.mcap.MCAPCompression.Lz4)
            self.writer = fx.open_mcap(
                self.path, allow_overwrite=True, context=self.context, writer_options=opts
            )
        except Exception as exc:  # the SDK's own error type for an unwritable path
            from freesn_agent.errors import ConfigError

            raise ConfigError(f"--record {self.path}: cannot write: {exc}") from None
        self.truth = truth
        self.meta = dict(meta or {})
        self.scene = None
        self.scene_every = max(1, int(scene_every))
        self._fusions = 0
        #: inputs not written yet: (seq, time, event; None for a tick)
        self._queue: list[tuple[int, float, Received | None]] = []
        #: the queue is written at most every ``flush_s`` s of the service clock and at every
        #: fusion: one warm batch instead of a cold one per tick (bench/bench_record.py)
        self.flush_s = float(flush_s)
        self._flushed_at: float | None = None
        if scene:
            from .viz import VizPublisher

            self.scene = VizPublisher(self.context)
        self._rx: dict[type, tuple[Callable[[bytes, int], None], Callable[..., Any]]] = {}
        self._tick = self._channel(TOPIC_TICK, _TICK_SCHEMA)
        self._topology = self._channel(TOPIC_TOPOLOGY, _TOPOLOGY_SCHEMA)
        self._poses = self._channel(TOPIC_POSES, _POSES_SCHEMA)
        self._truth = self._channel(TOPIC_TRUTH, _TRUTH_SCHEMA) if truth is not None else None
        self.core: Any = None
        self.seq = 0
        #: records that could not be encoded (never raised into the service)
        self.errors = 0
        self._fusion_runs = -1
        self._wall0 = time.time_ns()
        self._t0: float | None = None
        self.closed = False

    def _channel(self, topic: str, schema: dict[str, Any]) -> Any:
        sch = self._fx.Schema(
            name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
        )
        return self._fx.Channel(topic, schema=sch, message_encoding="json", context=self.context)

    def attach(self, service: Any) -> Recorder:
        """Observe ``service`` (a :class:`~freesn_coordinator.daemon.CoordinatorService`) and
        write the metadata record with its core's settings."""
        from freesn_agent.cli import version

        self.core = service.core
        self._fusion_runs = self.core.fusion_runs
        meta = {
            "format": FORMAT,
            "freesn": version(),
            "core": json.dumps(core_settings(self.core)),
            "tick_hz": repr(getattr(service, "tick_hz", 0.0)),
            **self.meta,
        }
        self.writer.write_metadata(METADATA, meta)
        try:
            self._t0 = asyncio.get_running_loop().time()
        except RuntimeError:  # not in a loop: the first event sets the time origin
            self._t0 = None
        service.observers.append(self)
        return self

    def log_time(self, now: float) -> int:
        """ns: the wall clock at the start of the recording plus the service clock since."""
        if self._t0 is None:
            self._t0 = now
        return self._wall0 + int((now - self._t0) * 1e9)

    def _write(self, ch: Any, rec: Any, now: float) -> None:
        ch.base.log(self._orjson.dumps(rec), self.log_time(now))

    # ------------------------------------------------------------------ observer calls
    def received(self, now: float, ev: Received) -> None:
        """An authentic message, before the core sees it: queued (numbered, with its time) and
        written at the next tick, in a batch (cache-friendlier than one write per datagram)."""
        if not self.closed:
            self.seq += 1
            self._queue.append((self.seq, now, ev))

    def _write_queue(self) -> None:
        """Write the queued datagrams and ticks, in order (the hot path: a few µs each)."""
        queue, self._queue = self._queue, []
        dumps, rxs, wall0, t0 = self._orjson.dumps, self._rx, self._wall0, self._t0
        tick_log = self._tick.base.log
        for seq, now, ev in queue:
            if ev is None:  # a tick
                if t0 is None:
                    t0 = self._t0 = now
                tick_log(dumps({"seq": seq, "t": now}), wall0 + int((now - t0) * 1e9))
                continue
            rx = rxs.get(type(ev.message))
            if rx is None:
                cls = type(ev.message)
                ch = self._channel(TOPIC_RX + cls.__name__, datagram_schema(cls))
                # the SDK channel's own log (Channel.log only adds type checks for bytes)
                rx = rxs[cls] = (ch.base.log, datagram_converter(cls))
            if t0 is None:
                t0 = self._t0 = now
            try:
                data = dumps(rx[1](seq, now, ev))
            except (TypeError, ValueError):  # never let the recorder break the service
                self.errors += 1
                continue
            rx[0](data, wall0 + int((now - t0) * 1e9))

    def ticked(self, now: float) -> None:
        """After a core tick: the tick is queued; the queue is written every ``flush_s`` s and
        when the tick fused, then the estimates (the live view's channels every
        ``scene_every`` fusions)."""
        if self.closed:
            return
        self.seq += 1
        self._queue.append((self.seq, now, None))
        core = self.core
        fused = core is not None and core.fusion_runs != self._fusion_runs
        if self._flushed_at is None:
            self._flushed_at = now
        if fused or now - self._flushed_at >= self.flush_s:
            self._write_queue()
            self._flushed_at = now
        if not fused:
            return
        self._fusion_runs = core.fusion_runs
        topo, poses = estimate_records(core, self.seq, now)
        self._write(self._topology, topo, now)
        self._write(self._poses, poses, now)
        truth = self.truth() if self.truth is not None else None
        if truth is not None and self._truth is not None:
            rec = {"seq": self.seq, "t": now, **truth_record(truth)}
            self._write(self._truth, rec, now)
        self._fusions += 1
        if self.scene is not None and self._fusions % self.scene_every == 1 % self.scene_every:
            from .scene import view_of

            self.scene.publish(view_of(core, now), truth, log_time=self.log_time(now))

    def close(self) -> None:
        """Write what is queued and finish the MCAP file (idempotent)."""
        if not self.closed:
            self._write_queue()
            self.closed = True
            self.writer.close()


def channel_counts(path: str) -> dict[str, int]:
    """Messages per topic of an MCAP file (from its summary), with the ``mcap`` reader."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        return {}
    by_id = summary.statistics.channel_message_counts
    return {ch.topic: by_id.get(cid, 0) for cid, ch in sorted(summary.channels.items())}
