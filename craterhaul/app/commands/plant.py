"""`craterhaul plant PROFILE`: the plant simulator process of a SIL mission."""

from __future__ import annotations

import argparse

from craterhaul.app.commands._bus_args import add_bus_arguments, bus_config
from craterhaul.errors import one_line_errors
from craterhaul.profile import load_profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML)")
    parser.add_argument("--realtime", action="store_true", help="pace frames to the wall clock")
    add_bus_arguments(parser)
    one_line_errors(parser, "plant")


def run(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    config = bus_config(args, "plant")
    from sim_hil.node import run_plant_node

    return run_plant_node(profile, config, realtime=args.realtime)
