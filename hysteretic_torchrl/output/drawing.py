"""Figures drawn by a helper process, on the core that the libraries' loading leaves idle.

A command spends its first seconds loading torch, tensordict and torchrl, on one core; loading
matplotlib too would take ~0.6 s more there, and drawing at the end ~0.3 s. Inside
:func:`helper` (the CLI's commands), a helper process started before the libraries load
imports matplotlib meanwhile, on the other core, and draws each figure that :func:`draw`
sends it while the command writes its other files; on leaving, the command waits for its
figures. The helper imports the figure's module by name, so a figure drawn there should be a
function of a light module (:mod:`~hysteretic_torchrl.output.figures` imports neither
torch nor torchrl), its arguments plain data. A figure that the helper could not draw (an
error, a helper that died or never started) is drawn again in the command's process, so its
error is raised there, as without a helper; outside :func:`helper`, :func:`draw` draws at
once.
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import io
import os
import pickle
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from typing import Any

_ACTIVE: list[Helper] = []  # the helper of the innermost helper() block, if any
_HEAVY = frozenset({"torch", "torchrl", "tensordict"})  # what the helper is there not to load


class _ModulesPickler(pickle.Pickler):
    """A pickler that notes the modules whose types or functions it pickles by name (those
    an unpickler imports)."""

    def __init__(self, file: io.BytesIO) -> None:
        super().__init__(file)
        self.modules: set[str] = set()

    def reducer_override(self, obj: Any) -> Any:
        named = isinstance(obj, type) or callable(obj)
        self.modules.add(str(getattr(obj if named else type(obj), "__module__", "")))
        return NotImplemented  # pickled as usual


class Helper:
    """A process that imports matplotlib, then calls the functions it is sent, in order.

    Jobs go to its stdin as pickles ``(module, name, args, kwargs)``; when its stdin closes it
    answers once, on its stdout, with the pickled ``{job index: error line}`` of the jobs that
    failed (one answer at the end, so that neither pipe fills while the jobs run)."""

    def __init__(self) -> None:
        self._process = subprocess.Popen(
            [sys.executable, "-m", __name__], stdin=subprocess.PIPE, stdout=subprocess.PIPE
        )
        self._jobs: list[tuple[Callable[..., Any], tuple, dict]] = []

    def submit(self, function: Callable[..., Any], args: tuple, kwargs: dict) -> bool:
        """Send ``function(*args, **kwargs)``; False where it cannot go (a function not
        importable by name, arguments that do not pickle or hold torch's types, a helper
        gone)."""
        name = function.__qualname__
        if function.__module__ == "__main__" or "<" in name:
            return False
        job = io.BytesIO()
        pickler = _ModulesPickler(job)
        try:
            pickler.dump((function.__module__, name, args, kwargs))
        except Exception:  # pickle raises several types for what it cannot dump
            return False
        if any(module.partition(".")[0] in _HEAVY for module in pickler.modules):
            return False  # the helper would load torch to read them: slower than drawing here
        try:
            self._process.stdin.write(job.getvalue())
            self._process.stdin.flush()
        except OSError:  # the helper died: its pipe is broken
            return False
        self._jobs.append((function, args, kwargs))
        return True

    def finish(self) -> None:
        """Wait for the jobs; draw here each one the helper did not (raising its error)."""
        failed = self._close()
        for index, (function, args, kwargs) in enumerate(self._jobs):
            if failed is None or index in failed:
                function(*args, **kwargs)

    def _close(self) -> dict[int, str] | None:
        """Close the helper's stdin, wait for it; the failed jobs, None if it gave no answer."""
        with contextlib.suppress(OSError):
            self._process.stdin.close()
        answer = self._process.stdout.read()
        self._process.stdout.close()
        self._process.wait()
        try:
            return pickle.loads(answer)
        except Exception:  # no answer, or a cut one: the helper died
            return None

    def stop(self) -> None:
        """End the helper without waiting for its jobs: it finishes the ones it holds (each
        figure is written whole or not at all) and exits."""
        with contextlib.suppress(OSError):
            self._process.stdin.close()
        self._process.stdout.close()


@contextlib.contextmanager
def helper() -> Iterator[None]:
    """Inside, :func:`draw` sends figures to a helper process started here; leaving, they are
    waited for (and drawn here where the helper failed). On an error inside, the helper is
    told to stop and not waited for."""
    try:
        started = Helper()
    except OSError:  # no process could start: draw() draws in this process
        yield
        return
    _ACTIVE.append(started)
    try:
        yield
    except BaseException:
        _ACTIVE.remove(started)
        started.stop()
        raise
    _ACTIVE.remove(started)
    started.finish()


def draw(function: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
    """``function(*args, **kwargs)``, a figure: by the helper of the enclosing :func:`helper`
    where one runs and can take it, else here and now.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from hysteretic_torchrl.output.files import write_text
        >>> path = Path(tempfile.mkdtemp()) / "note.txt"
        >>> with helper():
        ...     draw(write_text, path, "written by the helper")
        >>> path.read_text()
        'written by the helper'
    """
    if not (_ACTIVE and _ACTIVE[-1].submit(function, args, kwargs)):
        function(*args, **kwargs)


def _serve() -> int:
    """The helper's side: matplotlib loaded, then each job run until stdin closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the command's; its exit ends us
    answers = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # what the figures print goes to stderr, not into the answer
    gc.disable()  # loading makes long-lived objects (cli._collector_paused's reason)
    from hysteretic_torchrl.output.figures import pyplot

    pyplot()
    gc.freeze()
    gc.enable()
    jobs, failed = sys.stdin.buffer, {}
    for index in range(sys.maxsize):
        try:
            module, name, args, kwargs = pickle.load(jobs)
        except EOFError:
            break
        try:
            function = importlib.import_module(module)
            for part in name.split("."):
                function = getattr(function, part)
            function(*args, **kwargs)
        except Exception as error:  # any figure's error: the command draws it again
            failed[index] = f"{type(error).__name__}: {error}"
    with contextlib.suppress(OSError):  # a command that stopped early reads no answer
        answers.write(pickle.dumps(failed))
        answers.close()
    return 0


if __name__ == "__main__":
    sys.exit(_serve())
