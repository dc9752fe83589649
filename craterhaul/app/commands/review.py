"""`craterhaul review LOG.mcap [--out DIR] [--channels] [--export TOPIC] [--repair OUT.mcap]`: review a log.

Prints the summary and the safety invariants; with `--out` also writes review.json and the figures.
`--channels` and `--export` only list or export (no review). Exit 0 when the whole log was read and
every invariant held, 1 when one broke, 3 when none broke but part of the log could not be read (cut
or damaged, or messages that do not parse: the invariants held in what was read), 2 for a bad file or
flag, or a log with none of the ground's channels (nothing written).
`--repair OUT.mcap` writes a finalized, indexed copy of a crashed log instead (docs/logs.md).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from craterhaul.errors import UserError
from craterhaul.profile import load_profile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="MCAP log (the ground's run.mcap)")
    parser.add_argument("--out", default=None, help="directory for review.json, the figures and exports")
    parser.add_argument("--channels", action="store_true", help="list the channels with counts and rates")
    parser.add_argument("--export", metavar="TOPIC", default=None,
                        help="write a channel (or a MAVLink type such as HEARTBEAT) as CSV, to --out or stdout")
    parser.add_argument("--no-plots", action="store_true", help="with --out: review.json only")
    parser.add_argument("--profile", metavar="PROFILE.toml", default=None,
                        help="judge the terrain invariant on this profile's terrain (for a log that does not carry "
                             "its profile, or to check a run against another map)")
    parser.add_argument("--repair", metavar="OUT.mcap", default=None,
                        help="write a finalized, indexed copy of a crashed or damaged log (every readable message)")
    parser.add_argument("--overwrite", action="store_true", help="with --repair: replace an existing OUT.mcap")


def _number(value: float | None, unit: str = "", digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}{unit}"


def _per_robot(values: dict[str, int]) -> str:
    return "  ".join(f"{robot}: {count}" for robot, count in values.items()) or "-"


def _counts(values: dict[str, int]) -> str:
    return ", ".join(f"{key} {count}" for key, count in values.items()) or "none"


def _check_flags(args: argparse.Namespace) -> None:
    """Contradictory or meaningless flag combinations: one line, before anything is read or written."""
    if args.repair is not None:
        other = [flag for flag, given in (("--channels", args.channels), ("--export", args.export),
                                          ("--out", args.out), ("--no-plots", args.no_plots)) if given]
        if other:
            raise UserError(f"--repair {args.repair}: only copies the log; give {other[0]} in a run of its own")
    elif args.overwrite:
        raise UserError("--overwrite: only with --repair OUT.mcap (the review replaces nothing else)")
    if args.channels and args.export:
        raise UserError(f"--channels and --export {args.export}: give one of them (--channels lists the channels, "
                        "--export writes one)")
    if args.no_plots and (args.channels or args.export):
        raise UserError(f"--no-plots: only for the review (--{'channels' if args.channels else 'export'} draws no "
                        "figures)")
    if args.channels and args.out:
        raise UserError(f"--out {args.out}: --channels only prints its table, it writes no file")
    if args.profile is not None and (args.repair is not None or args.channels or args.export):
        raise UserError(f"--profile {args.profile}: only for the review (it judges the terrain invariant)")
    if args.no_plots and not args.out:
        raise UserError("--no-plots: only with --out (without --out the review writes no figures anyway)")


def _review_output(out: str, log: Path) -> Path:
    """The review's folder: the run's own (beside its run.mcap, where a new review replaces the last), or a
    folder of its own, where an earlier run's files are moved aside first (craterhaul.output.claim_output_dir)."""
    from craterhaul.output import claim_output_dir, prepare_output_directory

    if Path(out).resolve() == log.resolve().parent:
        return prepare_output_directory(out)
    return claim_output_dir(out, "review")


def _invariant_detail(invariant: dict) -> str:
    parts = [f"{invariant['detail']} ({invariant['breaks']} breaks)"] if invariant["held"] is False else []
    if invariant["not_judged"]:
        parts.append(f"{invariant['not_judged']} not judged: {invariant['not_judged_detail']}")
    return "; ".join(parts)


def _file_row(file: dict) -> str:
    skipped = len(file["skipped"])
    parts = "" if not skipped else f"{skipped} damaged part{'s' if skipped != 1 else ''} skipped"
    if file["complete"]:
        return "complete"
    if file["read_to_the_end"]:
        return f"DAMAGED: {parts}, read on to the end"
    return (f"INCOMPLETE: readable until t = {_number(file['readable_until_s'], ' s', 2)}"
            + (f" ({parts})" if parts else ""))


def run(args: argparse.Namespace) -> int:
    from ground.review_reader import check_mcap, nothing_read

    _check_flags(args)
    log = check_mcap(args.log)  # a missing or non-MCAP file fails here, before anything is written
    if args.repair is not None:
        return _repair(log, args.repair, args.overwrite)
    if args.channels or args.export:
        return _list_or_export(args, log)

    from ground.review import review_log

    # A bad profile is refused here, in one line, before the log is read or anything is written.
    profile = load_profile(args.profile) if args.profile is not None else None
    review = review_log(log, profile=profile)
    if not review.checked:
        raise nothing_read(log, review.state)
    if not review.recorded_by_us:  # every invariant would hold over nothing: exit 0 would say "safe"
        raise UserError(f"{log}: none of its channels is one the ground records (truth, sensor/N, command/N, "
                        "mavlink/..., ground/...): a log of another tool? --channels lists them, --export TOPIC "
                        "writes one")
    # The output directory only once the log is known to be worth it: a bad file leaves nothing behind.
    out = _review_output(args.out, log) if args.out else None
    summary, invariants, file = review.summary(), review.invariant_report(), review.file_report()
    _print_review(log, summary, invariants, file)
    if out is not None:
        _write_review(review, log, out, {"log": str(log), "summary": summary, "invariants": invariants,
                                         "file": file, "channels": review.channels()}, args.no_plots)
    if not all(i["held"] for i in invariants.values()):
        return 1
    # An unparsable message is a part of the log not read, as a damaged chunk is: held only in the rest.
    return 0 if file["complete"] and not summary["parse_errors"] else 3


def _repair(log: Path, out: str, overwrite: bool) -> int:
    from ground.repair import repair_log

    report = repair_log(log, out, overwrite)
    print(f"saved {report.saved} messages of {report.channels} channels to {report.out} (finalized and indexed)")
    print(f"  {log}: {report.where_it_broke()}")
    if report.lost_channels:
        print(f"  {len(report.lost_channels)} channels whose record was lost are under stand-in topics")
    return 0


def _summary_rows(summary: dict, file: dict) -> list[tuple[str, object]]:
    """The review's summary table, a row per figure."""
    result = summary["mission_result"]
    margin, tension, theta = summary["lowest_grip_margin"], summary["highest_tether_tension"], \
        summary["payload_theta_deg"]
    commands, duration = summary["commands"], summary["duration"]
    rows: list[tuple[str, object]] = [
        ("sim time recorded (s)", f"{duration['sim_s']:.2f}"),
        ("wall time, first to last message (s)", f"{duration['wall_s']:.2f}"),
    ]
    if duration["ground_run_wall_s"] is not None:
        rows.append(("wall time, ground's whole run (s)", f"{duration['ground_run_wall_s']:.2f} "
                     "(summary.json wall_time_s: the ground's start to its summary)"))
    unanswered = f"{commands['unanswered']} unanswered" + (
        f", {commands['not_judged']} answer maybe lost" if commands["not_judged"] else "")
    rows += [
        ("robots", summary["robots"]),
        ("hops per robot", _per_robot(summary["hops"])),
        ("failed grips per robot", _per_robot(summary["failed_grips"])),
        ("slips per robot", _per_robot(summary["slips"])),
        ("scheduled outages ([[faults]])", "; ".join(
            f"robot {o['robot']} {o['action']} at {o['since_s']:.2f} s" +
            ("" if o["back_s"] is None else f", back at {o['back_s']:.2f} s")
            for o in summary.get("scheduled_outages", [])) or "none"),
        ("final mode per robot", _per_robot(summary["final_modes"])),
        ("commands / final ACKs", f"{commands['sent']} sent, ACKs: {_counts(commands['final_acks'])}, {unanswered}"),
        ("events by severity", _counts(summary["events_by_severity"])),
        ("lowest grip margin (N)", "-" if margin is None else
         f"{margin['n']:.2f} (robot {margin['robot']}, t = {margin['time_s']:.2f} s)"),
        ("highest tether tension (N)", "-" if tension is None else
         f"{tension['n']:.2f} (tether {tension['robot']}, t = {tension['time_s']:.2f} s)"),
        ("payload vartheta max / mean", "-" if theta is None else f"{theta['max']:.2f} / {theta['mean']:.2f} deg"),
        ("mission result", "not in the log" if result is None else
         f"{'SUCCESS' if result['success'] else 'FAILURE'} ({result['end']})"),
        ("file", _file_row(file)),
        ("messages read", file["messages_read"]),
    ]
    if summary["parse_errors"]:
        rows.append(("unparsable messages", f"{summary['parse_errors']} (first: {summary['first_parse_error']})"))
    return rows


def _print_review(log: Path, summary: dict, invariants: dict, file: dict) -> None:
    from craterhaul.output import table

    print(table(["", log.name], _summary_rows(summary, file)))
    for line in file["lost"]:
        print(f"  lost: {line}")
    print()
    print(table(["invariant", "", "first break (s)", "detail"],
                [(name, "held" if i["held"] else "BROKEN", _number(i["first_break_time_s"]), _invariant_detail(i))
                 for name, i in invariants.items()]))


def _write_review(review, log: Path, out: Path, report: dict, no_plots: bool) -> None:
    """review.json and (unless `no_plots`) the figures; an earlier review's other figures are removed."""
    from craterhaul.output import write_json
    from ground.review import FIGURES

    write_json(out / "review.json", report)
    written = ["review.json"]
    if not no_plots:
        from craterhaul.app.review_plots import plot_review

        title = (review.mission_summary or {}).get("profile") or log.stem
        written += plot_review(review, out, str(title))
    # An earlier review's figures beside this review.json would pass for this log's: remove the
    # ones this review did not draw (only the names it writes, nothing else in the directory).
    stale = [name for name in FIGURES if name not in written and _remove_file(out / name)]
    print(f"\nwrote {', '.join(written)} to {out}"
          + (f"; removed {', '.join(stale)} of an earlier review" if stale else ""))


def _remove_file(path: Path) -> bool:
    """Remove a file (or a link), never a directory; whether there was one."""
    if not (path.is_file() or path.is_symlink()):
        return False
    path.unlink(missing_ok=True)
    return True


def _list_or_export(args: argparse.Namespace, log: Path) -> int:
    from craterhaul.output import prepare_output_directory, table, write_atomically
    from ground.review_reader import nothing_read

    if args.channels:
        from ground.review import review_log

        review = review_log(log, keep_series=False)
        if not review.checked:
            raise nothing_read(log, review.state)
        rows = [(c["topic"], c["schema"], c["messages"], "-" if c["rate_hz"] is None else f"{c['rate_hz']:.1f}")
                for c in review.channels()]
        print(table(["channel", "schema", "messages", "rate (Hz, wall)"], rows))
        file = review.file_report()
        if not file["complete"]:
            print(f"  file incomplete: {'; '.join(file['lost'])}")
        return 0
    from ground.review_export import export_csv

    text, count, _ = export_csv(log, args.export)  # an unknown topic fails here, before --out is made
    if args.out is None:
        sys.stdout.write(text)
    else:
        target = prepare_output_directory(args.out) / (args.export.replace("/", "_") + ".csv")
        write_atomically(target, text)
        print(f"wrote {count} rows to {target}", file=sys.stderr)
    return 0
