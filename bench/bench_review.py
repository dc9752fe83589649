"""Issue 8's speed figure: reviewing a log of 1,000,000 messages (summary and invariants) in under 10 s.

Writes a synthetic log with the recorder's real channel layout (`ground.review_synthetic.write_log`:
truth, sensor/<i>, command/<i>, MAVLink telemetry, commands with ACKs, 3 robots), then times
`review_log` + the summary, invariant and file reports (median of --repeats), the figures once, and,
for comparison, mcap's own NonSeekingReader with orjson parsing every message.

Run: .venv/bin/python bench/bench_review.py [--messages 1000000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import orjson  # noqa: E402
from machine import machine_description, median_of, timed  # noqa: E402
from mcap.reader import NonSeekingReader  # noqa: E402

from ground.review import review_log  # noqa: E402
from ground.review_synthetic import write_log  # noqa: E402

TARGET_S = 10.0


def frames_for(messages: int, workdir: Path) -> int:
    """How many frames give `messages` (the layout's messages per frame, measured on a small log)."""
    sample = 5000
    per_frame = write_log(workdir / "probe.mcap", sample, command_every=500) / sample
    return int(messages / per_frame) + 1


CPU_SECONDS: list[float] = []


def review_once(path: Path) -> float:
    def work() -> None:
        review = review_log(path)
        review.summary()
        review.invariant_report()
        review.file_report()

    cpu = time.process_time()
    wall = timed(work)
    CPU_SECONDS.append(time.process_time() - cpu)  # on a shared machine, CPU time says what wall time hides
    return wall


def mcap_reader_once(path: Path) -> float:
    def work() -> None:
        with open(path, "rb") as stream:
            for _schema, _channel, message in NonSeekingReader(stream).iter_messages(log_time_order=False):
                orjson.loads(message.data)

    return timed(work)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"machine: {machine_description()}")
    with tempfile.TemporaryDirectory(prefix="bench_review_") as directory:
        workdir = Path(directory)
        path = workdir / "big.mcap"
        frames = frames_for(args.messages, workdir)
        began = time.perf_counter()
        written = write_log(path, frames, command_every=500)
        print(f"log: {written:,} messages, {frames:,} frames ({frames * 0.02:,.0f} s of sim time), "
              f"{path.stat().st_size / 1e6:.1f} MB, written in {time.perf_counter() - began:.1f} s")
        median, values = median_of(args.repeats, lambda: review_once(path))
        rate = written / median
        verdict = "PASS" if median < TARGET_S else "FAIL"
        print(f"review (summary + invariants): median {median:.2f} s of {', '.join(f'{v:.2f}' for v in values)} "
              f"-> {rate:,.0f} messages/s  [{verdict}: target < {TARGET_S:g} s]; "
              f"CPU {', '.join(f'{v:.2f}' for v in CPU_SECONDS)} s")
        review = review_log(path)
        held = all(i["held"] for i in review.invariant_report().values())
        print(f"  every invariant held: {held}; messages read {review.file_report()['messages_read']:,}")
        from craterhaul.app.review_plots import plot_review

        plots_s = timed(lambda: plot_review(review, workdir, "bench"))
        print(f"figures (5 PNGs, about 4k points a series): {plots_s:.2f} s")
        baseline = mcap_reader_once(path)
        print(f"for comparison, mcap NonSeekingReader + orjson.loads of every message: {baseline:.2f} s "
              f"({written / baseline:,.0f} messages/s)")
    return 0 if verdict == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())
