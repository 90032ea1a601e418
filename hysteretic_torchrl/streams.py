"""Random streams per point of a batch: what lets points of a sweep share one batch and still
draw exactly what each would draw alone.

An env, explorer or learner draws its uniforms from one generator. When a batch holds several
points (a leading batch dim, one entry per point, see
:func:`~hysteretic_torchrl.engine.teams.make_team`), :class:`Streams` stands in for that
generator: every draw is split along the batch dim into one equal chunk per point, each drawn
from the point's own generator. On CPU a point's chunk is then bit for bit the draw it would
make alone, with its own seed, so a point's numbers do not depend on its batch.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from hysteretic_torchrl import mt19937


class Streams:
    """One seeded generator per point; draws split along the batch dim, point by point.

    It answers ``get_state`` / ``set_state`` like a ``torch.Generator`` (the states stacked),
    so checkpoints save and restore it unchanged.

    Args:
        seeds: one seed per point, in the order of the batch's leading dim.
        device: where the generators draw.

    Examples:
        >>> import torch
        >>> streams = Streams([3, 4])
        >>> u = streams.rand((2, 5), batch_dim=0)
        >>> alone = torch.rand((1, 5), generator=torch.Generator().manual_seed(4))
        >>> torch.equal(u[1:], alone)
        True
    """

    def __init__(self, seeds: Sequence[int], device: torch.device | str = "cpu") -> None:
        if not seeds:
            raise ValueError("Streams needs at least one seed")
        self.generators = [torch.Generator(device=device).manual_seed(int(s)) for s in seeds]

    def __len__(self) -> int:
        return len(self.generators)

    def rand(
        self,
        shape: Sequence[int],
        batch_dim: int,
        device: torch.device | str | None = None,
        out: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Uniforms of ``shape``; ``shape[batch_dim]`` (a multiple of the number of points)
        is split into one chunk per point. ``out``: a tensor of ``shape`` to write them to."""
        shape = list(shape)
        points = len(self.generators)
        if shape[batch_dim] % points:
            raise ValueError(
                f"a draw of shape {tuple(shape)} does not split into {points} points along "
                f"dim {batch_dim}"
            )
        shape[batch_dim] //= points
        if points == 1:  # the whole draw, into out itself
            return mt19937.rand(shape, self.generators[0], device, out)
        chunks = [mt19937.rand(shape, g, device) for g in self.generators]
        if out is None:
            return torch.cat(chunks, dim=batch_dim)
        return torch.cat(chunks, dim=batch_dim, out=out)

    def get_state(self) -> torch.Tensor:
        return torch.stack([g.get_state() for g in self.generators])

    def set_state(self, state: torch.Tensor) -> None:
        # A single generator's state (a checkpoint of a single run) is one stream's.
        state = state.view(len(self.generators), -1) if state.ndim == 1 else state
        if state.shape[0] != len(self.generators):
            raise ValueError(f"a state of {len(self.generators)} streams, got {tuple(state.shape)}")
        for g, s in zip(self.generators, state, strict=True):
            g.set_state(s.clone())


def uniform(
    generator: torch.Generator | Streams,
    shape: Sequence[int],
    *,
    batch_dim: int,
    device: torch.device | str | None = None,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """``torch.rand(shape)`` from ``generator`` (bit for bit, made in C where it is large:
    :func:`~hysteretic_torchrl.mt19937.rand`), or from :class:`Streams` split along
    ``batch_dim`` (the dim of ``shape`` that the batch leads); into ``out`` if given."""
    if isinstance(generator, Streams):
        return generator.rand(shape, batch_dim, device, out)
    return mt19937.rand(shape, generator, device, out)


def derive_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent seeds from one (the env's, the exploration's, ...)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n, dtype=np.uint64) >> 1]
