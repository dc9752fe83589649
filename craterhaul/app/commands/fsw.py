"""`craterhaul fsw PROFILE --robot ID`: one robot's flight-software process."""

from __future__ import annotations

import argparse

from craterhaul.app.commands._bus_args import add_bus_arguments, bus_config
from craterhaul.bus import robot_role
from craterhaul.errors import UserError, one_line_errors
from craterhaul.profile import load_profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML)")
    parser.add_argument("--robot", type=int, required=True, help="robot id, 0 to robots.count - 1")
    add_bus_arguments(parser)
    one_line_errors(parser, "fsw")


def run(args: argparse.Namespace) -> int:
    profile = load_profile(args.profile)
    if not 0 <= args.robot < profile.robots.count:
        raise UserError(f"--robot {args.robot}: the profile has robots 0 to {profile.robots.count - 1}")
    config = bus_config(args, robot_role(args.robot))
    from fsw.node import run_robot_node

    return run_robot_node(profile, args.robot, config)
