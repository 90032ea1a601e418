"""Small C functions built once with the system's C compiler and called through :mod:`ctypes`.

Some inner loops of the library are a few lines of plain C whose numbers are those of torch's
ops bit for bit (:mod:`~hysteretic_torchrl.mt19937`'s uniforms, Fig. 2's trial sums), where
torch would make them one element or one op at a time. :func:`load` builds such a source
into a shared library in a cache folder (named by a hash of source, compiler and machine;
written through a temp file and a rename, so concurrent builds do not clash) and loads it;
a call through :mod:`ctypes` releases the GIL. Where no compiler works, it gives None and
the caller runs its torch ops instead.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

_LOCK = threading.Lock()
_LOADED: dict[str, Any] = {}  # by source: the library, or None where it could not be built
FLAGS = ("-O3", "-shared", "-fPIC")
# A source's preamble for its hot functions, marked CLIB_CLONES: GCC 6+ and Clang 14+ on x86-64
# glibc build each twice, for AVX2 and for the baseline, and the loader picks the one the CPU
# runs (an ifunc), so one library serves every machine that shares the cache folder; elsewhere
# the baseline alone. The clones run the same operations in the same order (no FMA: AVX2
# alone does not contract), so the numbers are the same.
CLONES = r"""
#include <stdint.h>
#if defined(__x86_64__) && defined(__GLIBC__) && \
    (defined(__clang__) ? __clang_major__ >= 14 : __GNUC__ >= 6)
#define CLIB_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLIB_CLONES
#endif
"""


def cache_dir() -> Path:
    """Where the built libraries are kept (``$XDG_CACHE_HOME`` or ``~/.cache``)."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "hysteretic_torchrl"


def load(name: str, source: str, signatures: dict[str, tuple[list, Any]]) -> Any | None:
    """The library of C ``source``, built at the first call (``$CC``, else cc, gcc, clang,
    g++: a C++ driver compiles it as C), its functions typed by ``signatures`` (``{function:
    (argtypes, restype)}``); None where it cannot be built or loaded."""
    with _LOCK:
        if source not in _LOADED:
            compilers = (
                [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang", "g++"]
            )
            library = None
            for compiler in compilers:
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
    key = "\n".join([source, compiler, *FLAGS, platform.machine(), sys.platform])
    path = cache_dir() / f"{name}_{hashlib.sha256(key.encode()).hexdigest()[:16]}.so"
    try:
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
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
