"""The one command line, `craterhaul SUBCOMMAND ...`.

Each subcommand lives in `craterhaul.app.commands.<name>` with `add_arguments(parser)` and
`run(args) -> int`; modules are imported only when their command runs, so a broken optional
part never stops the others.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from craterhaul.errors import UserError, one_line, one_line_errors
from craterhaul.profile import ProfileError

SUBCOMMANDS: dict[str, str] = {
    "simulate": "run a mission in one process and write summary.json and plots",
    "grip": "analyse microspine grip on a rough surface (paper Fig. 3)",
    "plan": "plan the team's hops over terrain with OMPL (paper Fig. 9)",
    "optimize": "NSGA-II configuration design (paper Fig. 8)",
    "sil": "run a mission as separate processes over Zenoh",
    "fsw": "run one robot's flight software process",
    "plant": "run the plant simulator process",
    "ground": "run the ground station process",
    "gcs": "operator console for robots on the bus",
    "review": "review a telemetry log (MCAP)",
    "live": "serve a running mission live in Foxglove (its WebSocket protocol)",
    "campaign": "seeded variations of a mission on a Dask cluster (campaign.json, .csv, figures)",
}


def _load(name: str):
    return importlib.import_module(f"craterhaul.app.commands.{name}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="craterhaul", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    one_line_errors(parser, "")  # before the subcommands exist: each gets its own name below
    chosen = next((a for a in argv if not a.startswith("-")), None)
    chosen_parser = parser
    for name, help_text in SUBCOMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            chosen_parser = command_parser
            try:
                module = _load(name)
            except ModuleNotFoundError as error:
                print(f"craterhaul {name}: not available in this build ({error.name})", file=sys.stderr)
                return 2
            module.add_arguments(command_parser)
            command_parser.set_defaults(handler=module.run)
            one_line_errors(command_parser, name)  # a bad flag: one line naming it, exit 2, for every command
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # with the usage of the command they were given to, not the top level's
        chosen_parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if getattr(args, "handler", None) is None:
        parser.print_help()
        return 2
    profile_dir = os.environ.get("CRATERHAUL_PROFILE_DIR")
    if profile_dir:  # developers: a cProfile of this process's main thread, one file per process
        import cProfile

        profiler = cProfile.Profile()
        profiler.enable()
    try:
        return int(args.handler(args) or 0)
    except (ProfileError, UserError) as error:
        print(f"craterhaul {args.command}: {one_line(str(error))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"craterhaul {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        if profile_dir:
            profiler.disable()
            role = f"{args.command}-{getattr(args, 'robot', None)}" if hasattr(args, "robot") else args.command
            profiler.dump_stats(os.path.join(profile_dir, f"{role}-{os.getpid()}.prof"))


if __name__ == "__main__":
    sys.exit(main())
