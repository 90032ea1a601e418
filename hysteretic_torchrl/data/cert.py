"""Concurrent Experience Replay Trajectories (CERTs, Omidshafiei et al., 2017) in TorchRL terms.

Dec-HDRQN's replay keeps each agent's episodes whole and samples, for every agent at once, the
slice of the same episode over the same time steps, so that the independent learners see
*concurrent* experience (their teammates' policies at the same moment). With TorchRL's
multi-agent layout a transition tensordict holds every agent of a joint step (``"agents"``
entries ``[n_agents, ...]``), so one buffer over joint steps is concurrent by construction:
a slice of joint steps is the aligned slice of every agent.

The buffer is torchrl's: :class:`~torchrl.data.TensorDictReplayBuffer` over a
:class:`~torchrl.data.LazyTensorStorage` of joint steps, sampled by
:class:`~torchrl.data.SliceSampler` (``slice_len = burn_in + tau``, ``strict_length=False``),
which never lets a slice cross a trajectory (a change of ``traj_key`` along the storage),
marks each slice's end at ``("next", "truncated")`` and its start at ``"is_init"``. Short
slices (episodes ending before ``slice_len`` steps) come back in one of two layouts: torchrl
0.14's only one, concatenated in a flat ``[<= n_slices * slice_len]`` batch (torchrl 0.15
warns of it), or torchrl 0.15's ``output_layout="batch_time"``, ``[n_slices, slice_len]``
with each short slice's last step repeated and ``("collector", "mask")`` on the real ones,
which the buffer asks for where the sampler has it. :func:`cert_batch` lays either out as
``[n_slices, slice_len]``, zero-padded, with a boolean ``"mask"``: ``True`` on real steps past
the burn-in, the steps the loss learns from
(:class:`~hysteretic_torchrl.objectives.HystereticDQNLoss` reads it); the same batch from
either layout.

Differences from the public Dec-HDRQN code (``lyu-xg/dec-hdrqn``, ``memory.py``): there,
traces are padded *in front* with zero observations (so a trace ends at every step of the
episode, the first ones included) and every trace is unrolled from the zero state; here slices
are padded *behind* (the recurrence is causal, so padding after the last real step cannot
change it) and start either from the stored hidden state or, with ``zero_start_keys``, from
zeros, Dec-HDRQN's choice.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

# torchrl 0.15's sampler lays slices out as [n_slices, slice_len] itself (0.14's has no choice).
BATCH_TIME = "output_layout" in inspect.signature(SliceSampler.__init__).parameters
# What its batch-time layout adds: the real steps, and the last of each row.
_SAMPLER_KEYS = (("collector", "mask"), ("collector", "slice_end"))


def cert_batch(
    sample: TensorDictBase,
    n_slices: int,
    slice_len: int,
    *,
    burn_in: int = 0,
    mask_key: NestedKey = "mask",
    zero_start_keys: Sequence[NestedKey] = (),
    slice_end_key: NestedKey = ("next", "truncated"),
) -> TensorDictBase:
    """Lay a :class:`~torchrl.data.SliceSampler` sample out as ``[n_slices, slice_len]``.

    ``sample`` is what a :class:`~torchrl.data.TensorDictReplayBuffer` with a
    ``SliceSampler(strict_length=False)`` returns: the flat batch of ``n_slices`` slices of at
    most ``slice_len`` steps, one after the other, each ending where ``slice_end_key`` is set
    (the sampler writes it); or, from ``output_layout="batch_time"`` (torchrl 0.15), the
    ``[n_slices, slice_len]`` batch with ``("collector", "mask")`` on the real steps (the
    sampler's own entries are dropped). Slice ``i`` becomes row ``i``, its steps from column 0;
    the columns after a short slice's end are zeros. Written entries:

    * ``mask_key`` (``[n_slices, slice_len]``, bool): real steps at or after column
      ``burn_in``. Burn-in steps only warm the hidden state: the loss ignores them.
    * ``"is_init"``: set at column 0 (a slice starts the recurrence, from the stored state),
      kept where stored (an episode start), ``False`` on padding.
    * the keys in ``zero_start_keys`` (hidden states) are zeroed at column 0: every slice
      is unrolled from the zero state, as Dec-HDRQN trains.

    The layout runs on the sample's device with no host synchronisation.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ends = torch.tensor([0, 0, 1, 0, 1], dtype=torch.bool).unsqueeze(-1)
        >>> flat = TensorDict({"t": torch.tensor([3, 4, 5, 0, 1]),
        ...                    ("next", "truncated"): ends}, [5])
        >>> out = cert_batch(flat, n_slices=2, slice_len=3, burn_in=1)
        >>> out["t"], out["mask"], out["is_init"].squeeze(-1)
        (tensor([[3, 4, 5],
                [0, 1, 0]]), tensor([[False,  True,  True],
                [False,  True, False]]), tensor([[ True, False, False],
                [ True, False, False]]))
    """
    if not 0 <= burn_in < slice_len:
        raise ValueError(f"burn_in must lie in [0, slice_len={slice_len}), got {burn_in}")
    if sample.ndim == 2:  # already [n_slices, slice_len]: zero its padding
        if tuple(sample.shape) != (n_slices, slice_len):
            raise ValueError(f"expected [{n_slices}, {slice_len}], got {sample.batch_size}")
        valid = sample.get(_SAMPLER_KEYS[0]).reshape(n_slices, slice_len).bool()
        sample = _mark_ends(sample, slice_end_key).exclude(*_SAMPLER_KEYS)

        def pad(x: torch.Tensor) -> torch.Tensor:
            return torch.where(valid.view(*valid.shape, *[1] * (x.ndim - 2)), x, x.new_zeros(()))

        out = sample.apply(pad, batch_size=[n_slices, slice_len])
        out.names = None
    elif sample.ndim == 1:
        out, valid = _scatter(sample, n_slices, slice_len, slice_end_key)
    else:
        raise ValueError(
            f"expected a flat or [n_slices, slice_len] sample, got {sample.batch_size}"
        )
    columns = torch.arange(slice_len, device=valid.device)
    out.set(mask_key, valid & (columns >= burn_in))
    first = (columns == 0).expand(n_slices, slice_len).unsqueeze(-1)
    is_init = out.get("is_init", None)
    is_init = first if is_init is None else is_init | first
    out.set("is_init", is_init)
    for key in zero_start_keys:
        h = out.get(key)
        out.set(key, torch.where(first.reshape(*first.shape, *[1] * (h.ndim - 3)), 0, h))
    return out


def _mark_ends(sample: TensorDictBase, truncated_key: NestedKey) -> TensorDictBase:
    """A batch-time sample's slice ends written as the flat layout writes them: at
    ``truncated_key`` (set at each slice's last real step only), or-ed into its ``done``
    sibling, its ``terminated`` sibling zeros where the storage holds none."""
    end = sample.get(_SAMPLER_KEYS[1])
    end = end.reshape(*sample.shape, 1).bool()
    keys = (truncated_key,) if isinstance(truncated_key, str) else tuple(truncated_key)
    done_key, terminated_key = (*keys[:-1], "done"), (*keys[:-1], "terminated")
    sample.set(keys, end)
    done = sample.get(done_key, None)
    sample.set(done_key, end if done is None else done | end)
    if sample.get(terminated_key, None) is None:
        sample.set(terminated_key, torch.zeros_like(end))
    return sample


def _scatter(
    sample: TensorDictBase, n_slices: int, slice_len: int, slice_end_key: NestedKey
) -> tuple[TensorDictBase, torch.Tensor]:
    """A flat sample's slices as the rows of a zero-padded ``[n_slices, slice_len]`` batch,
    and its real steps."""
    n = sample.shape[0]
    ends = sample.get(slice_end_key).reshape(n)
    index = torch.arange(n, device=ends.device)
    starts = torch.ones_like(ends)
    starts[1:] = ends[:-1]
    row = starts.long().cumsum(0) - 1
    # Column of each step: its distance to the last start at or before it.
    col = index - torch.cummax(torch.where(starts, index, 0), 0).values
    where = (row, col)

    def scatter(x: torch.Tensor) -> torch.Tensor:
        return x.new_zeros((n_slices, slice_len, *x.shape[1:])).index_put_(where, x)

    out = sample.apply(scatter, batch_size=[n_slices, slice_len])
    valid = torch.zeros(n_slices, slice_len, dtype=torch.bool, device=ends.device)
    return out, valid.index_put_(where, torch.ones_like(ends))


class CERTReplayBuffer:
    """Whole episodes of joint steps; minibatches of aligned slices ``[n_slices, burn_in +
    tau]`` for every agent at once (:func:`cert_batch`'s layout, with its ``"mask"``).

    A thin holder of torchrl's buffer (:attr:`buffer`: ``TensorDictReplayBuffer``,
    ``LazyTensorStorage``, ``SliceSampler(strict_length=False)``), which does the storing and
    the sampling; this class flattens what it is given into joint steps and pads the slices.

    Args:
        capacity: joint steps stored (the oldest are overwritten).
        tau: steps per slice the loss learns from.
        n_slices: slices per minibatch.

    Keyword Args:
        burn_in: steps before each slice's ``tau`` that only warm the hidden state.
        traj_key: the trajectory ids (the collectors' ``("collector", "traj_ids")``). Data
            without them get ids here, a new one at each row's start and after each
            ``("next", "done")``, so ``[n_envs, T]`` rollouts keep their episodes apart.
        mask_key, zero_start_keys: as in :func:`cert_batch`.
        device: the storage's device (default CPU).
        sampler_kwargs: more :class:`~torchrl.data.SliceSampler` arguments (on torchrl
            0.15 ``output_layout`` defaults to ``"batch_time"``; ``"flat"`` gives the same
            batches, with torchrl's warning on short slices).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> done = torch.tensor([0, 0, 1, 0, 0, 0, 0, 1], dtype=torch.bool).view(1, 8, 1)
        >>> steps = TensorDict({("agents", "features"): torch.randn(1, 8, 2, 3),
        ...                     ("next", "done"): done}, [1, 8])
        >>> rb = CERTReplayBuffer(100, tau=4, n_slices=3)
        >>> rb.extend(steps)
        >>> batch = rb.sample()
        >>> batch["agents", "features"].shape, batch["mask"].shape
        (torch.Size([3, 4, 2, 3]), torch.Size([3, 4]))
    """

    def __init__(
        self,
        capacity: int,
        tau: int,
        n_slices: int,
        *,
        burn_in: int = 0,
        traj_key: NestedKey = ("collector", "traj_ids"),
        mask_key: NestedKey = "mask",
        zero_start_keys: Sequence[NestedKey] = (),
        device: torch.device | str | None = None,
        **sampler_kwargs,
    ) -> None:
        if tau < 1 or n_slices < 1 or burn_in < 0:
            raise ValueError(
                f"need tau >= 1, n_slices >= 1, burn_in >= 0: {tau, n_slices, burn_in}"
            )
        self.tau, self.n_slices, self.burn_in = tau, n_slices, burn_in
        self.slice_len = burn_in + tau
        self.traj_key, self.mask_key = traj_key, mask_key
        self.zero_start_keys = tuple(zero_start_keys)
        if BATCH_TIME:
            sampler_kwargs = {"output_layout": "batch_time", "time_dim_name": None,
                              **sampler_kwargs}  # fmt: skip
        sampler = SliceSampler(
            slice_len=self.slice_len, traj_key=traj_key, strict_length=False, **sampler_kwargs
        )
        self.buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(capacity, device=device if device is not None else "cpu"),
            sampler=sampler,
            batch_size=n_slices * self.slice_len,
        )
        self._next_id: torch.Tensor | int = 0  # a tensor once ids are made: no host sync

    def __len__(self) -> int:
        return len(self.buffer)

    def extend(self, data: TensorDictBase) -> None:
        """Store joint steps ``[*rows, T]`` (time last, e.g. a rollout ``[n_envs, T]``): each
        row's steps stay contiguous, so slices follow each env's own time."""
        if data.ndim == 0:
            raise ValueError("expected joint steps with a time dim, got a 0-d tensordict")
        if data.get(self.traj_key, None) is None:
            done = data.get(("next", "done")).reshape(*data.shape)
            starts = torch.ones_like(done)
            starts[..., 1:] = done[..., :-1]
            ids = starts.reshape(-1).long().cumsum(0) - 1 + self._next_id
            self._next_id = ids[-1] + 1
            data = data.clone(False)
            data.set(self.traj_key, ids.reshape(data.shape))
        self.buffer.extend(data.reshape(-1))

    def sample(self) -> TensorDictBase:
        """A minibatch ``[n_slices, burn_in + tau]`` of aligned slices with its mask."""
        return cert_batch(
            self.buffer.sample(),
            self.n_slices,
            self.slice_len,
            burn_in=self.burn_in,
            mask_key=self.mask_key,
            zero_start_keys=self.zero_start_keys,
        )
