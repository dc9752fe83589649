"""Compile CasADi functions to native code once, and reuse them from a disk cache.

The generated C is hashed; the shared object lives under the user's cache directory, so every
process (plant, optimizer workers, tests) after the first loads it in milliseconds. Without a C
compiler the function runs in CasADi's own virtual machine: the same results, only slower.
"""

from __future__ import annotations

import atexit
import fcntl
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import casadi as ca

_loaded: dict[str, ca.Function] = {}
_warned = False
# Compilers running for this process (background builds): stopped, their partial output removed, when
# the process exits, so a short run leaves neither an orphaned compiler nor a half-written file.
_running: dict[subprocess.Popen, tuple[Path, Path]] = {}  # compiler -> (partial library, scratch folder)
_running_lock = threading.Lock()


def _stop_running_compilers() -> None:
    with _running_lock:
        for process, (partial, scratch) in list(_running.items()):
            try:
                os.killpg(process.pid, signal.SIGKILL)  # the driver and its cc1/as: they share a group
            except ProcessLookupError:
                pass
            process.wait()
            partial.unlink(missing_ok=True)
            shutil.rmtree(scratch, ignore_errors=True)
        _running.clear()


atexit.register(_stop_running_compilers)


def cache_directory() -> Path:
    base = os.environ.get("CRATERHAUL_CACHE") or os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    path = Path(base) / "craterhaul" / "native"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _compiler() -> str | None:
    global _warned
    compiler = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if compiler is None or os.environ.get("CRATERHAUL_NO_COMPILE"):
        if not _warned and compiler is None:
            print("craterhaul: no C compiler found; the model runs interpreted (slower)", file=sys.stderr)
            _warned = True
        return None
    return compiler


def _notice(text: str) -> None:
    # A build takes seconds to a minute: say what the wait is for, on stderr so tables on stdout stay clean.
    print(f"craterhaul: {text}", file=sys.stderr, flush=True)


def shared_library(name: str, write_source, optimisation: str = "-O2") -> Path | None:
    """The cached shared object built from the C that `write_source(path)` writes, or None (no compiler).

    The library is keyed by the hash of its source; a file lock makes concurrent processes (a SIL
    mission's robots starting together) build it once while the others wait for it.
    """
    compiler = _compiler()
    if compiler is None:
        return None
    with tempfile.TemporaryDirectory() as scratch:
        source_path = Path(scratch, f"{name}.c")
        write_source(source_path)
        source = source_path.read_bytes()
        digest = hashlib.sha256(source + ca.__version__.encode() + optimisation.encode()).hexdigest()[:16]
        library = cache_directory() / f"{name}_{digest}.so"
        if library.exists():
            return library
        with open(cache_directory() / f"{name}_{digest}.lock", "w") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                _notice(f"waiting for another process to finish building {name} to native code")
                fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
            if not library.exists():
                _notice(f"building {name} to native code (first use only; cached in {cache_directory()})")
                partial = library.with_suffix(f".{os.getpid()}.tmp")
                with _running_lock:
                    process = subprocess.Popen([compiler, optimisation, "-shared", "-fPIC", "-o", str(partial),
                                                str(source_path)], stdout=subprocess.DEVNULL,
                                               stderr=subprocess.PIPE, start_new_session=True,
                                               # its temporaries (cc*.s) go where a stopped build's are removed
                                               env={**os.environ, "TMPDIR": scratch})
                    _running[process] = (partial, Path(scratch))
                _, errors = process.communicate()
                with _running_lock:
                    _running.pop(process, None)
                if process.returncode != 0:
                    partial.unlink(missing_ok=True)
                    raise subprocess.CalledProcessError(process.returncode, compiler, stderr=errors)
                os.replace(partial, library)  # atomic: a reader never loads a half-written file
    return library


def compile_function(function: ca.Function) -> ca.Function:
    """A native build of `function` (same signature), or `function` itself where no compiler is."""
    name = function.name()

    def write(path: Path) -> None:
        generator = ca.CodeGenerator(path.name, {"with_header": False})
        generator.add(function)
        generator.generate(str(path.parent) + os.sep)

    library = shared_library(name, write)
    if library is None:
        return function
    key = str(library)
    if key not in _loaded:
        _loaded[key] = ca.external(name, key)
    return _loaded[key]
