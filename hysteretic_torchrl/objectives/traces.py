"""Hysteretic Q(lambda): the asymmetric TD rule with eligibility traces (the paper's Sec. VII,
"widen the idea of hysteretic agents to [...] TD(lambda)").

Watkins's Q(lambda) (Sutton & Barto, 1998, Sec. 7.6) with the hysteretic weight: each step's TD
error ``delta = r + gamma * max_a' Q(s', a') - Q(s, a)`` moves every entry of the agent's trace,

    Q(x, b) += w(delta) * delta * e(x, b),    w = alpha if delta >= 0 else beta,

so that good news travels back along the trajectory at rate ``alpha`` and bad news at
``beta``; ``beta == alpha`` is Watkins's Q(lambda), ``lambda == 0`` one-step hysteretic
Q-learning, bit for bit.

Traces are sparse: per table, a ring of the ``K`` most recent (state, action) entries and their
eligibilities, with ``K`` the smallest integer with ``(gamma * lambda) ** K < cutoff``; older
entries, whose eligibility fell below the cut-off, are dropped. A step costs O(K) whatever the
table's size (the partially observable pursuit's tables hold 315 MB).
"""

from __future__ import annotations

import math

import torch

from hysteretic_torchrl.modules.q_table import QTable
from hysteretic_torchrl.objectives.asymmetric_td import (
    AsymmetricTDLoss,
    TDError,
    Transition,
    Update,
    Write,
    asymmetric_increment,
)
from hysteretic_torchrl.utils import hyperparameter, number_in, positive_int

CUTS = ("watkins", "peng", "naive")
TRACES = ("replacing", "accumulating")


def trace_length(decay: float, cutoff: float = 1e-3) -> int:
    """The smallest ``K >= 1`` with ``decay ** K < cutoff``: how many steps an entry stays in a
    trace that decays by ``decay = gamma * lambda`` per step.

    Examples:
        >>> trace_length(0.9 * 0.8)
        22
        >>> trace_length(0.0)
        1
    """
    number_in("decay", decay, 0.0, 1.0, open_high=True)
    number_in("cutoff", cutoff, 0.0, 1.0, open_low=True, open_high=True)
    if decay == 0.0:
        return 1
    k = max(1, math.ceil(math.log(cutoff) / math.log(decay)))
    # The logarithms may round either way: settle K on the powers themselves.
    while decay**k >= cutoff:
        k += 1
    while k > 1 and decay ** (k - 1) < cutoff:
        k -= 1
    return k


class HystereticLambdaLoss(AsymmetricTDLoss):
    """Hysteretic Q(lambda): hysteretic Q-learning with sparse eligibility traces.

    Per step and agent, with the transition ``(s, a, r, s')``:

    1. ``delta = r + gamma * max_a' Q(s', a') - Q(s, a)`` (no bootstrap where ``s'`` is
       terminal), as in one-step Q-learning.
    2. The older entries' eligibilities decay by ``gamma * lambda``. With ``cut="watkins"``
       they are zeroed if ``a`` was exploratory: not greedy w.r.t. the learner's own ``Q(s, .)``
       (``Q(s, a) < max_b Q(s, b)``; ties count as greedy), since the return that follows an
       exploratory action says nothing of the greedy policy the older entries learn about. This
       is Sutton & Barto's cut on ``a' != a*``, one step later: here the action is the one the
       agent chose from the table it now updates.
    3. ``(s, a)`` enters the trace with ``e = 1`` and every entry moves by
       ``w(delta) * delta * e``.
    4. Where the episode ended (``transition.done``: termination or truncation, e.g. ball
       balancing's 20 s trials; else termination) the trace is emptied.

    ``cut="naive"`` never cuts (naive Q(lambda), biased by exploration); ``cut="peng"`` is Peng &
    Williams's (1996) Q(lambda): never cut, ``(s, a)`` moves by its one-step error ``delta`` and
    the older entries by ``r + gamma * max Q(s', .) - max Q(s, .)``, each with the weight of its
    own error's sign.

    **Replacing traces** (the default) set ``e(s, a) = 1`` on a visit. Accumulating traces add 1
    instead, so that a pair visited again and again (a predator waiting beside the prey) carries
    ``e`` up to ``1 / (1 - gamma * lambda)``: with the optimistic ``alpha`` this amplifies
    repeated optimistic increments, the one-off luck of a teammate counted several times over,
    which hysteresis is meant to damp. Replacing is also Singh & Sutton's (1996) recommendation
    for tabular tasks. ``trace="accumulating"`` is the option.

    **The ring.** ``trace_index`` and ``trace_value`` ``[*batch, n_tables, K]`` (learner state,
    see :attr:`state_names`) hold, slot 0 the newest, the flat table indices of the last ``K``
    steps' entries and the eligibilities they were moved by (zeroed where the episode ended:
    the trace is empty). A step writes ``K`` table entries
    per agent: ``Q(s, a)`` and the ring's ``K - 1`` newest entries (the oldest drops out), then
    shifts the ring. A pair already in the ring is not counted twice: with replacing traces its
    older slot is zeroed before the update (Watkins, naive) or after it (Peng, whose older
    entries move before ``(s, a)`` re-enters the trace); with accumulating traces its
    eligibility moves to the new slot, ``1 + e``. So no two slots with a nonzero eligibility
    share an index, and where an older slot still moves ``(s, a)`` (accumulating, Peng) its
    increment is added into the write of ``Q(s, a)``: every entry gets one increment per step.

    **Arithmetic.** ``Q(s, a)`` moves by ``w(delta) * delta`` exactly as in
    :class:`AsymmetricTDLoss`; so ``lambda = 0`` (``K = 1``, or any ``max_trace`` since the
    older slots then move by ``+0.0``) is one-step hysteretic Q-learning bit for bit. A traced
    entry ``Q_j`` is moved toward the target ``Q_j + delta * e_j``: by ``w(d_j) * d_j`` with
    ``d_j = (Q_j + delta * e_j) - Q_j``, which is ``delta * e_j`` up to the rounding of ``Q_j``
    (a result within one float ulp of ``Q_j + w * delta * e_j``), and has its sign or is 0.

    **The loss path.** :meth:`td_step` returns the TD errors of every entry it writes, so
    that the base :meth:`forward`'s loss ``1/2 w(d) d**2`` covers the whole trace: the
    :class:`~hysteretic_torchrl.objectives.asymmetric_td.TDError` fields are
    ``[*batch, n_tables * K]`` (``view(*batch, n_tables, K)``: per agent, slot 0 ``Q(s, a)``
    with the step's TD error, then the traced entries with the targets ``Q_j + delta * e_j``),
    and one ``SGD(lr=1)`` step on the summed loss is :meth:`update_` bit for bit (both add
    ``w(d_j) * d_j``; where two rows hold ``(s, a)`` the gradient adds their increments, as the
    fast path's single write does). So what :meth:`update_` returns and :meth:`forward` writes
    at its ``priority`` key are these rows too (the step's TD errors: ``[..., ::K]``; with
    ``K = 1`` the one-step errors themselves), and ``alpha`` and ``beta`` may vary over the
    batch but not per agent (a last dim of 1), so that they broadcast against the rows.

    Traces need the transitions of one step of every table, in order: transitions with leading
    dims (a replay minibatch) are refused.

    Args:
        q_table: the learners' tables.
        alpha: learning rate of positive TD errors, in (0, 1].
        beta: learning rate of negative TD errors, in [0, 1] (``alpha``: Q(lambda)).
        gamma: discount factor in [0, 1).
        lambda_: trace decay in [0, 1]; may broadcast over the batch like the rates.
        cut: ``"watkins"`` (default), ``"peng"`` or ``"naive"``.
        trace: ``"replacing"`` (default) or ``"accumulating"``.
        cutoff: eligibility under which an entry drops out of the trace, in (0, 1); sets ``K``
            from the largest ``gamma * lambda`` of the batch (:func:`trace_length`).
        max_trace: ``K`` itself, overriding ``cutoff``.
        reduction: see :class:`AsymmetricTDLoss` (``"sum"`` for the tabular update).

    Raises:
        ValueError: a hyperparameter out of range (or rates per agent), in one line.

    Examples:
        A reward at the end of a chain ``0 -> 1 -> 2 -> end`` reaches the first state in one
        episode (``gamma * lambda = 0.72``):

        >>> import torch
        >>> from tensordict import TensorDict
        >>> q = QTable(n_states=3, n_actions=2)
        >>> loss = HystereticLambdaLoss(q, alpha=0.5, beta=0.05, gamma=0.9, lambda_=0.8)
        >>> loss.max_trace
        22
        >>> def step(s, r, end):
        ...     return TensorDict({
        ...         ("agents", "observation"): torch.tensor([s]),
        ...         ("agents", "action"): torch.tensor([0]),
        ...         ("next", "agents", "observation"): torch.tensor([(s + 1) % 3]),
        ...         ("next", "agents", "reward"): torch.tensor([[r]]),
        ...         ("next", "terminated"): torch.tensor([end]),
        ...         ("next", "done"): torch.tensor([end]),
        ...     }, [])
        >>> for s, r, end in ((0, 0.0, False), (1, 0.0, False), (2, 1.0, True)):
        ...     _ = loss.update_(step(s, r, end))
        >>> q.table.detach()[0, :, 0]  # 0.5 * 0.72**2, 0.5 * 0.72, 0.5
        tensor([0.2592, 0.3600, 0.5000])
        >>> float(loss.trace_value.abs().sum())  # the episode ended: the trace is empty
        0.0
    """

    state_names = ("trace_index", "trace_value")
    splits_by_rows = False  # trace_index holds flat indices into the whole table

    def __init__(
        self,
        q_table: QTable,
        *,
        alpha: float | torch.Tensor = 0.1,
        beta: float | torch.Tensor = 0.01,
        gamma: float | torch.Tensor = 0.9,
        lambda_: float | torch.Tensor = 0.8,
        cut: str = "watkins",
        trace: str = "replacing",
        cutoff: float = 1e-3,
        max_trace: int | None = None,
        reduction: str = "sum",
    ) -> None:
        super().__init__(q_table, alpha=alpha, beta=beta, gamma=gamma, reduction=reduction)
        if cut not in CUTS:
            raise ValueError(f"cut must be one of {CUTS}, got {cut!r}")
        if trace not in TRACES:
            raise ValueError(f"trace must be one of {TRACES}, got {trace!r}")
        lambda_ = hyperparameter("lambda_", lambda_, 0.0, 1.0)
        for name in ("alpha", "beta"):
            rate = getattr(self, name)
            if rate.ndim and rate.shape[-1] != 1:
                raise ValueError(
                    f"{name} must not vary per agent (its last dim must be 1, got shape "
                    f"{tuple(rate.shape)}): it weights the traced entries' rows of each agent"
                )
        table = q_table.table
        self.cut, self.trace = cut, trace
        self.register_buffer("lambda_", lambda_.to(table.device))
        # gamma * lambda in float32, once: the eligibilities' decay per step.
        self.register_buffer("decay", (self.gamma * self.lambda_).to(table.dtype))
        if max_trace is None:
            self.max_trace = trace_length(float(self.decay.max()), cutoff)
        else:
            self.max_trace = positive_int("max_trace", max_trace)
        shape = (*q_table.batch_size, q_table.n_agents)
        self._tables_shape = torch.Size(shape)
        k = self.max_trace
        # Empty slots point at entry (0, 0) of their own table, so that their +0.0 writes stay
        # in the agent's table.
        zeros = torch.zeros(shape, dtype=torch.int64, device=table.device)
        own = q_table.flat_index(zeros, zeros)
        self.register_buffer("trace_index", own.unsqueeze(-1).expand(*shape, k).contiguous())
        self.register_buffer(
            "trace_value", torch.zeros(*shape, k, dtype=table.dtype, device=table.device)
        )
        # Flat positions of the ring's slots, for put_.
        position = torch.arange(math.prod(shape) * k, device=table.device).view(*shape, k)
        self.register_buffer("_ring_position", position, persistent=False)

    @torch.no_grad()
    def reset_traces(self) -> None:
        """Empty every trace (a new run from the same tables)."""
        self.trace_value.zero_()

    def td_step(
        self, tensors: dict[str, torch.Tensor], transition: Transition
    ) -> tuple[TDError, Update]:
        """One step of hysteretic Q(lambda) as a pure function (see the class docstring): the
        TD errors of the ``K`` entries written per agent, ``[*batch, n_tables * K]`` (slot 0 of
        each agent: ``Q(s, a)``), and the writes (table increments, the shifted ring). O(K) per
        agent; no host sync, no data-dependent shape."""
        seen = self.learner_view(transition)
        state = seen.observation
        if state.shape != self._tables_shape:
            raise ValueError(
                f"HystereticLambdaLoss: traces follow one step of every table, transitions of "
                f"shape {tuple(self._tables_shape)}; got {tuple(state.shape)} (a replay "
                "minibatch has no trajectory to trace)"
            )
        q, table = self.q_table, tensors["table"]
        flat = table.view(-1)
        index = q.flat_index(state, seen.action)
        target = self.td_target(table, seen)
        q_sa = flat.take(index)
        delta = target - q_sa
        increment = asymmetric_increment(delta, self.alpha, self.beta)
        ended = seen.done
        if ended is None and seen.continues is not None:
            ended = ~seen.continues
        k = self.max_trace
        if k == 1:  # the one-step rule, and a ring that holds the last entry
            value = torch.ones_like(q_sa)
            if ended is not None:
                value = torch.where(ended, 0.0, value)
            put = {
                "trace_index": Write(self._ring_position, index.unsqueeze(-1)),
                "trace_value": Write(self._ring_position, value.unsqueeze(-1)),
            }
            error = TDError(index, target, delta)
            return error, Update(add={"table": Write(index, increment)}, put=put)

        # Per agent, the slots [..., K] of the ring: its K - 1 newest entries (the oldest drops
        # out), their eligibilities decayed by gamma * lambda.
        older = tensors["trace_index"][..., : k - 1]
        eligibility = tensors["trace_value"][..., : k - 1] * self.decay.unsqueeze(-1)
        same = older == index.unsqueeze(-1)  # an older copy of (s, a): at most one with e > 0
        trace_delta = delta
        if self.cut != "naive":
            best = q.lookup(table, state).amax(-1)
            if self.cut == "watkins":  # a exploratory: the older entries leave the trace
                eligibility = torch.where((q_sa >= best).unsqueeze(-1), eligibility, 0.0)
            else:  # Peng: the older entries learn from the error of V(s) = max Q(s, .)
                trace_delta = target - best
        if self.trace == "replacing" and self.cut != "peng":
            eligibility = torch.where(same, 0.0, eligibility)  # e(s, a) = 1, not 1 + e
        older_q = flat.take(older)
        older_target = older_q + trace_delta.unsqueeze(-1) * eligibility
        older_delta = older_target - older_q
        alpha, beta = self.alpha.unsqueeze(-1), self.beta.unsqueeze(-1)
        older_increment = asymmetric_increment(older_delta, alpha, beta)
        # An older slot that still moves (s, a) (accumulating, Peng) adds into its one write.
        increment = increment + torch.where(same, older_increment, 0.0).sum(-1)
        older_increment = torch.where(same, 0.0, older_increment)

        # The ring after the step: (s, a) in slot 0 with its eligibility, its older copy empty.
        if self.trace == "replacing":
            current = torch.ones_like(q_sa)
        else:
            current = 1.0 + torch.where(same, eligibility, 0.0).sum(-1)
        values = torch.cat([current.unsqueeze(-1), torch.where(same, 0.0, eligibility)], -1)
        if ended is not None:
            values = torch.where(ended.unsqueeze(-1), 0.0, values)
        indices = torch.cat([index.unsqueeze(-1), older], -1)
        # The rows of every written entry, [*batch, n_tables * K]: rates of shape [..., 1]
        # broadcast against them as against [*batch, n_tables], so the base loss path runs.
        error = TDError(
            indices.flatten(-2),
            torch.cat([target.unsqueeze(-1), older_target], -1).flatten(-2),
            torch.cat([delta.unsqueeze(-1), older_delta], -1).flatten(-2),
        )
        increments = torch.cat([increment.unsqueeze(-1), older_increment], -1)
        put = {
            "trace_index": Write(self._ring_position, indices),
            "trace_value": Write(self._ring_position, values),
        }
        return error, Update(add={"table": Write(indices, increments)}, put=put)
