"""`craterhaul live PROFILE --foxglove PORT`: a running mission, live in Foxglove (its WebSocket protocol).

Joins the mission's bus like a monitor (`--port`, `--mission-key`, as the other SIL processes take them)
and serves the scene, the transforms and every recorded channel, with run.mcap's schemas, on
ws://127.0.0.1:PORT (0: a free port, printed). Open it in Foxglove with "Open connection". Ends with the
mission's stop or on Ctrl-C; exit 2 on bad input (one line), such as a port that is taken.
"""

from __future__ import annotations

import argparse

from craterhaul.app.commands._bus_args import add_bus_arguments, bus_config
from craterhaul.errors import UserError, one_line_errors
from craterhaul.profile import load_profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML): the scene's sizes and the mission's signing key")
    parser.add_argument("--foxglove", type=int, required=True, metavar="PORT",
                        help="serve Foxglove's WebSocket protocol on 127.0.0.1:PORT (0: a free port)")
    add_bus_arguments(parser)
    one_line_errors(parser, "live")


def run(args: argparse.Namespace) -> int:
    if not 0 <= args.foxglove <= 65535:
        raise UserError(f"--foxglove {args.foxglove}: must be 0-65535 (0: a free port)")
    profile = load_profile(args.profile)
    from ground.live import LIVE_ROLE, run_live_node

    return run_live_node(profile, bus_config(args, LIVE_ROLE), args.foxglove)
