"""Every use of torch's private modules in the library, behind one function: :func:`compiler`.

The native path turns a block of steps into one Inductor kernel without ``torch.compile``'s
per-call guards and replays its C calls without Python
(:mod:`~hysteretic_torchrl.engine.private.build`,
:mod:`~hysteretic_torchrl.engine.private.native`,
:mod:`~hysteretic_torchrl.engine.private.block_store`). It reads torch's internals
(``make_fx``, fake tensors, Inductor's compile entry, config and generated wrapper), which
change between releases, so it runs only on the releases it was tested on (:data:`TESTED`),
and :func:`compiler` answers "not available", with the reason, anywhere else. Nothing outside
this folder imports a private torch module, and nothing here is imported until a compiled run
asks: importing the package, ``--help`` and eager runs never load them.
"""

from __future__ import annotations

import functools
import os
from types import ModuleType

# The torch releases (major.minor) the native path is tested on; pyproject.toml declares
# the same range.
TESTED = ((2, 13), (2, 14))
# Set to 1 to try the native path on a torch outside TESTED (at your own risk: each block is
# still checked against the eager graph at its first call).
FORCE_ENV = "HYSTERETIC_TORCHRL_NATIVE"


class Unavailable(RuntimeError):
    """The native path cannot run here; the message says why, in a few words."""


def torch_release() -> tuple[int, int] | None:
    """``(major, minor)`` of the torch installed (None where its version does not parse)."""
    import torch

    try:
        major, minor = torch.__version__.split("+")[0].split(".")[:2]
        return int(major), int(minor)
    except ValueError:
        return None


def tested_range() -> str:
    """The tested releases as a range, ``2.13-2.14``."""
    first, last = TESTED[0], TESTED[-1]
    return f"{first[0]}.{first[1]}-{last[0]}.{last[1]}"


@functools.cache
def compiler() -> ModuleType:
    """The native path's compiler, :mod:`~hysteretic_torchrl.engine.private.build`.

    Raises:
        Unavailable: torch is outside :data:`TESTED` (unless ``$HYSTERETIC_TORCHRL_NATIVE``
            is 1), or a private piece it needs does not import.
    """
    import torch

    release = torch_release()
    if release not in TESTED and os.environ.get(FORCE_ENV) != "1":
        raise Unavailable(
            f"torch {torch.__version__} is outside the range the native path is tested on "
            f"({tested_range()})"
        )
    try:
        from hysteretic_torchrl.engine.private import build
    except Exception as error:  # an internal moved or renamed: any exception type
        raise Unavailable(
            f"a private torch piece is missing ({type(error).__name__}: {error})"
        ) from error
    return build


def why_not() -> str | None:
    """Why the native path cannot run here, or None where it can (as far as importing it
    tells: a block that fails its first call is found out then)."""
    try:
        compiler()
    except Unavailable as error:
        return str(error)
    return None
