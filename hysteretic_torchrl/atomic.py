"""Files written whole or not at all: a temp file beside the target, renamed over it.

Plain Python, no torch: results, checkpoints and the kernel store all write through
:func:`atomic_write`, so a reader (or a kill) never sees a partial file under its final name.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path

# The process's umask, read once (reading it means setting it): mkstemp creates files 0600,
# written files get the mode any other file of the user would get (0644 under umask 022).
UMASK = os.umask(0o022)
os.umask(UMASK)


def atomic_write(path: Path, write: Callable[[Path], object]) -> Path:
    """``write(tmp)`` to a temp file beside ``path``, then rename it to ``path``: a reader (or
    a kill) never sees a partial file under the final name. The file gets the umask's mode;
    two processes writing one path leave one whole file, the last one renamed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
