"""`craterhaul plant PROFILE`: the plant simulator process of a SIL mission."""

from __future__ import annotations

import argparse

from craterhaul.app.commands._bus_args import add_bus_arguments, bus_config
from craterhaul.errors import one_line_errors
from craterhaul.profile import load_profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML)")
    parser.add_argument("--realtime", action="store_true", help="pace frames to the wall clock")
    parser.add_argument("--supervised", action="store_true",
                        help="a supervisor (`craterhaul sil`) on the bus carries out the profile's robot_killed and "
                             "robot_hung faults on the robots' processes; the plant waits for it at the start")
    add_bus_arguments(parser)
    one_line_errors(parser, "plant")


def run(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    config = bus_config(args, "plant")
    from sim_hil.node import run_plant_node

    return run_plant_node(profile, config, realtime=args.realtime, supervised=args.supervised)
