"""Agent configuration (TOML): one file per module, every error a ConfigError naming the field.

Example (``deploy/examples/node-1.toml``)::

    [agent]
    kind = "node"                     # "node" | "strut"
    id = 1                            # node_id / strut_id (0..4094; struts < 256: magnetic id)
    listen = "0.0.0.0:7601"
    coordinator = "192.168.1.10:7600"
    key_file = "/etc/freesn/swarm.key"        # 0600, see `python -m protocol.signing`
    epoch_file = "/var/lib/freesn/node-1.epoch"
    # imu_calibration = "..."         # default: node-1.imucal.json next to epoch_file, if any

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

    [transport]                       # optional: "udp" (default) or "zenoh", SPEC.md 1.1
    kind = "udp"                      # (freesn_agent.transport_config; --transport, --router)

    [magnetometer]                    # node; see freesn_agent.hal.i2c for smbus2 keys
    backend = "smbus2"
    [imu]
    backend = "smbus2"
    bus = 1
    # strut: [imu], [wheels], [lifter] with backend = "serial", port = "/dev/ttyS1"
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol import messages as pm
from protocol.errors import InvalidField

from .errors import ConfigError
from .identify import BitFrameFormat
from .schema import Checker, read_toml
from .spec import SPEC
from .transport_config import TransportConfig, parse_transport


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
    #: what carries the datagrams ([transport], SPEC.md section 1.1)
    transport: TransportConfig = field(default_factory=TransportConfig)
    #: IMU calibration file (``freesn calibrate imu``); None: the default place, if present
    imu_calibration: str | None = None

    @property
    def me(self) -> pm.ModuleId:
        return (pm.ModuleId.node if self.kind == "node" else pm.ModuleId.strut)(self.module_id)


def load_agent_config(path: str | Path) -> AgentConfig:
    return parse_agent_config(read_toml(path), str(path))


#: keys of each table of an agent config (device tables are open: their backend checks them)
AGENT_KEYS = {
    "kind",
    "id",
    "listen",
    "coordinator",
    "key_file",
    "epoch_file",
    "peers",
    "imu_calibration",
}
RATES_KEYS = {"localizer_hz", "filter_hz", "report_hz", "heartbeat_s"}
IDENTIFY_KEYS = {"bit_rate", "id_bits", "swing_height", "rest_height", "lifter_speed"}
LOCALIZER_KEYS = {
    "model",
    "threshold",
    "backend",
    "refine",
    "response",
    "calibration",
    "pair_refit",
}
DEVICES = {"node": ("magnetometer", "imu"), "strut": ("imu", "wheels", "lifter")}


def parse_agent_config(doc: dict[str, Any], src: str = "<config>") -> AgentConfig:
    """Check a parsed agent TOML document (module docstring); ``ConfigError`` names the key."""
    v = Checker(src)
    device_tables = {d for ds in DEVICES.values() for d in ds}
    v.table(doc, "", {"agent", "rates", "identify", "localizer", "transport", *device_tables})
    a = v.sub(doc, "agent", allowed=AGENT_KEYS, required={"kind", "id"})
    kind = v.string(a["kind"], "agent.kind", choices=("node", "strut"))
    mid = v.integer(a["id"], "agent.id", 0, pm.NUM_MAX)
    w = f"{src}: "
    listen = parse_addr(a.get("listen", "127.0.0.1:0"), f"{w}agent.listen")
    if "coordinator" not in a:
        raise v.err("agent.coordinator", 'the coordinator\'s "host:port" is required')
    coord = parse_addr(a["coordinator"], f"{w}agent.coordinator")
    key_file = v.optional_string(a.get("key_file"), "agent.key_file")
    epoch_file = v.optional_string(a.get("epoch_file"), "agent.epoch_file")
    imu_cal = v.optional_string(a.get("imu_calibration"), "agent.imu_calibration")
    peers = {
        parse_module(k, f"{w}agent.peers"): parse_addr(p, f"{w}agent.peers.{k}")
        for k, p in v.sub(a, "peers", "agent").items()
    }
    r = v.sub(doc, "rates", allowed=RATES_KEYS)
    loc_hz = v.number(r.get("localizer_hz", 20.0), "rates.localizer_hz", 0, 1000, open_lo=True)
    filt_hz = v.number(r.get("filter_hz", 100.0), "rates.filter_hz", 0, 10000, open_lo=True)
    rep_hz = v.number(r.get("report_hz", 20.0), "rates.report_hz", 0, 1000, open_lo=True)
    hb = v.number(r.get("heartbeat_s", 0.5), "rates.heartbeat_s", 0, 60, open_lo=True)
    i = v.sub(doc, "identify", allowed=IDENTIFY_KEYS)
    try:
        fmt = BitFrameFormat(
            id_bits=v.integer(i.get("id_bits", 8), "identify.id_bits", 1, 24),
            bit_rate=v.number(
                i.get("bit_rate", SPEC.bit_rate), "identify.bit_rate", 0, 100, open_lo=True
            ),
            swing_height=v.number(
                i.get("swing_height", 0.35e-3), "identify.swing_height", 0, 0.01, open_lo=True
            ),
            lifter_speed=v.number(
                i.get("lifter_speed", SPEC.lifter_speed),
                "identify.lifter_speed",
                0,
                1.0,
                open_lo=True,
            ),
        )
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise v.err("identify", str(exc)) from None
    rest = v.number(
        i.get("rest_height", 0.6e-3),
        "identify.rest_height",
        SPEC.magnet_height_min,
        SPEC.magnet_height_max,
    )
    if kind == "strut" and mid >= (1 << fmt.id_bits):
        raise v.err("agent.id", f"strut id {mid} does not fit identify.id_bits")
    loc = v.sub(doc, "localizer", allowed=LOCALIZER_KEYS)
    model = v.string(loc.get("model", ""), "localizer.model")
    thr = v.number(loc.get("threshold", 0.9), "localizer.threshold", 0, 0.999999, open_lo=True)
    for d in device_tables - set(DEVICES[kind]):
        if d in doc:
            raise v.err(d, f"a {kind} has no {d} (its devices: {', '.join(DEVICES[kind])})")
    devices = {}
    for d in DEVICES[kind]:
        t = v.sub(doc, d)
        if "backend" not in t:
            raise v.err(f"{d}.backend", 'required ("sim", "smbus2" or "serial")')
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
        parse_transport(doc, src),
        imu_cal,
    )
