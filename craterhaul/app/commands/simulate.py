"""`craterhaul simulate PROFILE --out DIR`: the whole mission in one process."""

from __future__ import annotations

import argparse
import sys

from craterhaul.checks import SEED_MAX, check_flag_integer
from craterhaul.errors import one_line_errors
from craterhaul.output import check_output_path, claim_output_dir, robots_named, table, write_json
from craterhaul.profile import load_profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML)")
    parser.add_argument("--out", required=True, help="directory for summary.json and the figures")
    parser.add_argument("--seed", type=int, default=None, help="override the profile's mission.seed")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    one_line_errors(parser, "simulate")


def run(args: argparse.Namespace) -> int:
    import dataclasses

    check_output_path(args.out)
    profile = load_profile(args.profile)  # every check happens before anything is written
    check_flag_integer("--seed", args.seed, 0, SEED_MAX)
    if args.seed is not None:
        profile = dataclasses.replace(profile, mission=dataclasses.replace(profile.mission, seed=args.seed))
    from sim_hil.plant import check_world

    check_world(profile)  # a folding terrain or an unknown surface material: refused before --out exists
    out = claim_output_dir(args.out, "simulate")  # an earlier run here is moved aside, never overwritten
    if (note := fault_note(profile)) is not None:
        print(note, file=sys.stderr, flush=True)

    from craterhaul.app.mission import run_mission
    from craterhaul.app.plots import plot_robot_heights, plot_snapshots
    from craterhaul.statics import node_positions_body
    from craterhaul.terrain import terrain_from_profile
    from ground.judge import progress_line

    def progress(sim_time: float, hops: int, payload, modes) -> None:
        if not args.quiet:
            print(progress_line(sim_time, hops, payload, modes), file=sys.stderr, flush=True)

    result = run_mission(profile, progress=progress)
    summary = result.summary
    write_json(out / "summary.json", summary)
    if summary["end"] == "diverged":  # nothing to draw past a non-finite state: the summary says where
        print(f"craterhaul simulate: {summary['end_message']}; wrote {out / 'summary.json'}", file=sys.stderr)
        return 1
    nodes = node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m)
    name = profile.mission.name
    # The terrain under the paths (drawn only when it is not the plane).
    plot_snapshots(result.times, result.robot_positions, result.payload_positions, result.payload_phi, nodes,
                   profile.payload.radius_m, profile.payload.goal, f"{name}: snapshots", out / "snapshots.png",
                   terrain=terrain_from_profile(profile))
    plot_robot_heights(result.times, result.robot_positions, result.payload_positions,
                       f"{name}: robot y positions", out / "robot_y.png", goal=profile.payload.goal)
    rows = [("payload final", f"[{summary['payload_final'][0]:.3f}, {summary['payload_final'][1]:.3f}]"),
            ("goal", f"[{summary['goal'][0]:.3f}, {summary['goal'][1]:.3f}]"),
            ("goal error (m)", f"{summary['goal_error_m']:.3f}"), ("hops", summary["hops"]),
            ("failed grips", summary["failed_grips"]), ("most released at once", summary["max_released_at_once"]),
            ("sim time (s)", f"{summary['sim_time_s']:.1f}"), ("wall time (s)", f"{summary['wall_time_s']:.2f}"),
            ("robots lost", robots_named(summary["robots_lost"])),
            ("loss detected after (s)", _seconds(summary["detection_latency_s"])),
            ("team held after (s)", _seconds(summary["hold_latency_s"])),
            ("end", summary["end"]), ("result", "SUCCESS" if summary["success"] else "FAILURE")]
    print(table(["", name], rows))
    print(f"wrote {out / 'summary.json'}, {out / 'snapshots.png'}, {out / 'robot_y.png'}")
    return 0 if summary["success"] else 1


def fault_note(profile) -> str | None:
    """The line `simulate` prints for a profile with faults: every kind acts in one process, and a process
    kill or hang is a robot that stops answering (no process gets a signal: `sil` sends those)."""
    if not profile.faults:
        return None
    from craterhaul.faults import FaultKind

    kinds = sorted({fault.kind for fault in profile.faults})
    processes = [kind for kind in kinds if kind in (FaultKind.ROBOT_KILLED, FaultKind.ROBOT_HUNG)]
    line = f"faults: {len(profile.faults)} applied at their sim time in one process ({', '.join(kinds)})"
    if processes:
        line += f"; {' and '.join(processes)} as a robot that stops answering, not a signal to a process (sil)"
    return line


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"
