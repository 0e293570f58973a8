"""Agent configuration (TOML): one file per module, every error a ConfigError naming the field.

Example (``deploy/examples/node-1.toml``)::

    [agent]
    kind = "node"                     # "node" | "strut"
    id = 1                            # node_id / strut_id (0..4094; struts < 256: magnetic id)
    listen = "0.0.0.0:7601"
    coordinator = "192.168.1.10:7600"
    key_file = "/etc/freesn/swarm.key"        # 0600, see `python -m protocol.signing`
    epoch_file = "/var/lib/freesn/node-1.epoch"

    [agent.peers]                     # optional: module addresses ("strut:5" = "host:port")

    [rates]
    localizer_hz = 20.0               # magnetometer poll + localizer (paper: up to 20 Hz)
    filter_hz = 100.0                 # IMU + orientation filter
    report_hz = 20.0

    [identify]
    bit_rate = 2.0                    # bit/s (Sec. III-C)
    id_bits = 8
    swing_height = 0.00035            # m, retraction for a 1
    rest_height = 0.0006              # m, connected magnet height while identifying

    [localizer]
    model = ""                        # "" = the shipped models/localizer.onnx
    threshold = 0.9

    [magnetometer]                    # node; see freesn_agent.hal.i2c for smbus2 keys
    backend = "smbus2"
    [imu]
    backend = "smbus2"
    bus = 1
    # strut: [imu], [wheels], [lifter] with backend = "serial", port = "/dev/ttyS1"
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol import messages as pm
from protocol.errors import InvalidField

from .errors import ConfigError
from .identify import BitFrameFormat
from .spec import SPEC


def parse_addr(v: Any, where: str) -> tuple[str, int]:
    """``"host:port"`` → ``(host, port)``."""
    if not isinstance(v, str) or ":" not in v:
        raise ConfigError(f'{where}: expected "host:port", got {v!r}')
    host, _, port = v.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise ConfigError(f"{where}: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise ConfigError(f"{where}: port {p} out of range")
    return host.strip("[]") or "0.0.0.0", p


def parse_module(v: Any, where: str) -> pm.ModuleId:
    """``"node:3"`` / ``"strut:5"`` / ``"coordinator"`` → ModuleId."""
    if not isinstance(v, str):
        raise ConfigError(f'{where}: expected a module name like "strut:5", got {v!r}')
    kind, _, num = v.partition(":")
    kinds = {
        "node": pm.ModuleKind.NODE,
        "strut": pm.ModuleKind.STRUT,
        "coordinator": pm.ModuleKind.COORDINATOR,
        "client": pm.ModuleKind.CLIENT,
    }
    if kind not in kinds:
        raise ConfigError(f"{where}: unknown module kind {kind!r}")
    try:
        return pm.ModuleId(kinds[kind], int(num or 0))
    except (ValueError, InvalidField) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _num(
    d: dict[str, Any],
    key: str,
    default: float,
    where: str,
    lo: float = 0.0,
    hi: float = float("inf"),
    strict_lo: bool = True,
) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"{where}.{key}: expected a number, got {v!r}")
    v = float(v)
    if (v <= lo if strict_lo else v < lo) or v > hi:
        raise ConfigError(f"{where}.{key}: {v} is out of range")
    return v


def _table(doc: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    v = doc.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(f"{where}{key}: expected a table")
    return v


@dataclass
class AgentConfig:
    kind: str
    module_id: int
    listen: tuple[str, int]
    coordinator: tuple[str, int]
    key_file: str | None
    epoch_file: str | None
    peers: dict[pm.ModuleId, tuple[str, int]] = field(default_factory=dict)
    localizer_hz: float = 20.0
    filter_hz: float = 100.0
    report_hz: float = 20.0
    heartbeat_s: float = 0.5
    fmt: BitFrameFormat = field(default_factory=BitFrameFormat)
    rest_height: float = 0.0006
    localizer_model: str = ""
    localizer_threshold: float = 0.9
    devices: dict[str, dict[str, Any]] = field(default_factory=dict)
    source: str = "<config>"

    @property
    def me(self) -> pm.ModuleId:
        return (pm.ModuleId.node if self.kind == "node" else pm.ModuleId.strut)(self.module_id)


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a user's TOML file; a missing/unreadable file or bad TOML is one ``ConfigError``
    naming the file."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None


def load_agent_config(path: str | Path) -> AgentConfig:
    return parse_agent_config(read_toml(path), str(path))


def parse_agent_config(doc: dict[str, Any], src: str = "<config>") -> AgentConfig:
    w = f"{src}: "
    a = _table(doc, "agent", w)
    kind = a.get("kind")
    if kind not in ("node", "strut"):
        raise ConfigError(f'{w}agent.kind: must be "node" or "strut", got {kind!r}')
    mid = a.get("id")
    if isinstance(mid, bool) or not isinstance(mid, int) or not 0 <= mid <= pm.NUM_MAX:
        raise ConfigError(f"{w}agent.id: an integer 0..{pm.NUM_MAX} is required, got {mid!r}")
    listen = parse_addr(a.get("listen", "127.0.0.1:0"), f"{w}agent.listen")
    if "coordinator" not in a:
        raise ConfigError(f'{w}agent.coordinator: the coordinator\'s "host:port" is required')
    coord = parse_addr(a["coordinator"], f"{w}agent.coordinator")
    key_file = a.get("key_file")
    if key_file is not None and not isinstance(key_file, str):
        raise ConfigError(f"{w}agent.key_file: expected a path")
    epoch_file = a.get("epoch_file")
    if epoch_file is not None and not isinstance(epoch_file, str):
        raise ConfigError(f"{w}agent.epoch_file: expected a path")
    peers = {
        parse_module(k, f"{w}agent.peers"): parse_addr(v, f"{w}agent.peers.{k}")
        for k, v in _table(a, "peers", f"{w}agent.").items()
    }
    r = _table(doc, "rates", w)
    loc_hz = _num(r, "localizer_hz", 20.0, f"{w}rates", hi=1000)
    filt_hz = _num(r, "filter_hz", 100.0, f"{w}rates", hi=10000)
    rep_hz = _num(r, "report_hz", 20.0, f"{w}rates", hi=1000)
    hb = _num(r, "heartbeat_s", 0.5, f"{w}rates", hi=60)
    i = _table(doc, "identify", w)
    try:
        fmt = BitFrameFormat(
            id_bits=int(_num(i, "id_bits", 8, f"{w}identify", hi=24)),
            bit_rate=_num(i, "bit_rate", SPEC.bit_rate, f"{w}identify", hi=100),
            swing_height=_num(i, "swing_height", 0.35e-3, f"{w}identify", hi=0.01),
            lifter_speed=_num(i, "lifter_speed", SPEC.lifter_speed, f"{w}identify", hi=1.0),
        )
    except ValueError as exc:
        raise ConfigError(f"{w}identify: {exc}") from None
    rest = _num(
        i,
        "rest_height",
        0.6e-3,
        f"{w}identify",
        lo=SPEC.magnet_height_min,
        hi=SPEC.magnet_height_max,
        strict_lo=False,
    )
    if kind == "strut" and mid >= (1 << fmt.id_bits):
        raise ConfigError(f"{w}agent.id: strut id {mid} does not fit identify.id_bits")
    loc = _table(doc, "localizer", w)
    model = loc.get("model", "")
    if not isinstance(model, str):
        raise ConfigError(f"{w}localizer.model: expected a path")
    thr = _num(loc, "threshold", 0.9, f"{w}localizer", hi=0.999999)
    need = ("magnetometer", "imu") if kind == "node" else ("imu", "wheels", "lifter")
    devices = {}
    for d in need:
        t = _table(doc, d, w)
        if "backend" not in t:
            raise ConfigError(f'{w}{d}.backend: required ("sim", "smbus2" or "serial")')
        devices[d] = t
    return AgentConfig(
        kind,
        mid,
        listen,
        coord,
        key_file,
        epoch_file,
        peers,
        loc_hz,
        filt_hz,
        rep_hz,
        hb,
        fmt,
        rest,
        model,
        thr,
        devices,
        src,
    )
