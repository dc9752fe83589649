"""`craterhaul ground PROFILE --out DIR`: the ground station process (supervision and recording)."""

from __future__ import annotations

import argparse

from craterhaul.app.commands._bus_args import add_bus_arguments, bus_config, check_mavlink_out
from craterhaul.output import prepare_output_directory
from craterhaul.profile import load_profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML)")
    parser.add_argument("--out", required=True, help="directory for run.mcap and summary.json")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--mavlink-out", default=None, metavar="CONNECTION",
                        help="bridge to a standard ground station, a pymavlink connection string "
                             "(e.g. udpout:127.0.0.1:14550)")
    add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    config = bus_config(args, "ground")
    if args.mavlink_out is not None:
        check_mavlink_out(args.mavlink_out)
    out = prepare_output_directory(args.out)
    from ground.node import run_ground_node

    return run_ground_node(profile, config, out, progress=not args.quiet, mavlink_out=args.mavlink_out)
