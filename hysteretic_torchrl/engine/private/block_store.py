"""Compiled blocks kept on disk, so that a later run loads their calls without Inductor.

Inductor keeps a compiled graph on disk too, but loading it back costs seconds a graph (its
cache key over the graph, the compile pipeline's passes, the wrapper module; measured in
benchmarks/README.md). A block that runs natively
(:class:`~hysteretic_torchrl.engine.private.native.CompiledBlock`) only ever runs its C++
kernels, called as its first replay recorded them. This module keeps those calls
(:class:`~hysteretic_torchrl.engine.private.native.Calls`) with copies of the kernels' libraries
and of the replay loop's in the engine's store (:mod:`~hysteretic_torchrl.engine.store`),
named by a hash of all a kernel is made from (:func:`key`): the traced graph's code and
constants, its arguments' layouts, the compile options over Inductor's whole config and
``TORCHINDUCTOR_*`` settings, torch's version, the threads, the CPU's model and flags (the
kernels are built for this CPU) and the C++ compiler with its version. A later run that
traces the same graph replays the stored calls: the same kernels on the same arguments, so
the same bits (and its first call is still checked against the eager steps). Files are
written through a temp file and a rename; a missing, unreadable, damaged or foreign one is
compiled again. Delete the folder to drop them.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import io
import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch._inductor import config as inductor_config

from hysteretic_torchrl import clib
from hysteretic_torchrl.engine import store
from hysteretic_torchrl.engine.private.native import Calls, _layout

FORMAT = 3  # of the stored files; another one is compiled again
# Settings that say where things go, not what Inductor builds.
_WHERE = ("TORCHINDUCTOR_CACHE_DIR", "TORCHINDUCTOR_FX_GRAPH_CACHE", "TORCHINDUCTOR_AUTOGRAD_CACHE")


@functools.cache
def machine() -> str:
    """What a kernel built with ``-march=native`` depends on besides its source: the CPU
    (model and flags, from /proc/cpuinfo where there is one) and Inductor's C++ compiler with
    its version."""
    cpu = platform.processor() or platform.machine()
    try:
        info = Path("/proc/cpuinfo").read_text()
        first = info.split("\n\n", 1)[0]
        fields = dict(
            (k.strip(), v.strip())
            for k, _, v in (line.partition(":") for line in first.splitlines())
        )
        cpu = " | ".join(fields.get(k, "") for k in ("vendor_id", "model name", "flags"))
    except OSError:
        pass
    from hysteretic_torchrl.engine.private.build import inductor_cxx  # it imports this module

    compiler = inductor_cxx()
    return f"{platform.machine()} {cpu} {compiler} {clib.compiler_version(compiler)}"


def settings() -> str:
    """Inductor's whole config (its plain values) and the ``TORCHINDUCTOR_*`` environment, as
    one string: any of them may change the kernels built."""
    config = {
        k: v
        for k, v in inductor_config.get_config_copy().items()
        if isinstance(v, (bool, int, float, str, type(None), list, tuple, dict))
    }
    env = {
        k: v for k, v in os.environ.items() if k.startswith("TORCHINDUCTOR_") and k not in _WHERE
    }
    return json.dumps([config, env], sort_keys=True, default=repr)


def key(graph: torch.fx.GraphModule, leaves: Sequence[Any], options: dict[str, Any]) -> str:
    """The name of a block compiled from ``graph`` for arguments like ``leaves`` with
    Inductor ``options``: a hash of everything its kernels depend on (the graph's code and
    constants, the arguments' layouts, the options over Inductor's config and environment,
    torch's version, the threads its OpenMP loops are written for, the CPU and the
    compiler)."""
    digest = hashlib.sha256()
    for part in (
        str(FORMAT),
        torch.__version__,
        torch.backends.cpu.get_cpu_capability(),
        str(torch.get_num_threads()),
        machine(),
        settings(),
        repr(sorted(options.items())),
        graph.code,
    ):
        digest.update(part.encode())
        digest.update(b"\0")
    for node in graph.graph.nodes:
        if node.op == "get_attr":
            value = functools.reduce(getattr, node.target.split("."), graph)
            digest.update(f"{node.target} {_layout([value])!r}".encode())
            if isinstance(value, torch.Tensor):
                digest.update(value.detach().cpu().reshape(-1).view(torch.uint8).numpy())
    digest.update(repr(_layout(leaves)).encode())
    return digest.hexdigest()[:40]


def load(name: str) -> Calls | None:
    """The stored calls of block ``name``; None where there are none to use."""
    folder = store.directory()
    try:
        record = torch.load(folder / f"{name}.pt", weights_only=True)
    except Exception:  # none, or unreadable: compiled again
        return None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        return None
    try:
        libraries = [str(folder / library) for library in record["libraries"]]
        loop = str(folder / record["loop"])
        for path in [*libraries, loop]:
            ctypes.CDLL(path)
        return Calls(
            libraries,
            record["kinds"],
            [tuple(slot) for slot in record["slots"]],
            record["buffers"],
            record["constants"],
            loop,
            record["layout"],
        )
    except (OSError, KeyError, TypeError, ValueError):  # damaged: compiled again
        return None


def save(name: str, calls: Calls) -> None:
    """Keep block ``name``'s ``calls``, with copies of their libraries (nothing, with one
    warning line, where the folder cannot be written: the block is compiled again next
    time). The record is written last, so a reader finds a record only with its libraries."""
    try:
        libraries = [_copy(path) for path in calls.libraries]
        loop = _copy(calls.loop)
    except OSError:  # a library of Inductor's gone from its cache: not kept
        return
    if None in libraries or loop is None:
        return
    record = {
        "format": FORMAT,
        "libraries": libraries,
        "loop": loop,
        "kinds": calls.kinds,
        "slots": calls.slots,
        "buffers": calls.buffers,
        "constants": calls.constants,
        "layout": calls.layout,
    }
    buffer = io.BytesIO()
    torch.save(record, buffer)
    store.write_bytes(f"{name}.pt", buffer.getvalue())


def _copy(path: str) -> str | None:
    """A copy of library ``path`` in the store, named by its contents' hash (made once);
    None where it cannot be kept."""
    data = Path(path).read_bytes()
    name = f"{hashlib.sha256(data).hexdigest()[:32]}.so"
    if (store.directory() / name).exists() or store.write_bytes(name, data):
        return name
    return None
