"""Writing results: whole files or nothing, tables for the terminal, problems reported the first few times."""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from craterhaul.errors import UserError


def check_output_path(path: str | Path, flag: str = "--out") -> Path:
    """An output folder's path, refused in one line when it cannot be one: empty (it would mean the current
    directory), not text the file system takes, or an existing file. Nothing is created."""
    text = os.fspath(path)
    if not text.strip():
        raise UserError(f"{flag} {text!r}: an empty path (say '.' for the current directory)")
    if "\0" in text:
        raise UserError(f"{flag} {text!r}: a path cannot hold a NUL character")
    try:
        text.encode(sys.getfilesystemencoding(), "surrogateescape")
    except UnicodeEncodeError:
        raise UserError(f"{flag} {text!r}: not a name this file system can hold") from None
    candidate = Path(text)
    try:
        exists_as_other = candidate.exists() and not candidate.is_dir()
    except OSError as error:
        raise UserError(f"{flag} {text!r}: cannot be read ({error.strerror})") from None
    if exists_as_other:
        raise UserError(f"{flag} {text!r}: is a file, not a directory")
    parent = next((p for p in candidate.absolute().parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise UserError(f"{flag} {text!r}: {parent} is a file, not a directory")
    return candidate


def prepare_output_directory(path: str | Path, flag: str = "--out") -> Path:
    """Create the output directory, or say in one line why it cannot be."""
    path = check_output_path(path, flag)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"{flag} {path}: cannot create directory ({error.strerror})") from None
    if not os.access(path, os.W_OK):
        raise UserError(f"{flag} {path}: directory is not writable")
    return path


# -- one run per output folder ---------------------------------------------------------------------------
# A folder a run writes into holds RUN_MARKER: the command, its pid and the process's start time (so a
# reused pid is not taken for the run) and the entries that were there before it and are not its own.
RUN_MARKER = ".craterhaul-run.json"
# What runs write, for folders written before the marker existed.
RUN_OUTPUT_NAMES = frozenset({
    "summary.json", "run.mcap", "bus.json", "logs", "plan.json", "plan.png", "snapshots.png", "robot_y.png",
    "grip.json", "fig3_grip.png", "pareto.json", "pareto.csv", "fitness.png", "review.json", "tether_tensions.png",
    "estimator_error.png", "grip_timeline.png", "payload_path.png", "robot_heights.png", "best.toml",
    "campaign.csv"})


def _process_start(pid: int) -> str | None:
    """The kernel's start time of `pid` (Linux), None where it cannot be read."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[19]


def _alive(pid: int, start: str | None) -> bool:
    if pid <= 0:  # 0 and negative pids name process groups, not a run
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    except (OverflowError, ValueError):
        return False
    return start is None or _process_start(pid) in (None, start)


def _read_marker(folder: Path) -> dict | None:
    try:
        marker = json.loads((folder / RUN_MARKER).read_text())
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) else None


def _earlier_run_entries(folder: Path, marker: dict | None) -> tuple[list[Path], list[str]]:
    """The entries of `folder` an earlier run wrote, and those it kept (not a run's: left where they are)."""
    entries = sorted(folder.iterdir())
    if marker is not None:
        kept = {str(name) for name in marker.get("kept", []) if isinstance(name, str)}
    else:
        kept = {entry.name for entry in entries if entry.name not in RUN_OUTPUT_NAMES
                and not entry.name.endswith(".mcap")}
    return [entry for entry in entries if entry.name not in kept], sorted(kept & {e.name for e in entries})


def _move_aside(folder: Path, entries: list[Path], flag: str) -> Path:
    """Move `entries` into a new sibling `FOLDER.previous-<UTC time>` and return it."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    resolved = folder.resolve()  # "." has no name of its own: its sibling is named after what it is
    for attempt in range(1000):
        aside = resolved.parent / (f"{resolved.name}.previous-{stamp}" + (f"-{attempt}" if attempt else ""))
        try:
            aside.mkdir()
            break
        except FileExistsError:
            continue
        except OSError as error:
            raise UserError(f"{flag} {folder}: holds an earlier run and cannot move it aside ({error.strerror})") \
                from None
    for entry in entries:
        try:
            os.rename(entry, aside / entry.name)
        except OSError as error:
            raise UserError(f"{flag} {folder}: cannot move the earlier run's {entry.name} to {aside} "
                            f"({error.strerror})") from None
    return aside


def claim_output_dir(path: str | Path, command: str, flag: str = "--out") -> Path:
    """The output folder of a new run of `command`, before anything of it is written.

    Created if missing. A folder holding an earlier run's files gets them moved into a sibling
    `DIR.previous-<UTC time>` (one line on stderr says so), so files of two runs never mix and an old
    run.mcap is never overwritten; files that are not a run's (a folder of other things) stay. A folder
    that a live run is writing is refused, unless that run is this process's parent (`sil` starts the
    ground station with its own --out). UserError, one line, when the folder cannot be one.
    """
    folder = check_output_path(path, flag)
    if folder.is_dir():
        marker = _read_marker(folder)
        pid = marker.get("pid") if marker is not None else None
        if type(pid) is int and pid != os.getpid() and _alive(pid, marker.get("process_start")):
            if pid == os.getppid():
                return folder  # our parent's run: we write into it
            raise UserError(f"{flag} {folder}: a live run is writing it ({marker.get('command', '?')}, pid {pid}); "
                            "choose another folder or stop that run")
        earlier, kept = _earlier_run_entries(folder, marker)
        if earlier:
            aside = _move_aside(folder, earlier, flag)
            print(f"craterhaul {command}: {flag} {folder} held an earlier run: moved it to {aside}",
                  file=sys.stderr, flush=True)
    else:
        kept = []
    folder = prepare_output_directory(folder, flag)
    write_json(folder / RUN_MARKER, {"command": command, "pid": os.getpid(),
                                     "process_start": _process_start(os.getpid()),
                                     "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                     "kept": kept})
    return folder


# The process's umask, read once at import (reading it means setting it, which is not thread-safe).
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def _temporary_beside(path: Path, suffix: str) -> tuple[int, str]:
    """A temporary file next to `path` (renamed onto it once whole), with the permissions an ordinary
    write would give (mkstemp's own are owner-only)."""
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.fchmod(handle, 0o666 & ~_UMASK)
    return handle, temporary


def write_atomically(path: str | Path, data: bytes | str) -> None:
    """Write through a temporary file and rename, so a reader never sees a half-written file."""
    path = Path(path)
    payload = data.encode() if isinstance(data, str) else data
    handle, temporary = _temporary_beside(path, ".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(payload)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_json(path: str | Path, data: Any) -> None:
    write_atomically(path, json.dumps(data, indent=2) + "\n")


def save_figure(figure, path: str | Path) -> None:
    """Save a matplotlib figure as PNG atomically."""
    path = Path(path)
    handle, temporary = _temporary_beside(path, ".png")
    os.close(handle)
    try:
        figure.savefig(temporary, dpi=120, bbox_inches="tight")
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain aligned text table."""
    def cell(value: Any) -> str:
        if isinstance(value, float):
            return f"{value:.3f}"
        return str(value)

    cells = [[cell(v) for v in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def robots_named(indices: Sequence[int]) -> str:
    """Robot indices for a result table: "none", "robot 0", "robots 0, 2" (a bare "0" read as a count)."""
    if not indices:
        return "none"
    return f"robot{'s' if len(indices) > 1 else ''} {', '.join(map(str, indices))}"


class FirstFew:
    """Counts problems of one kind and prints the first `shown` of them, one line each, to stderr: a
    publisher gone wrong could otherwise flood a process's log. `count` is every one of them."""

    def __init__(self, prefix: str, shown: int = 3) -> None:
        self.prefix, self.shown, self.count = prefix, shown, 0

    def report(self, text: str) -> None:
        self.count += 1
        if self.count <= self.shown:
            print(f"{self.prefix}: {text}", file=sys.stderr, flush=True)
