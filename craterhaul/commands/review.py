"""`craterhaul review LOG.mcap [--out DIR] [--channels] [--export TOPIC]`: review a telemetry log.

Prints the summary and the safety invariants; with `--out` also writes review.json and the figures.
`--channels` and `--export` only list or export (no review). Exit 0 when every invariant held,
1 when one broke, 2 for a bad file or flag.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="MCAP log (the ground's run.mcap)")
    parser.add_argument("--out", default=None, help="directory for review.json, the figures and exports")
    parser.add_argument("--channels", action="store_true", help="list the channels with counts and rates")
    parser.add_argument("--export", metavar="TOPIC", default=None,
                        help="write a channel (or a MAVLink type such as HEARTBEAT) as CSV, to --out or stdout")
    parser.add_argument("--no-plots", action="store_true", help="with --out: review.json only")


def _number(value: float | None, unit: str = "", digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}{unit}"


def _per_robot(values: dict[str, int]) -> str:
    return "  ".join(f"{robot}: {count}" for robot, count in values.items()) or "-"


def _counts(values: dict[str, int]) -> str:
    return ", ".join(f"{key} {count}" for key, count in values.items()) or "none"


def run(args: argparse.Namespace) -> int:
    from craterhaul.output import prepare_output_directory, table, write_json
    from ground.review_reader import check_mcap

    log = check_mcap(args.log)  # a missing or non-MCAP file fails here, before anything is written
    out = prepare_output_directory(args.out) if args.out else None
    if args.channels or args.export:
        return _list_or_export(args, log, out)

    from ground.review import review_log

    review = review_log(log)
    summary, invariants, file = review.summary(), review.invariant_report(), review.file_report()
    result = summary["mission_result"]
    margin, tension, theta = summary["lowest_grip_margin"], summary["highest_tether_tension"], \
        summary["payload_theta_deg"]
    commands = summary["commands"]
    rows = [
        ("duration sim / wall (s)", f"{summary['duration']['sim_s']:.2f} / {summary['duration']['wall_s']:.2f}"),
        ("robots", summary["robots"]),
        ("hops per robot", _per_robot(summary["hops"])),
        ("failed grips per robot", _per_robot(summary["failed_grips"])),
        ("slips per robot", _per_robot(summary["slips"])),
        ("commands / final ACKs", f"{commands['sent']} sent, ACKs: {_counts(commands['final_acks'])}, "
                                  f"{commands['unanswered']} unanswered"),
        ("events by severity", _counts(summary["events_by_severity"])),
        ("lowest grip margin (N)", "-" if margin is None else
         f"{margin['n']:.2f} (robot {margin['robot']}, t = {margin['time_s']:.2f} s)"),
        ("highest tether tension (N)", "-" if tension is None else
         f"{tension['n']:.2f} (tether {tension['robot']}, t = {tension['time_s']:.2f} s)"),
        ("payload vartheta max / mean", "-" if theta is None else f"{theta['max']:.2f} / {theta['mean']:.2f} deg"),
        ("mission result", "not in the log" if result is None else
         f"{'SUCCESS' if result['success'] else 'FAILURE'} ({result['end']})"),
        ("file", "complete" if file["complete"] else
         f"INCOMPLETE: readable until t = {_number(file['readable_until_s'], ' s', 2)}"),
        ("messages read", file["messages_read"]),
    ]
    if summary["parse_errors"]:
        rows.append(("unparsable messages", f"{summary['parse_errors']} (first: {summary['first_parse_error']})"))
    print(table(["", log.name], rows))
    if not file["complete"]:
        for line in file["lost"]:
            print(f"  lost: {line}")
    print()
    print(table(["invariant", "", "first break (s)", "detail"],
                [(name, "held" if i["held"] else "BROKEN", _number(i["first_break_time_s"]),
                  i["detail"] if i["held"] else f"{i['detail']} ({i['breaks']} breaks)")
                 for name, i in invariants.items()]))
    if out is not None:
        write_json(out / "review.json", {"log": str(log), "summary": summary, "invariants": invariants,
                                         "file": file, "channels": review.channels()})
        written = ["review.json"]
        if not args.no_plots:
            from ground.review_plots import plot_review

            title = (review.mission_summary or {}).get("profile") or log.stem
            written += plot_review(review, out, str(title))
        print(f"\nwrote {', '.join(written)} to {out}")
    return 0 if all(i["held"] for i in invariants.values()) else 1


def _list_or_export(args: argparse.Namespace, log: Path, out: Path | None) -> int:
    from craterhaul.output import table, write_atomically

    if args.channels:
        from ground.review import review_log

        review = review_log(log, keep_series=False)
        rows = [(c["topic"], c["schema"], c["messages"], "-" if c["rate_hz"] is None else f"{c['rate_hz']:.1f}")
                for c in review.channels()]
        print(table(["channel", "schema", "messages", "rate (Hz, wall)"], rows))
        file = review.file_report()
        if not file["complete"]:
            print(f"  file incomplete: {'; '.join(file['lost'])}")
    if args.export:
        from ground.review_export import export_csv

        text, count, _ = export_csv(log, args.export)
        if out is None:
            sys.stdout.write(text)
        else:
            target = out / (args.export.replace("/", "_") + ".csv")
            write_atomically(target, text)
            print(f"wrote {count} rows to {target}", file=sys.stderr)
    return 0

