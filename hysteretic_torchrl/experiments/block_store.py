"""Compiled blocks kept on disk, so that a later run loads their calls without Inductor.

Inductor keeps a compiled graph on disk too, but loading it back costs seconds a graph (its
cache key over the graph, the compile pipeline's passes, the wrapper module; measured in
benchmarks/README.md). A block that runs natively
(:class:`~hysteretic_torchrl.experiments.native.CompiledBlock`) only ever runs its C++
kernels, called as its first replay recorded them. This module keeps those calls
(:class:`~hysteretic_torchrl.experiments.native.Calls`) with copies of the kernels' libraries
and of the replay loop's, in ``blocks/`` under the library's cache folder
(:func:`~hysteretic_torchrl.clib.cache_dir`), named by a hash of all a kernel is made from:
the traced graph's code and constants, its arguments' layouts, the compile options, torch's
version and the CPU's vector ISA. A later run that traces the same graph replays the stored
calls: the same kernels on the same arguments, so the same bits. Files are written through a
temp file and a rename; a missing, unreadable or foreign one is compiled again. Delete the
folder to drop them.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from hysteretic_torchrl.clib import cache_dir
from hysteretic_torchrl.experiments.native import Calls, _layout

FORMAT = 2  # of the stored files; another one is compiled again


def directory() -> Path:
    """Where the blocks are kept."""
    return cache_dir() / "blocks"


def key(graph: torch.fx.GraphModule, leaves: Sequence[Any], options: dict[str, Any]) -> str:
    """The name of a block compiled from ``graph`` for arguments like ``leaves`` with
    Inductor ``options``: a hash of everything its kernels depend on."""
    digest = hashlib.sha256()
    for part in (
        str(FORMAT),
        torch.__version__,
        torch.backends.cpu.get_cpu_capability(),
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
    folder = directory()
    try:
        record = torch.load(folder / f"{name}.pt", weights_only=True)
    except Exception:  # none, or unreadable: compiled again
        return None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        return None
    libraries = [str(folder / library) for library in record["libraries"]]
    loop = str(folder / record["loop"])
    try:
        for path in [*libraries, loop]:
            ctypes.CDLL(path)
    except OSError:
        return None
    return Calls(
        libraries,
        record["kinds"],
        [tuple(slot) for slot in record["slots"]],
        record["buffers"],
        record["constants"],
        loop,
        record["layout"],
    )


def save(name: str, calls: Calls) -> None:
    """Keep block ``name``'s ``calls``, with copies of their libraries (nothing where the
    folder cannot be written: the block is compiled again next time)."""
    folder = directory()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        record = {
            "format": FORMAT,
            "libraries": [_copy(path, folder) for path in calls.libraries],
            "loop": _copy(calls.loop, folder),
            "kinds": calls.kinds,
            "slots": calls.slots,
            "buffers": calls.buffers,
            "constants": calls.constants,
            "layout": calls.layout,
        }
        _write(folder / f"{name}.pt", lambda file: torch.save(record, file))
    except OSError:
        return


def load_split(names: Sequence[str]) -> tuple[int, int] | None | bool:
    """The split stored for teams whose blocks are ``names``
    (:mod:`~hysteretic_torchrl.experiments.balance`): ``(team, envs)``, None for "no split",
    False where none is stored (or it cannot be read)."""
    try:
        value = json.loads((directory() / f"split_{_names_key(names)}.json").read_text())
    except (OSError, ValueError):
        return False
    if value is None or (
        isinstance(value, list) and len(value) == 2 and all(isinstance(x, int) for x in value)
    ):
        return None if value is None else (value[0], value[1])
    return False


def save_split(names: Sequence[str], split: tuple[int, int] | None) -> None:
    """Keep the split chosen for teams whose blocks are ``names`` (nothing where the folder
    cannot be written: it is timed again next time)."""
    folder = directory()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        data = json.dumps(None if split is None else list(split)).encode()
        _write(folder / f"split_{_names_key(names)}.json", lambda file: file.write(data))
    except OSError:
        return


def _names_key(names: Sequence[str]) -> str:
    return hashlib.sha256("\0".join(names).encode()).hexdigest()[:40]


def _copy(path: str, folder: Path) -> str:
    """A copy of library ``path`` in ``folder``, named by its contents' hash (made once)."""
    data = Path(path).read_bytes()
    name = f"{hashlib.sha256(data).hexdigest()[:32]}.so"
    if not (folder / name).exists():
        _write(folder / name, lambda file: file.write(data))
    return name


def _write(path: Path, write: Callable[[Any], Any]) -> None:
    """``write(file)`` to a temp file renamed to ``path``: never a half-written file."""
    with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as tmp:
        try:
            write(tmp)
        except BaseException:
            os.unlink(tmp.name)
            raise
    os.replace(tmp.name, path)
