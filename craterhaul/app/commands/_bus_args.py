"""Bus options shared by the SIL process commands (plant, fsw, ground, gcs)."""

from __future__ import annotations

import argparse
import re

from craterhaul.bus import DEFAULT_PORT, BusConfig
from craterhaul.errors import UserError

_ENDPOINT = re.compile(r"^(tcp|udp)/[^:/\s]+:\d{1,5}$")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="the plant's listening port on 127.0.0.1")
    parser.add_argument("--mission-key", default="sil", help="key-expression prefix shared by one mission's processes")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on, e.g. tcp/10.0.0.2:7447 (repeatable)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.1:7447 (repeatable)")
    parser.add_argument("--no-gossip", action="store_true",
                        help="no discovery through the plant: link only to the --connect endpoints (an explicit "
                             "mesh, each link retried until it stands)")


def bus_config(args: argparse.Namespace, role: str) -> BusConfig:
    if not 0 < args.port < 65536:
        raise UserError(f"--port {args.port}: must be 1-65535")
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", args.mission_key):
        raise UserError(f"--mission-key {args.mission_key!r}: letters, digits, '.', '_' and '-' only")
    for flag in ("listen", "connect"):
        for endpoint in getattr(args, flag) or []:
            if not _ENDPOINT.match(endpoint):
                raise UserError(f"--{flag} {endpoint!r}: must look like tcp/HOST:PORT")
            if not 1 <= int(endpoint.rsplit(":", 1)[1]) <= 65535:
                raise UserError(f"--{flag} {endpoint!r}: the port must be 1-65535")
    config = BusConfig.for_process(role, port=args.port, mission=args.mission_key)
    if args.listen is not None:
        config.listen = list(args.listen)
    if args.connect is not None:
        config.connect = list(args.connect)
    config.gossip = not args.no_gossip
    return config


def check_mavlink_out(connection: str) -> None:
    """`--mavlink-out`: a pymavlink connection string (network or serial) the bridge can open, checked
    before anything starts (ground.bridge.check_connection): port range, host resolution (bounded),
    a listening address free, serial only with pyserial installed."""
    from ground.bridge import check_connection

    check_connection(connection, "--mavlink-out")
