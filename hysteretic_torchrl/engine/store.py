"""What the engine keeps on disk between runs, in ``blocks/`` under the cache folder
(:mod:`~hysteretic_torchrl.cache`): the compiled blocks
(:mod:`~hysteretic_torchrl.engine.private.block_store`) and the splits chosen for two teams
(:mod:`~hysteretic_torchrl.engine.balance`). Files are written through a temp file and a
rename (:func:`~hysteretic_torchrl.atomic.atomic_write`), so two processes writing at once
leave whole files; a cache folder that cannot be used gives one warning line and nothing is
stored.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

from hysteretic_torchrl import cache
from hysteretic_torchrl.atomic import atomic_write


def directory() -> Path:
    """Where the blocks are kept."""
    return cache.cache_dir() / "blocks"


def writable() -> Path | None:
    """:func:`directory`, created; None (with one warning line) where it cannot be used."""
    return cache.writable("blocks")


def write_bytes(name: str, data: bytes) -> bool:
    """Keep ``data`` as file ``name`` of the folder; whether it was kept (a full disk, say,
    gives one warning line and False)."""
    folder = writable()
    if folder is None:
        return False
    try:
        atomic_write(folder / name, lambda tmp: tmp.write_bytes(data))
    except OSError as error:
        cache.warn(f"cannot write to the cache folder {folder} ({error.strerror or error})")
        return False
    return True


def load_split(names: Sequence[str]) -> tuple[int, int] | None | bool:
    """The split stored for teams whose blocks are ``names``: ``(team, envs)``, None for "no
    split", False where none is stored (or it cannot be read)."""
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
    data = json.dumps(None if split is None else list(split)).encode()
    write_bytes(f"split_{_names_key(names)}.json", data)


def _names_key(names: Sequence[str]) -> str:
    return hashlib.sha256("\0".join(names).encode()).hexdigest()[:40]
