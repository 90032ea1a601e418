"""The library's cache folder: built C routines and stored kernels, kept between runs.

``$XDG_CACHE_HOME/hysteretic_torchrl`` (else ``~/.cache/hysteretic_torchrl``). Where it cannot
be used (a file in its path, no write permission, a full disk), :func:`writable` says so in one
line on stderr, once per process, and answers None: the run goes on without storing, and C
routines are built in a folder of the process's own (:func:`scratch`), removed at exit.
"""

from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
import threading
from pathlib import Path

_LOCK = threading.Lock()
_WARNED: set[str] = set()
_SCRATCH: list[Path] = []


def cache_dir() -> Path:
    """Where the built libraries and stored kernels are kept (``$XDG_CACHE_HOME`` or
    ``~/.cache``, then ``hysteretic_torchrl``)."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "hysteretic_torchrl"


def unusable(folder: Path) -> str | None:
    """Why ``folder`` cannot hold the cache (it is created if it can be), or None."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return f"cannot create it ({error.strerror or type(error).__name__})"
    if not os.access(folder, os.W_OK | os.X_OK):
        return "not writable"
    return None


def warn(problem: str) -> None:
    """One line on stderr about the cache, once per process and problem."""
    with _LOCK:
        if problem in _WARNED:
            return
        _WARNED.add(problem)
    print(
        f"hysteretic_torchrl: {problem}; going on without storing "
        "(`hysteretic-torchrl info` shows the cache)",
        file=sys.stderr,
    )


def writable(sub: str = "") -> Path | None:
    """The cache folder (or its ``sub`` folder), created; None, with one warning line, where it
    cannot be used."""
    folder = cache_dir() / sub if sub else cache_dir()
    why = unusable(folder)
    if why is None:
        return folder
    warn(f"the cache folder {folder} cannot be used: {why}")
    return None


def scratch() -> Path:
    """A folder of this process's own, removed at exit: where C routines are built when the
    cache folder cannot be used."""
    with _LOCK:
        if not _SCRATCH:
            _SCRATCH.append(Path(tempfile.mkdtemp(prefix="hysteretic_torchrl_")))
            atexit.register(shutil.rmtree, _SCRATCH[0], True)
        return _SCRATCH[0]


def size_bytes() -> int:
    """The bytes of the files in the cache folder (0 where there is none)."""
    total = 0
    for path in cache_dir().rglob("*"):
        try:
            if path.is_file():
                total += path.stat().st_size
        except OSError:
            continue
    return total
