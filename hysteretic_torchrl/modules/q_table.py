"""Tabular action values as a TensorDict module."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from hysteretic_torchrl.utils import positive_int


class QTable(TensorDictModuleBase):
    """One Q-table per agent and per batch element, read as a TensorDict module.

    The table has shape ``[*batch_size, n_agents, n_states, n_actions]``: every trial (run) of a
    batch owns its tables, and each agent keeps its own, as independent learners do. ``forward``
    reads the agents' state indices ``[..., *batch_size, n_agents]`` and writes their action values
    ``[..., *batch_size, n_agents, n_actions]``; leading dims (time, a replay batch) broadcast, and
    a table with ``batch_size=()`` is shared by the whole batch.

    **Layout of stored experience.** States, actions and rewards end in the tables' dims
    ``[*batch_size, n_agents]``, right-aligned, as torch broadcasts. A replay buffer item is
    therefore one step of the *whole* batch: ``rb.extend(td.unsqueeze(0))`` of a step
    ``[*batch_size]``, or ``rb.extend(data.movedim(-1, 0))`` of a Collector batch
    ``[*batch_size, T]`` (collectors put time last; ``extend`` splits along dim 0). A sampled
    minibatch then adds its leading dim, ``[M, *batch_size, n_agents]``, and broadcasts.
    ``rb.extend(data)`` as it comes would store the games as items (a sample
    ``[M, T, n_agents]``, or ``[M, n_agents]`` for a step): the table refuses such shapes with
    a ValueError naming both, except where ``T`` happens to equal ``batch_size[-1]``, which no
    shape check can tell from the right layout.

    The table is an ``nn.Parameter`` so that the loss path of the learners can differentiate
    through it; the learners' fast path updates it in place.

    Args:
        n_states: number of states (observation indices) of each agent.
        n_actions: number of actions of each agent.
        n_agents: number of agents (tables) per batch element.
        batch_size: batch shape of the tables.
        init: initial Q-value.
        observation_key: where the state indices are read.
        action_value_key: where the action values are written.
        device: where the table lives.
        dtype: floating dtype of the table.
        table: a tensor of the table's shape to hold the values in, its memory shared (e.g.
            rows of a larger table: :meth:`batch_rows`); ``init``, ``device`` and ``dtype``
            are then its.

    Raises:
        ValueError: from :meth:`rows`, :meth:`flat_index`, :meth:`lookup` (and so
            :meth:`forward` and the learners) when the states' trailing dims do not broadcast
            against ``[*batch_size, n_agents]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = QTable(n_states=4, n_actions=3, n_agents=2, batch_size=(5,))
        >>> q.table.shape
        torch.Size([5, 2, 4, 3])
        >>> td = TensorDict({("agents", "observation"): torch.zeros(5, 2, dtype=torch.long)}, [5])
        >>> q(td)["agents", "action_value"].shape
        torch.Size([5, 2, 3])
        >>> q.values(torch.zeros(64, 5, 2, dtype=torch.long)).shape  # a replay minibatch
        torch.Size([64, 5, 2, 3])
        >>> q.values(torch.zeros(64, 2, dtype=torch.long))
        Traceback (most recent call last):
        ...
        ValueError: QTable(batch_size=(5,), n_agents=2): state of shape (64, 2) does not ...
    """

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        n_agents: int = 1,
        batch_size: Sequence[int] | torch.Size = (),
        *,
        init: float = 0.0,
        observation_key: NestedKey = ("agents", "observation"),
        action_value_key: NestedKey = ("agents", "action_value"),
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        table: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        for name, value in (
            ("n_states", n_states),
            ("n_actions", n_actions),
            ("n_agents", n_agents),
        ):
            positive_int(name, value)
        self.batch_size = torch.Size(batch_size)
        self.n_states, self.n_actions, self.n_agents = n_states, n_actions, n_agents
        self.in_keys = [observation_key]
        self.out_keys = [action_value_key]
        shape = (*self.batch_size, n_agents, n_states, n_actions)
        if table is None:
            table = torch.full(shape, float(init), device=device, dtype=dtype)
        elif table.shape != shape:
            raise ValueError(f"QTable: table of shape {tuple(table.shape)}, expected {shape}")
        device = table.device
        self.table = nn.Parameter(table)
        n_tables = math.prod(self.batch_size) * n_agents
        # Row of state 0 of every (batch element, agent) in the table seen as [n_tables * S, A].
        row_base = (torch.arange(n_tables, device=device) * n_states).view(
            *self.batch_size, n_agents
        )
        self.register_buffer("_row_base", row_base, persistent=False)
        self.register_buffer("_flat_base", row_base * n_actions, persistent=False)
        # What every call checks, as plain attributes (a buffer's shape would go through
        # nn.Module.__getattr__ on each call): the dims a state ends in, the table's shape.
        self._tail = torch.Size((*self.batch_size, n_agents))
        self._tail_start = -len(self._tail)
        self._table_shape = self.table.shape

    def batch_rows(self, dim: int, start: int, stop: int) -> QTable:
        """The tables of rows ``[start, stop)`` of batch dim ``dim`` (the dims before it of
        size 1, so that they are one block of memory), as a QTable of their own that shares
        this one's memory (what it writes, this one holds)."""
        size = self.batch_size
        inside = 0 <= dim < len(size) and 0 <= start < stop <= size[dim]
        if not inside or any(n != 1 for n in size[:dim]):
            raise ValueError(
                f"QTable(batch_size={tuple(size)}): no contiguous rows {start}:{stop} of batch "
                f"dim {dim}"
            )
        return self._sharing(self.table.detach().narrow(dim, start, stop - start))

    def batch_envs(self, start: int, stop: int) -> QTable:
        """The tables of envs ``[start, stop)`` of the batch seen flat (its dims as one), as a
        QTable of batch ``(stop - start,)`` that shares this one's memory."""
        n = math.prod(self.batch_size)
        if not 0 <= start < stop <= n:
            raise ValueError(
                f"QTable(batch_size={tuple(self.batch_size)}): no envs {start}:{stop} of {n}"
            )
        flat = self.table.detach().view(n, *self.table.shape[len(self.batch_size) :])
        return self._sharing(flat[start:stop])

    def _sharing(self, table: torch.Tensor) -> QTable:
        """A QTable over ``table``, a view of this one's (its batch dims, then this one's)."""
        return QTable(
            self.n_states,
            self.n_actions,
            self.n_agents,
            table.shape[: table.dim() - 3],
            observation_key=self.in_keys[0],
            action_value_key=self.out_keys[0],
            table=table,
        )

    # -- shape checks: on torch.Size only (Python ints), so no tensor op and no host sync; where
    # the shapes match (every step of a well-formed loop) they cost a slice and a comparison,
    # and torch.compile evaluates them once, at trace time. A state with fewer dims than the
    # tail fails the comparison and takes the full broadcast check.
    def _check(self, **shapes: torch.Size) -> None:
        """A ValueError naming every shape unless they broadcast against the tables'."""
        base = tuple(self._tail)
        try:
            torch.broadcast_shapes(base, *shapes.values())
        except RuntimeError:
            pass
        else:
            return
        given = ", ".join(f"{name} of shape {tuple(shape)}" for name, shape in shapes.items())
        expected = ", ".join(map(str, base))
        raise ValueError(
            f"QTable(batch_size={tuple(self.batch_size)}, n_agents={self.n_agents}): {given} "
            f"does not broadcast against the tables' {base}; expected (..., {expected}): "
            "leading dims (time, a replay minibatch) first, then the tables' batch_size, then "
            "the agents. A replay buffer item must be one step of the whole batch: "
            "rb.extend(td.unsqueeze(0)) for a step [*batch_size], rb.extend(data.movedim(-1, 0)) "
            "for a Collector batch [*batch_size, T] (rb.extend(data) splits it along the games)."
        )

    def rows(self, state: torch.Tensor) -> torch.Tensor:
        """Row indices of ``state`` ``[..., *batch_size, n_agents]`` in the table seen as
        ``[-1, n_actions]``; leading dims broadcast.

        Raises:
            ValueError: if ``state`` does not broadcast against ``[*batch_size, n_agents]``.
        """
        if state.shape[self._tail_start :] != self._tail:
            self._check(state=state.shape)
        return self._row_base + state

    def flat_index(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Indices of the entries ``Q(state, action)`` in the flattened table; ``state`` and
        ``action`` are ``[..., *batch_size, n_agents]``, leading dims broadcast.

        Raises:
            ValueError: if ``state`` and ``action`` do not broadcast against each other and
                ``[*batch_size, n_agents]``.
        """
        shape = state.shape
        if shape[self._tail_start :] != self._tail or action.shape != shape:
            self._check(state=state.shape, action=action.shape)
            # Broadcastable but unlike: out of place, as ``action`` may add leading dims.
            return torch.add(self._flat_base, state, alpha=self.n_actions) + action
        if self.n_states == 1:
            return self._flat_base + action
        return torch.add(self._flat_base, state, alpha=self.n_actions).add_(action)

    def values(self, state: torch.Tensor) -> torch.Tensor:
        """The action values ``Q(state, .)``, shape ``[*state.shape, n_actions]``."""
        return self.lookup(self.table, state)

    def lookup(self, tensor: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The rows ``tensor[..., state, :]`` of any tensor shaped like the table (a learner's
        statistics per state and action), shape ``[*state.shape, n_actions]`` (the broadcast
        shape of ``state`` and ``[*batch_size, n_agents]``).

        Raises:
            ValueError: if ``tensor`` is not shaped like the table, or ``state`` does not
                broadcast against ``[*batch_size, n_agents]``.
        """
        if tensor.shape != self._table_shape:
            raise ValueError(
                f"QTable.lookup: tensor of shape {tuple(tensor.shape)}, expected the table's "
                f"{tuple(self._table_shape)} ([*batch_size, n_agents, n_states, n_actions])"
            )
        if self.n_states == 1 and state.shape == self._tail:
            # Repeated games have a single state: a view, no gather.
            return tensor[..., 0, :]
        rows = self.rows(state)
        flat_rows = tensor.reshape(-1, self.n_actions).index_select(0, rows.reshape(-1))
        return flat_rows.view(*rows.shape, self.n_actions)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.out_keys[0], self.values(tensordict.get(self.in_keys[0])))
        return tensordict

    @torch.no_grad()
    def reset_parameters(self, init: float = 0.0) -> None:
        """Set every Q-value back to ``init``."""
        self.table.fill_(init)
