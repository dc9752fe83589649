"""`craterhaul ground PROFILE --out DIR`: the ground station process (supervision and recording)."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from craterhaul.app.commands._bus_args import add_bus_arguments, bus_config, check_mavlink_out
from craterhaul.errors import one_line_errors
from craterhaul.output import check_output_path, claim_output_dir, prepare_output_directory
from craterhaul.profile import load_profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML)")
    parser.add_argument("--out", required=True, help="directory for run.mcap and summary.json")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--mavlink-out", default=None, metavar="CONNECTION",
                        help="bridge to a standard ground station, a pymavlink connection string "
                             "(e.g. udpout:127.0.0.1:14550)")
    parser.add_argument("--mavlink-unsigned-gcs", action="store_true",
                        help="on a signed mission, take the outside ground station's commands unsigned and sign them "
                             "at the bridge (anyone who can reach its port then commands the team)")
    add_bus_arguments(parser)
    one_line_errors(parser, "ground")


def _started_by_sil_into(out: Path) -> bool:
    """Whether our parent is the `craterhaul sil` whose --out this is (its bus.json names its pid): then the
    folder is that run's, already claimed, and ours to write in. (Once sil claims its folder with
    claim_output_dir, its marker says the same and this is redundant.)"""
    try:
        return json.loads((out / "bus.json").read_text()).get("pid") == os.getppid()
    except (OSError, ValueError, AttributeError):
        return False


def run(args: argparse.Namespace) -> int:
    check_output_path(args.out)
    profile = load_profile(args.profile)
    config = bus_config(args, "ground")
    if args.mavlink_out is not None:
        check_mavlink_out(args.mavlink_out)
    if _started_by_sil_into(Path(args.out)):
        out = prepare_output_directory(args.out)
    else:  # on its own (a multi-machine mission): an earlier run here is moved aside, never overwritten
        out = claim_output_dir(args.out, "ground")
    from ground.node import run_ground_node

    # --mavlink-unsigned-gcs: the bridge's explicit opt-out (it warns when it opens); otherwise None lets the
    # bridge read its environment variable, as before.
    return run_ground_node(profile, config, out, progress=not args.quiet, mavlink_out=args.mavlink_out,
                           mavlink_unsigned_gcs=True if args.mavlink_unsigned_gcs else None)
