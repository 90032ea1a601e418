"""Threads: the CPUs a process may use, torch's intra-op threads, and work handed to another
thread as if it ran in this one."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import torch


@contextmanager
def torch_threads(n: int = 1) -> Iterator[None]:
    """Run the block with ``n`` intra-op threads, restored after. The per-step tensors of the
    tabular runs are tiny: a second thread only spins, and on a busy 2-core machine it ran up to
    10x slower (measured)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def usable_cpus() -> int:
    """The CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def in_callers_mode(function: Callable[..., Any]) -> Callable[..., Any]:
    """``function`` to run in another thread as if in this one: with this thread's inference
    mode and torch threads, which are per thread (a tensor made in inference mode can only be
    written in it)."""
    inference, threads = torch.is_inference_mode_enabled(), torch.get_num_threads()

    def run(*args: Any) -> Any:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        with torch.inference_mode(inference):
            return function(*args)

    return run
