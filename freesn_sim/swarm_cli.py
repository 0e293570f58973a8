"""``freesn swarm``: run a scenario as a fake swarm (real agents + coordinator on 127.0.0.1)."""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import tempfile
from typing import Any, NoReturn

from freesn_agent.errors import ConfigError
from freesn_coordinator.tool_args import add_tool_arguments

HELP = "run a simulated swarm: one real agent per module, the coordinator identifies everything"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="fig9", help="scenario name or TOML path (default fig9)")
    p.add_argument(
        "--duration",
        type=float,
        default=60.0,
        help="simulated seconds at most (default 60; stops early once identified and fused)",
    )
    p.add_argument(
        "--loss",
        type=float,
        default=0.0,
        help="datagram loss probability P (plus P/2 duplication and P/2 reordering)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--realtime",
        action="store_true",
        help="run against the wall clock instead of accelerated simulated time",
    )
    p.add_argument("--bit-rate", type=float, default=None, help="magnetic bit rate, bit/s")
    p.add_argument("--full", action="store_true", help="run the whole --duration")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--no-motions",
        action="store_true",
        help="do not play the scenario's [[motions]] once identified (start configuration only)",
    )
    p.add_argument(
        "--calibrate-imu",
        action="store_true",
        help="calibrate every module's IMU before the run (freesn calibrate imu's six positions "
        "on a twin of its chip); default: raw MPU6050s",
    )
    p.add_argument(
        "--world",
        choices=("kinematic", "physics"),
        default="kinematic",
        help="kinematic (default, the accuracy reference) or physics (MuJoCo, gravity and "
        "dynamics: the 'physics' extra)",
    )
    p.add_argument(
        "--behaviour",
        default=None,
        metavar="NAME",
        help="once identified, start this library behaviour with a signed Behave (e.g. rolling "
        "on fig18, reconfigure on fig17; --world physics) and report it",
    )
    p.add_argument(
        "--status-key",
        default=None,
        metavar="FILE",
        help="--realtime: write the swarm key here (mode 0600) for `freesn status` (default: a "
        "private temporary directory, removed at exit)",
    )
    p.add_argument(
        "--copies",
        type=int,
        default=1,
        help="run that many disjoint copies of the scenario side by side (scaling runs)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=0,
        help="run the agents in N worker processes (real UDP between processes, the world and "
        "the coordinator in this one; always real time)",
    )
    p.add_argument(
        "--transport",
        choices=("udp", "zenoh"),
        default="udp",
        help="carrier of the datagrams: udp (default) or zenoh (two Zenoh peers on loopback TCP, "
        "the coordinator on one, the agents on the other; the 'zenoh' extra; needs --realtime)",
    )
    add_tool_arguments(
        p, "record the coordinator's datagrams, ticks and estimates and the truth (MCAP)"
    )


def write_key_file(path: str, key: Any) -> None:
    """Write ``key`` (a :class:`protocol.signing.SwarmKey`) in the key-file format
    ``protocol.signing.load_key`` reads, created with mode 0600 (never readable by others),
    replacing a file of an earlier run."""
    if os.path.lexists(path):
        os.unlink(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(f"{key.secret.hex()} {key.key_id}\n")


class StatusHint:
    """``freesn swarm --realtime``: once the coordinator is bound, write the swarm key to a
    0600 file and print the ``freesn status`` command that works against this swarm while it
    runs (stderr, so ``--json`` output stays one object)."""

    def __init__(self, key_path: str | None) -> None:
        self._tmp = None if key_path else tempfile.mkdtemp(prefix="freesn-swarm-")  # mode 0700
        self.key_path = key_path or os.path.join(self._tmp or "", "swarm.key")
        self.command = ""

    def __call__(self, service: Any) -> None:
        write_key_file(self.key_path, service.key)
        host, port = service.endpoint.local_addr[:2]
        listen = getattr(service.transport, "listen", None)
        if host == "zenoh" and listen:  # a client reaches the coordinator's Zenoh peer
            self.command = f"freesn status --router {listen[0]} --key {self.key_path}"
        else:
            self.command = f"freesn status --coordinator {host}:{port} --key {self.key_path}"
        print(f"freesn: while it runs: {self.command}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)


def _interrupt(signum: int, frame: Any) -> NoReturn:
    raise KeyboardInterrupt


def run(args: argparse.Namespace) -> int:
    from freesn_agent.spec import SPEC

    from .swarm import SwarmOptions, dumps, run_swarm

    if not 0.0 <= args.loss < 1.0:
        raise ConfigError(f"--loss: must be in [0, 1), got {args.loss}")
    if args.copies < 1 or args.workers < 0:
        raise ConfigError(f"--copies: >= 1 and --workers: >= 0, got {args.copies}, {args.workers}")
    if not args.duration > 0:
        raise ConfigError(f"--duration: must be > 0, got {args.duration}")
    if args.transport == "zenoh" and not (args.realtime and args.workers == 0):
        raise ConfigError(
            "--transport zenoh: needs --realtime and no --workers (Zenoh delivers on its own "
            "threads, which the virtual clock cannot wait for)"
        )
    if args.viz is not None and not 0 <= args.viz <= 65535:
        raise ConfigError(f"--viz: a TCP port 0..65535, got {args.viz}")
    opts = SwarmOptions(
        scenario=args.scenario,
        duration=args.duration,
        loss=args.loss,
        seed=args.seed,
        realtime=args.realtime,
        bit_rate=args.bit_rate or SPEC.bit_rate,
        stop_when_done=not args.full,
        world=args.world,
        viz_port=args.viz,
        viz_host=args.viz_host,
        record=args.record,
        copies=args.copies,
        workers=args.workers,
        motions=not args.no_motions,
        behaviour=args.behaviour,
        calibrate_imu=args.calibrate_imu,
        transport=args.transport,
    )
    hint = StatusHint(args.status_key) if args.realtime else None
    opts.on_coordinator = hint
    if args.record is not None:  # stopped by SIGTERM, the swarm still finishes its recording
        signal.signal(signal.SIGTERM, _interrupt)
    try:
        res = run_swarm(opts)
    finally:
        if hint is not None:
            hint.close()
    if args.json:
        print(dumps(res))
        if args.behaviour:
            return 0 if res.get("behaviour", {}).get("phase") == "DONE" else 1
        return 0 if res["identified"] else 1
    print(
        f"swarm {res['scenario']}: {res['modules']} modules, {res['sim_time_s']} s simulated "
        f"in {res['wall_time_s']} s wall (field tables {res['field_table_wall_s']} s), "
        f"loss {res['loss']}"
    )
    print("connector        truth   identified")
    for k, n in res["truth"].items():
        got = res["topology"][k]
        mark = "ok" if got == n else "WRONG" if got is not None else "missing"
        t = "free" if n is None else f"node {n}"
        g = "free" if got is None else f"node {got}"
        print(f"  strut {k:10s} {t:8s} {g:8s} {mark}")
    print(
        f"identified: {res['identified']}  in {res['identification_time_s']} s "
        f"{'wall clock' if args.realtime else 'simulated'} "
        f"(broadcasts {res['identification_broadcasts']}); wrong {res['wrong_ids']}, "
        f"missing {res['missing']}"
    )
    print(
        f"pose RMS: {res['position_rms_mm']} mm, {res['orientation_rms_deg']} deg over "
        f"{res['poses_compared']} modules; fusion runs {res['fusion_runs']}, errors "
        f"{res['fusion_errors']} {res['last_fusion_error']}"
    )
    for c in res.get("changes", []):
        print(
            f"  change at {c['t_s']} s: {c['kind']} strut {c['strut']} {c['side']} "
            f"node {c['node']}: identified after {c['identified_after_s']} s, poses back "
            f"after {c['poses_recovered_after_s']} s"
        )
    if res.get("phantom"):
        print(f"phantom edges: {res['phantom']}")
    d = res["datagrams"]
    print(
        f"datagrams: sent {d['sent']}, received {d['received']}, delivered {d['delivered']}, "
        f"dropped {d['dropped']}, unroutable {d['unroutable']}"
    )
    if args.behaviour:
        b = res.get("behaviour", {"phase": "NOT STARTED (never identified)", "detail": ""})
        print(f"behaviour {args.behaviour}: {b['phase']} {b['detail']}; CoM travel "
              f"{b.get('com_travel_m')} m")  # fmt: skip
        return 0 if b["phase"] == "DONE" else 1
    return 0 if res["identified"] else 1
