"""Compile CasADi functions to native code once, and reuse them from a disk cache.

The generated C is hashed; the shared object lives under the user's cache directory, so every
process (plant, optimizer workers, tests) after the first loads it in milliseconds. Without a C
compiler the function runs in CasADi's own virtual machine: the same results, only slower.
"""

from __future__ import annotations

import atexit
import ctypes
import fcntl
import hashlib
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterable
from pathlib import Path
from types import ModuleType

import casadi as ca

_loaded: dict[str, ca.Function] = {}
_warned = False
# Compilers running for this process (background builds): stopped, their partial output removed, when
# the process exits, so a short run leaves neither an orphaned compiler nor a half-written file.
_running: dict[subprocess.Popen, tuple[Path, Path]] = {}  # compiler -> (partial library, scratch folder)
_running_lock = threading.Lock()


_exiting = threading.Event()  # set at exit: a build stopped then is no failure to report


def _stop_running_compilers() -> None:
    _exiting.set()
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

# Bounds on one build, whatever the source: past either, the build stops and the function runs interpreted.
BUILD_TIME_LIMIT_S = 300.0  # wall clock (and each compiler process's CPU time)
BUILD_MEMORY_LIMIT_BYTES = 2 * 1024**3  # address space of each compiler process

# atexit does not run when the process is killed (SIGKILL, the OOM killer). On Linux the compiler is
# started under a shell that the kernel signals when its parent dies (PR_SET_PDEATHSIG) and that then
# removes the build's files and kills its whole process group: the gcc driver and its cc1, as and ld,
# which a death signal of their own would not reach (it is not inherited).
_PR_SET_PDEATHSIG = 1
_libc = ctypes.CDLL(None, use_errno=True) if sys.platform.startswith("linux") else None
_GROUP_GUARD = """partial=$1; shift; trap 'rm -rf "$TMPDIR" "$partial"; kill -9 0' TERM; "$@" & wait $!"""


def _bounded_start(parent: int):
    """The function the compiler's shell runs before it starts: limits, and death with `parent`."""
    memory, seconds = int(BUILD_MEMORY_LIMIT_BYTES), max(1, int(BUILD_TIME_LIMIT_S))

    def bound() -> None:  # runs in the child between fork and exec: plain system calls only
        resource.setrlimit(resource.RLIMIT_AS, (memory, memory))
        resource.setrlimit(resource.RLIMIT_CPU, (seconds, seconds))
        if _libc is not None:
            _libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
            if os.getppid() != parent:  # the parent died before the death signal was armed
                os._exit(1)

    return bound


def _compile(command: list[str], scratch: str, partial: Path) -> tuple[int | None, bytes]:
    """Run the compiler within the bounds: (exit status, its stderr); status None when stopped at the limit."""
    if _libc is not None:
        command = ["/bin/sh", "-c", _GROUP_GUARD, "craterhaul-cc", str(partial), *command]
    with _running_lock:
        try:
            process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                       start_new_session=True, preexec_fn=_bounded_start(os.getpid()),
                                       # its temporaries (cc*.s) go where a stopped build's are removed
                                       env={**os.environ, "TMPDIR": scratch})
        except OSError as error:  # could not start at all (within the memory bound, say)
            return 127, f"error: {error}".encode()
        _running[process] = (partial, Path(scratch))
    try:
        _, errors = process.communicate(timeout=BUILD_TIME_LIMIT_S)
        status: int | None = process.returncode
    except subprocess.TimeoutExpired:
        _kill_group(process)
        errors, status = b"", None
    finally:
        with _running_lock:
            _running.pop(process, None)
    return status, errors


def _kill_group(process: subprocess.Popen) -> None:
    try:
        os.killpg(process.pid, signal.SIGKILL)  # the shell, the driver and its cc1/as: they share a group
    except ProcessLookupError:
        pass
    process.communicate()


def _build_failure(name: str, status: int | None, errors: bytes) -> str:
    """One line saying why a build gave no library (the compiler's last line of stderr, if any)."""
    if status is None:
        return f"building {name} took over {BUILD_TIME_LIMIT_S:g} s (the limit); it runs interpreted (slower)"
    lines = [line.strip() for line in errors.decode(errors="replace").splitlines() if line.strip()]
    lines = [line for line in lines if "error" in line.lower()] or lines  # not gcc's advice on bug reports
    reason = lines[0][:200] if lines else (f"signal {-status}" if status < 0 else f"exit status {status}")
    return (f"building {name} failed within its bounds ({BUILD_MEMORY_LIMIT_BYTES / 2**30:g} GiB, "
            f"{BUILD_TIME_LIMIT_S:g} s): {reason}; it runs interpreted (slower)")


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


def shared_library(name: str, write_source, optimisation: str = "-O2", recipe: str | None = None) -> Path | None:
    """The cached shared object built from the C that `write_source(path)` writes, or None: no compiler,
    or a build that failed or passed its bounds (`BUILD_TIME_LIMIT_S`, `BUILD_MEMORY_LIMIT_BYTES`; one line
    on stderr says which). The compiler dies with this process, even a killed one (Linux).

    The library is keyed by the hash of its source; a file lock makes concurrent processes (a SIL
    mission's robots starting together) build it once while the others wait for it. With a `recipe` (a
    digest of everything the source is written from), the library is recorded under it, and a later call
    with the same recipe finds it without writing the source again (for the hop NLP, 0.56 CPU-s of every
    robot process's start).
    """
    compiler = _compiler()
    if compiler is None:
        return None
    if recipe is not None:
        known = library_by_recipe(recipe)
        if known is not None:
            return known
    library = _shared_library(name, write_source, optimisation, compiler)
    if library is not None and recipe is not None:
        _record_recipe(recipe, name, library)
    return library


def _shared_library(name: str, write_source, optimisation: str, compiler: str) -> Path | None:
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
                status, errors = _compile([compiler, optimisation, "-shared", "-fPIC", "-o", str(partial),
                                           str(source_path)], scratch, partial)
                if status != 0:
                    partial.unlink(missing_ok=True)
                    if not _exiting.is_set():
                        _notice(_build_failure(name, status, errors))
                    return None
                os.replace(partial, library)  # atomic: a reader never loads a half-written file
    return library


def compile_function(function: ca.Function, recipe: str | None = None) -> ca.Function:
    """A native build of `function` (same signature), or `function` itself (interpreted) where no compiler is
    or the build failed or passed its bounds. With a `recipe` (a digest of everything the function is built
    from), the library is recorded under it, so a later process loads it with `compiled_by_recipe` without
    building the expression again."""
    name = function.name()

    def write(path: Path) -> None:
        generator = ca.CodeGenerator(path.name, {"with_header": False})
        generator.add(function)
        generator.generate(str(path.parent) + os.sep)

    library = shared_library(name, write, recipe=recipe)
    if library is None:
        return function
    return _load(name, library)


def compiled_by_recipe(recipe: str) -> ca.Function | None:
    """The native function `compile_function` built before under `recipe`, loaded without building its
    expression again; None when there is none (no record, a torn one, a library gone or not loading)."""
    record = _recipe_record(recipe) if _compiler() is not None else None
    if record is None:
        return None
    try:
        return _load(*record)
    except RuntimeError:
        return None


def recipe_of(arguments: object, modules: Iterable[ModuleType]) -> str:
    """A recipe: the digest of what a native function is made from (the `arguments` it is built from, CasADi's
    version and the source of every module that builds or writes it, this one included). Two builds from one
    recipe give the same function."""
    digest = hashlib.sha256(repr((arguments, ca.__version__)).encode())
    for module in (*modules, sys.modules[__name__]):
        digest.update(Path(module.__file__).read_bytes())
    return digest.hexdigest()[:16]


def library_by_recipe(recipe: str) -> Path | None:
    """The shared library recorded under `recipe`, if the record is whole and the library still there (and
    native code is wanted: none without a compiler or with CRATERHAUL_NO_COMPILE)."""
    record = _recipe_record(recipe) if _compiler() is not None else None
    return None if record is None else record[1]


def _recipe_record(recipe: str) -> tuple[str, Path] | None:
    """(function name, library) recorded under `recipe`; None for no record, a torn one or a library gone."""
    try:
        name, library = _recipe_file(recipe).read_text().split()
    except (OSError, ValueError):
        return None
    path = cache_directory() / library
    return (name, path) if path.exists() else None


def _record_recipe(recipe: str, name: str, library: Path) -> None:
    record = _recipe_file(recipe)
    partial = record.with_suffix(f".{os.getpid()}.tmp")
    partial.write_text(f"{name} {library.name}\n")
    os.replace(partial, record)  # atomic: a reader never sees half a record


def _recipe_file(recipe: str) -> Path:
    return cache_directory() / f"recipe_{recipe}.txt"


def _load(name: str, library: Path) -> ca.Function:
    key = str(library)
    if key not in _loaded:
        _loaded[key] = ca.external(name, key)
    return _loaded[key]
