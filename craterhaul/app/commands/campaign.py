"""`craterhaul campaign PROFILE --runs N --out DIR`: N seeded variations of a mission on a Dask cluster.

Each run's seed, sensor noise and faults are drawn from the profile's [campaign] ranges
(docs/campaign.md). Runs go to a local cluster of --workers processes by default, or to the cluster
of `--scheduler tcp://HOST:PORT`; each is the mission in the worker's process, or with --sil a whole
`craterhaul sil` run. Writes DIR/campaign.json, DIR/campaign.csv (one row per run) and the figures
DIR/success_by_fault.png, DIR/fall_back.png, DIR/detection_latency_cdf.png. A DIR that holds a
campaign already is refused (nothing in it is touched); an earlier run of another command there is
moved aside to DIR.previous-<time> (craterhaul.output.claim_output_dir). Exit 0 when every run gave its row, 1 when a
run raised or had to be stopped, 2 on bad input (nothing written).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import time
import uuid
from pathlib import Path

from craterhaul.errors import UserError
from craterhaul.output import check_output_path, claim_output_dir, table, write_atomically, write_json
from craterhaul.profile import Profile, load_profile

CAMPAIGN_FILES = ("campaign.json", "campaign.csv")
MAX_RUNS = 100_000
MAX_WORKERS = 256


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("profile", help="mission profile (TOML); its [campaign] table gives the ranges drawn from")
    parser.add_argument("--runs", type=int, required=True, help="how many runs (each a seeded variation)")
    parser.add_argument("--out", required=True, help="directory for campaign.json/.csv and the figures (new)")
    parser.add_argument("--sil", action="store_true", help="each run as `craterhaul sil` processes (default: "
                                                            "the mission in the worker's process)")
    parser.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                        help="a running Dask scheduler (default: a local cluster started here)")
    parser.add_argument("--workers", type=int, default=None,
                        help="local cluster's worker processes (default: the cores, 1 with --sil)")
    parser.add_argument("--seed", type=int, default=None, help="the campaign's seed (default: campaign.seed, "
                                                                "else mission.seed)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _checked(args: argparse.Namespace) -> Profile:
    """The profile, with every flag and [campaign] value checked before anything is written."""
    profile = load_profile(args.profile)
    if not 1 <= args.runs <= MAX_RUNS:
        raise UserError(f"--runs {args.runs}: must be 1-{MAX_RUNS}")
    if args.seed is not None and not 0 <= args.seed <= 2**32 - 1:
        raise UserError(f"--seed {args.seed}: must be 0-{2**32 - 1}")
    if args.workers is not None:
        if args.scheduler is not None:
            raise UserError(f"--workers {args.workers}: only for the local cluster (the cluster of --scheduler "
                            "has the workers it was given)")
        if not 1 <= args.workers <= MAX_WORKERS:
            raise UserError(f"--workers {args.workers}: must be 1-{MAX_WORKERS}")
    from craterhaul.app.cluster import check_scheduler_address

    if args.scheduler is not None:
        check_scheduler_address(args.scheduler)
    out = check_output_path(args.out)  # empty, a file, under a file: refused before the cluster starts
    held = [name for name in CAMPAIGN_FILES if (out / name).exists()]
    if held:
        raise UserError(f"--out {out}: holds a campaign already ({', '.join(held)}); refused, nothing touched: "
                        "give a new directory")
    from craterhaul.app.campaign import check_campaign

    check_campaign(profile)
    return profile


class ProgressBar:
    """A bar on stderr redrawn in place on a terminal; elsewhere (a log) a line every 5% of the runs."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet, self.began, self.succeeded = total, quiet, time.perf_counter(), 0
        self.rows: list[dict] = []  # every row so far (what a stopped campaign still writes)
        self.terminal = sys.stderr.isatty()
        self.every = max(1, total // 20)

    def __call__(self, done: int, total: int, row: dict) -> None:
        self.rows.append(row)
        self.succeeded += int(row["success"])
        if self.quiet or not (self.terminal or done % self.every == 0 or done == total):
            return
        elapsed = time.perf_counter() - self.began
        rate = done / elapsed if elapsed > 0 else 0.0
        left = (total - done) / rate if rate > 0 else float("nan")
        filled = int(30 * done / total)
        text = (f"[{'#' * filled}{'.' * (30 - filled)}] {done}/{total} runs, {self.succeeded} succeeded, "
                f"{rate:.2f} runs/s, {elapsed:.0f} s, {left:.0f} s left")
        print(("\r" + text) if self.terminal else text, end="" if self.terminal and done < total else "\n",
              file=sys.stderr, flush=True)


def _write(out: Path, profile: Profile, meta: dict, rows: list[dict], figures: dict) -> list[Path]:
    from craterhaul.app.campaign import csv_text
    from craterhaul.app.campaign_plots import (
        plot_detection_latency_cdf,
        plot_fall_back_histogram,
        plot_success_by_kind,
    )

    name = profile.mission.name
    write_json(out / "campaign.json", {**meta, "figures": figures, "runs": rows})
    write_atomically(out / "campaign.csv", csv_text(rows))
    paths = [out / "success_by_fault.png", out / "fall_back.png", out / "detection_latency_cdf.png"]
    plot_success_by_kind(figures["by_kind"], f"{name}: success rate per fault kind ({len(rows)} runs)", paths[0])
    plot_fall_back_histogram(rows, f"{name}: payload fall-back ({len(rows)} runs)", paths[1])
    plot_detection_latency_cdf(rows, f"{name}: detection latency ({len(rows)} runs)", paths[2])
    return [out / "campaign.json", out / "campaign.csv", *paths]


class _StopOnSignal:
    """SIGTERM as Ctrl-C: either one ends the campaign through the same path (its processes ended, its rows so
    far written)."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on_signal(self, signum: int, _frame: object) -> None:
        if self.received is None:
            self.received = signum
            raise KeyboardInterrupt

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _stopped(signum: int, mark: str, out: Path | None, profile: Profile, seed: int, args: argparse.Namespace,
             progress: ProgressBar, began: float, threads: int) -> int:
    """A campaign stopped by SIGINT or SIGTERM: every process of its runs ended, the runs done so far written
    (campaign.json says it was stopped); exit 130 or 143."""
    from craterhaul.app.campaign import csv_text, stop_campaign_processes

    name = signal.Signals(signum).name
    print(f"\ncampaign: {name}: stopping every run's processes", file=sys.stderr, flush=True)
    left = stop_campaign_processes(mark)
    rows = sorted(progress.rows, key=lambda row: row["run"])
    if out is not None:
        meta = {"profile": profile.mission.name, "source": profile.source, "seed": seed, "run_count": args.runs,
                "runner": "sil" if args.sil else "in-process", "scheduler": args.scheduler or "local",
                "worker_threads": threads, "wall_time_s": time.perf_counter() - began, "stopped_by": name,
                "runs_done": len(rows), "campaign": dataclasses.asdict(profile.campaign)}
        write_json(out / "campaign.json", {**meta, "runs": rows})
        write_atomically(out / "campaign.csv", csv_text(rows))
    wrote = "" if out is None else f"; wrote {out / 'campaign.json'} and campaign.csv"
    print(f"campaign: stopped by {name} after {len(rows)} of {args.runs} runs ({left} process(es) had to be "
          f"killed){wrote}", file=sys.stderr, flush=True)
    return 130 if signum == signal.SIGINT else 143


def run(args: argparse.Namespace) -> int:
    profile = _checked(args)
    from craterhaul.app.campaign import campaign_seed, draw_runs, run_campaign
    from craterhaul.app.cluster import cluster_threads, dask_client

    seed = campaign_seed(profile, args.seed)
    specs = draw_runs(profile, args.runs, seed)
    workers = args.workers if args.workers is not None else (1 if args.sil else None)
    began = time.perf_counter()
    from craterhaul.app.campaign import CAMPAIGN_MARK

    mark = os.environ[CAMPAIGN_MARK] = uuid.uuid4().hex  # the local workers and every process they start carry it
    progress, out, threads = ProgressBar(args.runs, args.quiet), None, 0
    stop = _StopOnSignal()
    try:
        with dask_client(args.scheduler, workers) as client:
            # Once the cluster stands (a refused --scheduler writes nothing); an earlier run of another command
            # there is moved aside, said so, as every command does (a campaign there was refused in _checked).
            out = claim_output_dir(args.out, "campaign")
            threads = cluster_threads(client)
            if not args.quiet:
                print(f"campaign of {args.runs} {'--sil' if args.sil else 'in-process'} runs of "
                      f"{profile.mission.name} (seed {seed}) on {threads} worker thread(s) "
                      f"({args.scheduler or 'local cluster'})", file=sys.stderr, flush=True)
            try:
                rows = run_campaign(client, profile, specs, sil=args.sil, progress=progress)
            except KeyboardInterrupt:
                # Stopped while the cluster stands: the runs' processes end first, so each worker's task returns
                # and the cluster closes in order (closed around a running task, a worker logs a traceback).
                return _stopped(stop.received or signal.SIGINT, mark, out, profile, seed, args, progress, began,
                                threads)
    except KeyboardInterrupt:
        return _stopped(stop.received or signal.SIGINT, mark, out, profile, seed, args, progress, began, threads)
    finally:
        stop.restore()
    from craterhaul.app.campaign import aggregate

    figures = aggregate(rows)
    meta = {"profile": profile.mission.name, "source": profile.source, "seed": seed, "run_count": args.runs,
            "runner": "sil" if args.sil else "in-process", "scheduler": args.scheduler or "local",
            "worker_threads": threads, "wall_time_s": time.perf_counter() - began,
            "campaign": dataclasses.asdict(profile.campaign)}
    written = _write(out, profile, meta, rows, figures)
    table_rows = [(kind, entry["runs"], entry["succeeded"], f"{100 * entry['success_rate']:.0f}%")
                  for kind, entry in figures["by_kind"].items()]
    print(table(["fault kind", "runs", "succeeded", "success rate"], table_rows))
    fall_back, latency = figures["max_payload_fall_back_m"], figures["max_detection_latency_s"]
    print(f"most released at once {figures['max_released_at_once']}, largest fall-back "
          f"{'-' if fall_back is None else f'{fall_back:.3f} m'}, longest detection latency "
          f"{'-' if latency is None else f'{latency:.3f} s'}, {figures['slips']} slips, "
          f"{figures['failed_grips']} failed grips, {figures['errors']} run(s) with an error; "
          f"{meta['wall_time_s']:.1f} s")
    print("wrote " + ", ".join(str(path) for path in written))
    return 1 if figures["errors"] else 0
