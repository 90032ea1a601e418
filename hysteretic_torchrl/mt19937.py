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
_SOURCE = (
    clib.CLONES
    + r"""
#include <string.h>
#define N 624
#define M 397
static inline uint32_t twist(uint32_t u, uint32_t v) {
    return (((u & 0x80000000u) | (v & 0x7fffffffu)) >> 1) ^ ((v & 1u) ? 0x9908b0dfu : 0u);
}
/* at::mt19937's next_state */
CLIB_CLONES static void next_state(uint32_t* s) {
    int k = 0;
    for (; k < N - M; ++k) s[k] = s[k + M] ^ twist(s[k], s[k + 1]);
    for (; k < N - 1; ++k) s[k] = s[k + M - N] ^ twist(s[k], s[k + 1]);
    s[N - 1] = s[M - 1] ^ twist(s[N - 1], s[0]);
}
/* n uniforms in [0, 1) as torch's CPU uniform_ makes them for float32, from the generator
   state bytes of get_state (updated in place: left, next and the engine's words). */
CLIB_CLONES void uniforms(unsigned char* bytes, float* out, int64_t n) {
    int32_t left;
    uint64_t next64, words[N];
    uint32_t s[N];
    memcpy(&left, bytes + 8, 4);
    memcpy(&next64, bytes + 16, 8);
    memcpy(words, bytes + 24, sizeof(words));
    for (int k = 0; k < N; ++k) s[k] = (uint32_t)words[k];
    uint32_t next = (uint32_t)next64;
    int64_t i = 0;
    while (i < n) {
        /* torch decrements left before each number and refills the state when it hits 0 */
        if (left == 1) { next_state(s); left = N + 1; next = 0; }
        int64_t k = left - 1;
        if (k > n - i) k = n - i;
        for (int64_t j = 0; j < k; ++j) {
            uint32_t y = s[next + j];
            y ^= (y >> 11);
            y ^= (y << 7) & 0x9d2c5680u;
            y ^= (y << 15) & 0xefc60000u;
            y ^= (y >> 18);
            out[i + j] = (float)(y & 0xffffffu) * (1.0f / 16777216.0f);
        }
        i += k; next += (uint32_t)k; left -= (int32_t)k;
    }
    for (int k = 0; k < N; ++k) words[k] = s[k];
    next64 = next;
    memcpy(bytes + 8, &left, 4);
    memcpy(bytes + 16, &next64, 8);
    memcpy(bytes + 24, words, sizeof(words));
}
"""
)


def _library() -> Any | None:
    """The C loop (:func:`~hysteretic_torchrl.clib.load`: built at the first call); None
    where it cannot be built or loaded."""
    return clib.load(
        "mt19937", _SOURCE, {"uniforms": ([ctypes.c_void_p] * 2 + [ctypes.c_int64], None)}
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
