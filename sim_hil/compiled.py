"""Compile CasADi functions to native code once, and reuse them from a disk cache.

The generated C is hashed; the shared object lives under the user's cache directory, so every
process (plant, optimizer workers, tests) after the first loads it in milliseconds. Without a C
compiler the function runs in CasADi's own virtual machine: the same results, only slower.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca

_loaded: dict[str, ca.Function] = {}
_warned = False


def cache_directory() -> Path:
    base = os.environ.get("CRATERHAUL_CACHE") or os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    path = Path(base) / "craterhaul" / "native"
    path.mkdir(parents=True, exist_ok=True)
    return path


def compile_function(function: ca.Function) -> ca.Function:
    """A native build of `function` (same signature), or `function` itself where no compiler is."""
    global _warned
    compiler = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if compiler is None or os.environ.get("CRATERHAUL_NO_COMPILE"):
        if not _warned and compiler is None:
            print("craterhaul: no C compiler found; the plant runs interpreted (slower)", file=sys.stderr)
            _warned = True
        return function
    name = function.name()
    with tempfile.TemporaryDirectory() as scratch:
        generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        generator.add(function)
        generator.generate(scratch + os.sep)
        source = Path(scratch, f"{name}.c").read_bytes()
        digest = hashlib.sha256(source + ca.__version__.encode()).hexdigest()[:16]
        if digest in _loaded:
            return _loaded[digest]
        library = cache_directory() / f"{name}_{digest}.so"
        if not library.exists():
            partial = library.with_suffix(f".{os.getpid()}.tmp")
            subprocess.run([compiler, "-O2", "-shared", "-fPIC", "-o", str(partial), str(Path(scratch, f"{name}.c"))],
                           check=True, capture_output=True)
            os.replace(partial, library)  # atomic: concurrent builders never load a half-written file
    loaded = ca.external(name, str(library))
    _loaded[digest] = loaded
    return loaded
