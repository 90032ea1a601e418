"""Small C functions built once with the system's C compiler and called through :mod:`ctypes`.

Some inner loops of the library are a few lines of plain C whose numbers are those of torch's
ops bit for bit (:mod:`~hysteretic_torchrl.mt19937`'s uniforms, Fig. 2's trial sums), where
torch would make them one element or one op at a time. :func:`load` builds such a source
(a file of ``csrc/``) into a shared library in the cache folder (:mod:`~hysteretic_torchrl.cache`;
named by a hash of source, compiler and its version, and machine;
written through a temp file and a rename, so concurrent builds do not clash) and loads it;
a call through :mod:`ctypes` releases the GIL. Where no compiler works, it gives None and
the caller runs its torch ops instead.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

from hysteretic_torchrl import cache

_LOCK = threading.Lock()
_LOADED: dict[str, Any] = {}  # by source: the library, or None where it could not be built
FLAGS = ("-O3", "-shared", "-fPIC")


SOURCES = Path(__file__).parent / "csrc"  # the C sources, one file each


def source(*names: str) -> str:
    """The text of the C files ``names`` of :data:`SOURCES`, one after the other (a header
    first: ``source("clones.h", "mt19937.c")``)."""
    return "".join((SOURCES / name).read_text() for name in names)


@functools.cache
def compiler_version(compiler: str) -> str | None:
    """The first line ``compiler --version`` prints; None where it does not run."""
    try:
        done = subprocess.run(
            [compiler, "--version"], capture_output=True, text=True, timeout=30, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return (done.stdout.splitlines() or [""])[0].strip()


def compilers() -> list[str]:
    """The C compilers tried, in order (``$CC``, else cc, gcc, clang, g++)."""
    return [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang", "g++"]


def load(name: str, source: str, signatures: dict[str, tuple[list, Any]]) -> Any | None:
    """The library of C ``source``, built at the first call (``$CC``, else cc, gcc, clang,
    g++: a C++ driver compiles it as C), its functions typed by ``signatures`` (``{function:
    (argtypes, restype)}``); None where it cannot be built or loaded."""
    with _LOCK:
        if source not in _LOADED:
            library = None
            for compiler in compilers():
                library = _build(name, source, compiler)
                if library is not None:
                    break
            if library is not None:
                for function, (argtypes, restype) in signatures.items():
                    getattr(library, function).argtypes = argtypes
                    getattr(library, function).restype = restype
            _LOADED[source] = library
        return _LOADED[source]


def _build(name: str, source: str, compiler: str) -> Any | None:
    version = compiler_version(compiler)
    if version is None:
        return None
    key = "\n".join([source, compiler, version, *FLAGS, platform.machine(), sys.platform])
    folder = cache.writable() or cache.scratch()  # unusable: built for this process alone
    path = folder / f"{name}_{hashlib.sha256(key.encode()).hexdigest()[:16]}.so"
    try:
        if not path.exists():
            with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
                file = Path(tmp) / f"{name}.c"
                file.write_text(source)
                built = Path(tmp) / path.name
                command = [compiler, *FLAGS, "-o", str(built), "-x", "c", str(file)]
                subprocess.run(command, check=True, capture_output=True, timeout=120)
                os.replace(built, path)
        return ctypes.CDLL(str(path))
    except (OSError, subprocess.SubprocessError):  # no such compiler, a read-only home
        return None
