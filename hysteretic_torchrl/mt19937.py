"""``torch.rand`` from a CPU generator, the same numbers made by a small C loop.

The long runs draw their uniforms a block of steps at a time, over a thousand a step, and
torch's CPU ``uniform_`` makes them one by one through its generic element loop (~7-9 ns each
on this project's machine, a fifth of a Fig. 4 step; benchmarks/README.md). Its numbers are
simple: each is the next 32-bit output of the generator's MT19937 engine, masked to 24 bits
and scaled by 2^-24. :func:`rand` reads the generator's state (``get_state``), runs the same
engine in C (:mod:`~hysteretic_torchrl.clib`: built once with the system's C compiler, kept
in a cache folder, its loops in AVX2 where the CPU has it, called through :mod:`ctypes`,
which releases the GIL) and writes the state
back (``set_state``): the tensor and the generator's state after the draw are torch's bit
for bit (tested against
``torch.rand`` across seeds, sizes and positions in the engine's state). Where it cannot be
used (another device or dtype, a small draw that the state round trip would not pay for, no C
compiler), it calls ``torch.rand``.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Sequence
from typing import Any

import torch

from hysteretic_torchrl import clib

# Below this many numbers torch.rand is as fast (the state round trip costs a few us).
MIN_NUMBERS = 2048
# torch's CPUGeneratorImplState as get_state lays it out (x86-64 and aarch64 alike):
# uint64 seed, int32 left, int32 seeded, uint64 next, uint64 state[624], the normal cache.
STATE_BYTES = 5056
_SOURCE = ("clones.h", "mt19937.c")  # in hysteretic_torchrl/csrc


def _library() -> Any | None:
    """The C loop (:func:`~hysteretic_torchrl.clib.load`: built at the first call); None
    where it cannot be built or loaded."""
    return clib.load(
        "mt19937",
        clib.source(*_SOURCE),
        {"uniforms": ([ctypes.c_void_p] * 2 + [ctypes.c_int64], None)},
    )


def _plain(out: torch.Tensor) -> bool:
    """Whether the C loop can write ``out``: contiguous float32 on the CPU."""
    return out.dtype == torch.float32 and out.is_contiguous() and out.device.type == "cpu"


def rand(
    shape: Sequence[int],
    generator: torch.Generator | None,
    device: torch.device | str | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``torch.rand(shape, generator=generator, device=device)``, bit for bit, and the
    generator's state after it too; made in C for a large float32 draw from a CPU generator.
    ``out``: a tensor of ``shape`` to draw into (as ``torch.rand``'s ``out``); drawing into
    the same memory block after block spares a large draw its fresh pages.

    Examples:
        >>> import torch
        >>> a = rand((3, 1000), torch.Generator().manual_seed(0))
        >>> torch.equal(a, torch.rand((3, 1000), generator=torch.Generator().manual_seed(0)))
        True
    """
    shape = tuple(shape)
    n = math.prod(shape)
    if out is not None and tuple(out.shape) != shape:
        raise ValueError(f"out has shape {tuple(out.shape)}, the draw {shape}")

    def torch_rand() -> torch.Tensor:
        if out is None:
            return torch.rand(shape, generator=generator, device=device)
        return torch.rand(shape, generator=generator, out=out)

    if (
        generator is None
        or n < MIN_NUMBERS
        or generator.device.type != "cpu"
        or (device is not None and torch.device(device).type != "cpu")
        or torch.get_default_dtype() != torch.float32
        or (out is not None and not _plain(out))
        or _library() is None
    ):
        return torch_rand()
    state = generator.get_state()
    if state.numel() != STATE_BYTES:  # another torch's layout: leave it to torch
        return torch_rand()
    out = torch.empty(shape, dtype=torch.float32) if out is None else out
    _library().uniforms(state.data_ptr(), out.data_ptr(), n)
    generator.set_state(state)
    return out
