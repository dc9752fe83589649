"""Writing results: whole files or nothing, tables for the terminal, problems reported the first few times."""

from __future__ import annotations

import json
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from craterhaul.errors import UserError


def prepare_output_directory(path: str | Path) -> Path:
    """Create the output directory, or say in one line why it cannot be."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UserError(f"--out {path}: cannot create directory ({error.strerror})") from None
    if not os.access(path, os.W_OK):
        raise UserError(f"--out {path}: directory is not writable")
    return path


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


class FirstFew:
    """Counts problems of one kind and prints the first `shown` of them, one line each, to stderr: a
    publisher gone wrong could otherwise flood a process's log. `count` is every one of them."""

    def __init__(self, prefix: str, shown: int = 3) -> None:
        self.prefix, self.shown, self.count = prefix, shown, 0

    def report(self, text: str) -> None:
        self.count += 1
        if self.count <= self.shown:
            print(f"{self.prefix}: {text}", file=sys.stderr, flush=True)
