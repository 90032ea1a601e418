"""Which path a compiled block takes, and the one line that says so when it is not the fastest.

Three paths, tried in order, each block checked at its first call against the eager steps:

- ``native``: the block as one Inductor kernel, called without guards and replayed from C
  (:mod:`~hysteretic_torchrl.engine.private`); on the torch releases it was tested on.
- ``torch.compile``: torch's public compiler over the same block (``fullgraph=True``, static
  shapes): correct on any torch that compiles it, slower per call (its guards and wrapper run
  at every call, in Python, holding the GIL).
- ``eager``: the steps one by one, the reference every other path is checked against.

Where a path cannot run (outside the tested range, a private piece missing, no C++ compiler,
a block whose first call fails or disagrees with eager), the run goes on with the next path
and :func:`notice` prints one line on stderr, once per process, naming the path taken and
its cost; ``hysteretic-torchrl info`` says which path this machine takes and why.
``$HYSTERETIC_TORCHRL_COMPILER`` (``native``, ``torch.compile`` or ``eager``) picks the first
path to try.
"""

from __future__ import annotations

import itertools
import os
import shutil
import sys
import threading
import types
from collections.abc import Callable, Sequence
from typing import Any

import torch

PATHS = ("native", "torch.compile", "eager")
CHOICE_ENV = "HYSTERETIC_TORCHRL_COMPILER"
# What each fallback costs against the native path (benchmarks/README.md, "Torch releases and
# compiled paths": whole runs of Table II and fig4, and steps of fig4's and fig6's teams).
COSTS = {
    "torch.compile": "runs take 1.6x (Table II) to 4.7x (Fig. 4) the native path's time",
    "eager": "a whole Table II takes 2x the native path's time, a step of Figs. 4 and 6 10-12x",
}
# A kernel and the eager steps may differ in the last bit of an exp (Inductor's Sleef or
# libm against eager's MKL), and so, rarely, in an action drawn within an ulp of a boundary:
# the check allows that much, not a wrong kernel (whose writes differ nearly everywhere).
MISMATCH_SHARE = 1e-3
RTOL, ATOL = 1e-4, 1e-5

_LOCK = threading.Lock()
_FAILED: dict[str, str] = {}  # path -> why it does not run in this process
_SAID: set[str] = set()
_BLOCKS = itertools.count()  # GuardedBlock's code objects


def first_path() -> str:
    """The path to try first (``$HYSTERETIC_TORCHRL_COMPILER``, else ``native``)."""
    choice = os.environ.get(CHOICE_ENV, "native")
    if choice not in PATHS:
        notice(f"${CHOICE_ENV}={choice!r} is none of {', '.join(PATHS)}: ignored")
        return "native"
    return choice


def cxx() -> str | None:
    """Why Inductor's C++ compiler (``$CXX``, else ``g++``) cannot be found, or None: both
    compiled paths build their CPU kernels with it."""
    compiler = os.environ.get("CXX") or "g++"
    if shutil.which(compiler) is None:
        return f"no C++ compiler: {compiler} not found (set $CXX)"
    return None


def path(why: bool = False, cpu: bool = True) -> str | tuple[str, dict[str, str]]:
    """The path a compiled block takes in this process now (``why``: with why each path
    before it does not run; ``cpu``: for a block on the CPU, whose kernels need a C++
    compiler)."""
    reasons: dict[str, str] = {}
    start = PATHS.index(first_path())
    missing = cxx() if cpu else None
    for name in PATHS[start:]:
        reason = _FAILED.get(name) or (missing if name != "eager" else None)
        if reason is None and name == "native":
            from hysteretic_torchrl.engine import private

            reason = private.why_not()
        if reason is None and name == "torch.compile" and not hasattr(torch, "compile"):
            reason = f"torch {torch.__version__} has no torch.compile"
        if reason is None:
            return (name, reasons) if why else name
        reasons[name] = reason
    return ("eager", reasons) if why else "eager"


def failed(name: str, reason: str, cpu: bool = True) -> str:
    """Note that ``name`` does not run in this process (``reason``); return the path to try
    next."""
    with _LOCK:
        _FAILED.setdefault(name, reason)
    return path(cpu=cpu)


def settled(name: str, cpu: bool = True) -> None:
    """A block took path ``name``: where that is not the first path tried, say why in one line
    (once per process and reasons), with what it costs."""
    _, reasons = path(why=True, cpu=cpu)
    if reasons:
        by_reason: dict[str, list[str]] = {}
        for p, r in reasons.items():
            by_reason.setdefault(r, []).append(p)
        why = "; ".join(
            f"{' and '.join(ps)} path{'s' if len(ps) > 1 else ''} unavailable ({r})"
            for r, ps in by_reason.items()
        )
        notice(f"{why}; compiled steps run {name}: {COSTS[name]}")


def reset() -> None:
    """Forget the paths that failed and the notices said (each path is tried again)."""
    with _LOCK:
        _FAILED.clear()
        _SAID.clear()


def notice(line: str) -> None:
    """``line`` on stderr once per process, pointing to ``hysteretic-torchrl info``."""
    with _LOCK:
        if line in _SAID:
            return
        _SAID.add(line)
    print(f"hysteretic_torchrl: {line} (see `hysteretic-torchrl info`)", file=sys.stderr)


def short(error: BaseException) -> str:
    """An exception in a few words, on one line."""
    text = " ".join(str(error).split())
    return f"{type(error).__name__}: {text[:160]}" if text else type(error).__name__


class GuardedBlock:
    """A block through ``torch.compile`` (the public path): ``calls`` calls of the compiled
    function on the same arguments, each through its guards."""

    native = False

    def __init__(self, function: Callable[..., Any], options: dict[str, Any]) -> None:
        # torch.compile keeps one cache per code object, with a limit on recompiles: every
        # loop's block is the same function over other modules, so each gets a code object of
        # its own (else the ninth loop in a process would fail its guards once too often).
        code = function.__code__
        code = code.replace(co_name=f"{code.co_name}_{next(_BLOCKS)}")
        own = types.FunctionType(
            code, function.__globals__, code.co_name, function.__defaults__, function.__closure__
        )
        try:
            self.function = torch.compile(own, fullgraph=True, dynamic=False, options=options)
        except RuntimeError:  # an option another torch renamed: they only tune the speed
            self.function = torch.compile(own, fullgraph=True, dynamic=False)

    def __call__(self, args: Sequence[Any], calls: int) -> None:
        for _ in range(calls):
            self.function(*args)


def copies(leaves: Sequence[Any]) -> list:
    """Copies of ``leaves`` that share memory as they do: each storage cloned once, each
    tensor a view of its storage's clone at its own offset, sizes and strides (a kernel
    compiled for inputs that overlap reads and writes them as such)."""
    clones: dict[int, torch.UntypedStorage] = {}
    out: list = []
    for x in leaves:
        if not isinstance(x, torch.Tensor):
            out.append(x)
            continue
        storage = x.untyped_storage()
        if storage.data_ptr() not in clones:
            clones[storage.data_ptr()] = storage.clone()
        view = torch.empty(0, dtype=x.dtype, device=x.device)
        view.set_(clones[storage.data_ptr()], x.storage_offset(), x.shape, x.stride())
        out.append(view)
    return out


def agrees(
    kernel: Callable[[Sequence[Any], int], None],
    reference: Callable[..., Any],
    leaves: Sequence[Any],
) -> str | None:
    """Run ``kernel`` once and ``reference(*leaves)`` (the eager steps) once, each on copies of
    ``leaves``, and compare what they wrote; None where they agree (within
    :data:`MISMATCH_SHARE`), else what differs. An exception of the kernel's propagates."""

    ours, theirs = copies(leaves), copies(leaves)
    kernel(ours, 1)
    reference(*theirs)
    for i, (a, b) in enumerate(zip(ours, theirs, strict=True)):
        if not isinstance(a, torch.Tensor) or a.numel() == 0:
            continue
        if a.dtype.is_floating_point:
            close = torch.isclose(a, b, rtol=RTOL, atol=ATOL, equal_nan=True)
        else:
            close = a == b
        share = 1.0 - close.float().mean().item()
        if share > MISMATCH_SHARE:
            return f"its first call disagrees with the eager steps (argument {i}, {share:.1%})"
    return None
