"""The craterhaul MAVLink 2 dialect, generated on first use with pymavlink's mavgen.

Nothing generated is committed: the Python module is written to a cache directory keyed by a hash of the
dialect XML files (and the pymavlink version), imported with importlib, and kept for the rest of the process.
Several processes may generate at once: each writes into its own temporary directory and renames the
finished file into place with os.replace, which is atomic on one filesystem.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import io
import os
import sys
import tempfile
import threading
from pathlib import Path
from types import ModuleType

import pymavlink
from pymavlink.generator import mavgen, mavparse

DIALECT_DIR = Path(__file__).resolve().parent
DIALECT_XML = DIALECT_DIR / "craterhaul.xml"
# craterhaul.xml includes common.xml, which includes standard.xml, which includes minimal.xml: all four
# are copies from pymavlink/dialects/v20 kept beside ours so generation never depends on the install tree.
DIALECT_FILES = ("craterhaul.xml", "common.xml", "standard.xml", "minimal.xml")
MODULE_FILE = "craterhaul_dialect.py"

_lock = threading.Lock()
_loaded: dict[str, ModuleType] = {}


class DialectError(RuntimeError):
    """The dialect could not be generated or imported."""


def dialect_hash() -> str:
    """Hash of every XML file that shapes the generated module, and of the generator's version."""
    digest = hashlib.sha256()
    digest.update(f"pymavlink {pymavlink.__version__} wire 2.0 Python3\n".encode())
    for name in DIALECT_FILES:
        digest.update(name.encode() + b"\0")
        digest.update((DIALECT_DIR / name).read_bytes())
    return digest.hexdigest()[:20]


def cache_root() -> Path:
    """Where generated dialects live: $XDG_CACHE_HOME/craterhaul, else ~/.cache/craterhaul."""
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "craterhaul" / "mavlink"


def _writable_dir(candidates: list[Path]) -> Path:
    for candidate in candidates:
        try:
            candidate.mkdir(parents=True, exist_ok=True)
            probe = tempfile.NamedTemporaryFile(dir=candidate, prefix=".probe-", delete=True)
            probe.close()
            return candidate
        except OSError:
            continue
    raise DialectError(
        "no writable cache directory for the generated MAVLink dialect: " + ", ".join(map(str, candidates))
    )


def _generate(target: Path) -> None:
    """Run mavgen into a private temp dir next to target, then move the result into place atomically."""
    work = Path(tempfile.mkdtemp(prefix=".gen-", dir=target.parent))
    try:
        output = work / MODULE_FILE
        opts = mavgen.Opts(
            str(output), wire_protocol=mavparse.PROTOCOL_2_0, language="Python3", validate=False
        )
        chatter = io.StringIO()
        # mavgen prints progress on stdout and calls exit() on some XML errors: keep both contained.
        try:
            with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
                ok = mavgen.mavgen(opts, [str(DIALECT_XML)])
        except (Exception, SystemExit) as error:
            raise DialectError(
                f"mavgen failed on {DIALECT_XML}: {error}\n{chatter.getvalue()[-2000:]}"
            ) from None
        if not ok or not output.exists():
            raise DialectError(f"mavgen failed on {DIALECT_XML}:\n{chatter.getvalue()[-2000:]}")
        os.replace(output, target)
    finally:
        for leftover in work.iterdir():
            with contextlib.suppress(OSError):
                leftover.unlink()
        with contextlib.suppress(OSError):
            work.rmdir()


def load_dialect() -> ModuleType:
    """The generated dialect module (generated on first call, then cached per process and on disk)."""
    key = dialect_hash()
    with _lock:
        module = _loaded.get(key)
        if module is not None:
            return module
        fallback = Path(tempfile.gettempdir()) / f"craterhaul-{os.getuid()}" / "mavlink"
        directory = _writable_dir([cache_root() / key, fallback / key])
        target = directory / MODULE_FILE
        if not target.exists():
            _generate(target)
        try:
            module = _import(key, target)
        except DialectError:
            # A cache file damaged by hand or by a full disk: generate it again, once.
            _generate(target)
            module = _import(key, target)
        _loaded[key] = module
        return module


def _import(key: str, target: Path) -> ModuleType:
    name = f"craterhaul_mavlink_{key}"
    spec = importlib.util.spec_from_file_location(name, target)
    if spec is None or spec.loader is None:
        raise DialectError(f"cannot import the generated dialect {target}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as error:
        del sys.modules[name]
        raise DialectError(f"cannot import the generated dialect {target}: {error}") from error
    return module
