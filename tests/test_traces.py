"""Hysteretic Q(lambda) (objectives/traces.py): one-step hysteretic at lambda = 0, a plain-Python
Watkins's / Peng's Q(lambda) on dicts, the loss path, the fused loop, the O(K) cost."""

import math
import warnings
from functools import partial

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from test_fused import _assert_same, _fused, _reference, _team

from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.engine.teams import make_team
from hysteretic_torchrl.envs import BallBalancingEnv, PursuitEnv
from hysteretic_torchrl.modules import EpsilonGreedy, QTable, TabularActor
from hysteretic_torchrl.objectives import AsymmetricTDLoss, HystereticLambdaLoss
from hysteretic_torchrl.objectives.asymmetric_td import apply_update_
from hysteretic_torchrl.objectives.learners import LEARNERS, batches
from hysteretic_torchrl.objectives.traces import trace_length

VARIANTS = [
    (cut, trace) for cut in ("watkins", "peng", "naive") for trace in ("replacing", "accumulating")
]
ROWS = {"alpha": [0.5, 0.3, 0.2], "beta": [0.05, 0.3, 0.0]}  # hysteretic, Q(lambda), distributed


def rates(batch):
    """Per-row rates of a batch ``(3, ...)``, shaped as make_team shapes them."""
    shape = (3,) + (1,) * len(batch)
    return {name: torch.tensor(values).view(shape) for name, values in ROWS.items()}


def random_table(batch, n_agents, n_states, n_actions, seed=1):
    q = QTable(n_states, n_actions, n_agents, batch)
    with torch.no_grad():
        q.table.copy_(torch.randn(q.table.shape, generator=torch.Generator().manual_seed(seed)))
    return q


def random_transitions(steps, batch, n_agents, n_states, n_actions, seed=0):
    """Transitions with unrelated states (not a trajectory), ends at random."""
    g = torch.Generator().manual_seed(seed)
    shape = (*batch, n_agents)
    out = []
    for _ in range(steps):
        terminated = torch.rand((*batch, 1), generator=g) < 0.1
        out.append(
            TensorDict(
                {
                    ("agents", "observation"): torch.randint(n_states, shape, generator=g),
                    ("agents", "action"): torch.randint(n_actions, shape, generator=g),
                    ("next", "agents", "observation"): torch.randint(n_states, shape, generator=g),
                    ("next", "agents", "reward"): torch.randn((*shape, 1), generator=g) * 10,
                    ("next", "terminated"): terminated,
                    ("next", "done"): terminated | (torch.rand((*batch, 1), generator=g) < 0.1),
                },
                batch_size=batch,
            )
        )
    return out


def chain_steps(steps, batch=(3,), n_agents=2, n_states=6, horizon=15, seed=0):
    """Each agent walks its own chain ``0 .. n_states - 1``: action 1 goes right (+10 and the
    end of the episode past the last state), action 0 left (-1); a random policy, right with
    probability 0.7, so that trajectories turn back (revisits) and some actions are greedy and
    some not; episodes are truncated after ``horizon`` steps. Ends are per agent."""
    g = torch.Generator().manual_seed(seed)
    shape = (*batch, n_agents)
    position = torch.zeros(shape, dtype=torch.long)
    clock = torch.zeros(shape, dtype=torch.long)
    out = []
    for _ in range(steps):
        right = torch.rand(shape, generator=g) < 0.7
        terminated = right & (position == n_states - 1)
        moved = torch.where(right, position + 1, (position - 1).clamp(min=0))
        next_position = torch.where(terminated, 0, moved)
        reward = torch.where(terminated, 10.0, torch.where(right, 0.0, -1.0))
        clock += 1
        done = terminated | (clock >= horizon)
        out.append(
            TensorDict(
                {
                    ("agents", "observation"): position.clone(),
                    ("agents", "action"): right.long(),
                    ("next", "agents", "observation"): next_position,
                    ("next", "agents", "reward"): reward.unsqueeze(-1),
                    ("next", "terminated"): terminated,
                    ("next", "done"): done,
                },
                batch_size=batch,
            )
        )
        position = torch.where(done, 0, next_position)
        clock = torch.where(done, 0, clock)
    return out


class ReferenceQLambda:
    """Q(lambda) on dicts, one learner per table, from Sutton & Barto (1998): Watkins's
    (Fig. 7.14) and naive Q(lambda), Peng & Williams's (1996, Sec. 7.6), with the asymmetric
    weight ``w(delta) = alpha if delta >= 0 else beta`` and traces of the last ``k`` steps.

    Per step: ``Q(s, a) < max Q(s, .)`` cuts Watkins's trace (``a != a*`` of the step before,
    the order of an agent that acts from the table it then updates); every traced entry moves
    by ``w(delta) delta e`` (Peng: the older entries by the error of ``max Q(s, .)``); the visit
    sets ``e(s, a) = 1`` (replacing: before the update but in Peng's, whose older entries move
    first) or adds 1; the trace decays by ``gamma * lambda`` and is emptied at the end of an
    episode. The visit's own ``+1`` is written as the one-step increment ``w(delta) delta``
    (the same sum).

    ``exact=False`` is the textbook arithmetic in float64. ``exact=True`` is float32 in the
    learner's order: a traced ``Q_j`` moves by ``w(d) d`` with ``d = (Q_j + delta e) - Q_j``,
    an entry's increments of one step add up before it moves once.
    """

    def __init__(self, loss, exact):
        q = loss.q_table
        shape = (*q.batch_size, q.n_agents)

        def per_table(x):
            return torch.broadcast_to(x, shape).reshape(-1).tolist()

        self.num = np.float32 if exact else float
        self.exact = exact
        self.q0 = q.table.detach().reshape(-1, q.n_states, q.n_actions).numpy().copy()
        self.n_actions = q.n_actions
        self.alpha, self.beta = per_table(loss.alpha), per_table(loss.beta)
        self.gamma, self.lambda_ = per_table(loss.gamma), per_table(loss.lambda_)
        self.k, self.cut, self.trace = loss.max_trace, loss.cut, loss.trace
        n = len(self.alpha)
        self.q = [{} for _ in range(n)]
        self.e = [{} for _ in range(n)]
        self.last = [{} for _ in range(n)]
        self.t = 0

    def value(self, i, s, a):
        return self.q[i].get((s, a), self.num(self.q0[i, s, a]))

    def step(self, td):
        q = td["agents", "observation"]
        n = len(self.alpha)

        def flat(x):  # per table; ends at the root [*batch, 1] hold for every agent
            return torch.broadcast_to(x, q.shape).reshape(-1).tolist()

        reward = td["next", "agents", "reward"].squeeze(-1)
        columns = zip(
            flat(q),
            flat(td["agents", "action"]),
            flat(reward),
            flat(td["next", "agents", "observation"]),
            flat(td["next", "terminated"]),
            flat(td["next", "done"]),
            strict=True,
        )
        for i, transition in zip(range(n), columns, strict=True):
            self._step(i, *transition)
        self.t += 1

    def _step(self, i, s, a, r, s2, terminated, done):
        num, e, last = self.num, self.e[i], self.last[i]
        alpha, beta = num(self.alpha[i]), num(self.beta[i])
        gamma, lambda_ = num(self.gamma[i]), num(self.lambda_[i])
        for key in [key for key in e if self.t - last[key] >= self.k]:
            del e[key]  # older than the ring
        values = [self.value(i, s, b) for b in range(self.n_actions)]
        if self.cut == "watkins" and values[a] < max(values):
            e.clear()  # a was exploratory
        bootstrap = (
            num(0.0)
            if terminated
            else gamma * max(self.value(i, s2, b) for b in range(self.n_actions))
        )
        target = num(r) + bootstrap
        delta = target - values[a]
        trace_delta = target - max(values) if self.cut == "peng" else delta
        if self.trace == "replacing" and self.cut != "peng":
            e.pop((s, a), None)  # e(s, a) = 1 replaces it

        increments = {}
        for key, eligibility in e.items():
            q_j = self.value(i, *key)
            d = (q_j + trace_delta * eligibility) - q_j if self.exact else trace_delta * eligibility
            increments[key] = (alpha if d >= 0 else beta) * d
        one_step = (alpha if delta >= 0 else beta) * delta
        increments[(s, a)] = increments.get((s, a), num(0.0)) + one_step
        for key, increment in increments.items():
            self.q[i][key] = self.value(i, *key) + increment

        e[(s, a)] = num(1.0) if self.trace == "replacing" else num(1.0) + e.get((s, a), 0.0)
        last[(s, a)] = self.t
        decay = gamma * lambda_
        for key in e:
            e[key] = e[key] * decay
        if done:
            e.clear()

    def table(self, shape):
        q = self.q0.astype(np.float64 if not self.exact else np.float32)
        for i, entries in enumerate(self.q):
            for (s, a), value in entries.items():
                q[i, s, a] = value
        return torch.from_numpy(q).reshape(shape)


def learner(batch=(3,), n_agents=2, n_states=6, n_actions=2, **kwargs):
    q = random_table(batch, n_agents, n_states, n_actions)
    return HystereticLambdaLoss(q, **{**rates(batch), "gamma": 0.9, **kwargs})


# -- 1. lambda = 0 is one-step hysteretic Q-learning ------------------------------------------


@pytest.mark.parametrize(("cut", "trace"), VARIANTS)
@pytest.mark.parametrize("max_trace", [None, 4])
def test_lambda_zero_is_one_step_hysteretic_bit_for_bit(cut, trace, max_trace):
    # max_trace=4: older slots kept, which lambda = 0 moves by +0.0.
    options = {"lambda_": 0.0, "cut": cut, "trace": trace, "max_trace": max_trace}
    traced = learner(batch=(3, 2), n_states=5, n_actions=3, **options)
    assert traced.max_trace == (1 if max_trace is None else 4)
    one_step = AsymmetricTDLoss(random_table((3, 2), 2, 5, 3), **rates((3, 2)), gamma=0.9)
    assert torch.equal(traced.q_table.table, one_step.q_table.table)
    for td in random_transitions(60, (3, 2), 2, 5, 3):
        errors = traced.update_(td.clone())
        expected = one_step.update_(td.clone())
        assert torch.equal(errors[..., :: traced.max_trace], expected)
    assert torch.equal(traced.q_table.table, one_step.q_table.table)
    assert not torch.equal(one_step.q_table.table, random_table((3, 2), 2, 5, 3).table)


@pytest.mark.parametrize(("compile", "max_trace"), [(False, None), (True, 3)])
def test_lambda_zero_team_is_the_hysteretic_team_in_the_fused_loop(compile, max_trace):
    def team(learners, options=None):
        return make_team(
            PursuitEnv,
            learners,
            runs=3,
            alpha=0.3,
            beta=0.03,
            gamma=0.9,
            explorer=partial(EpsilonGreedy, 0.1),
            seed=5,
            device=torch.device("cpu"),
            options=options,
        )

    hysteretic = team(["hysteretic", "decentralized"])
    zero = {"lambda_": 0.0}
    traced = team(["hysteretic_lambda", "q_lambda"], {"hysteretic_lambda": zero, "q_lambda": zero})
    assert isinstance(traced.loss, HystereticLambdaLoss) and traced.loss.max_trace == 1
    if max_trace is not None:  # older slots in the compiled kernel, moved by +0.0
        old = traced.loss
        loss = HystereticLambdaLoss(
            traced.q_table, alpha=old.alpha, beta=old.beta, lambda_=0.0, max_trace=max_trace
        )
        traced.loss, traced.policy = loss, TabularActor(loss, traced.explorer)
    with torch.inference_mode():
        expected = _fused(hysteretic, 400, compile=compile)
        got = _fused(traced, 400, compile=compile)
    assert expected[1] != 0.0
    assert torch.equal(traced.q_table.table, hysteretic.q_table.table)
    assert expected[:3] == got[:3] and torch.equal(expected[3], got[3])
    for x, y in zip(hysteretic.env.tensor_state(), traced.env.tensor_state(), strict=True):
        assert torch.equal(x, y)


# -- 2. against the plain-Python reference -----------------------------------------------------


@pytest.mark.parametrize(("cut", "trace"), VARIANTS)
@pytest.mark.parametrize("exact", [True, False])
def test_chain_is_the_reference(cut, trace, exact):
    loss = learner(lambda_=0.8, cut=cut, trace=trace, max_trace=6)
    reference = ReferenceQLambda(loss, exact)
    for td in chain_steps(400):
        reference.step(td)
        loss.update_(td)
    table = loss.q_table.table.detach()
    expected = reference.table(table.shape)
    if exact:
        assert torch.equal(table, expected)
    else:
        torch.testing.assert_close(table.double(), expected, rtol=1e-5, atol=1e-5)
    assert not torch.equal(table, random_table((3,), 2, 6, 2).table)


@pytest.mark.parametrize("cut", ["watkins", "peng", "naive"])
def test_a_reward_at_the_end_of_the_chain_propagates_back(cut):
    # Always right, from zeros: one episode brings +10 back to the first state, discounted by
    # gamma * lambda per step (and weighted by alpha); lambda = 0 moves the last state only.
    n = 6
    for lambda_ in (0.8, 0.0):
        loss = HystereticLambdaLoss(QTable(n, 2), alpha=0.5, beta=0.05, lambda_=lambda_, cut=cut)
        for s in range(n):
            end = s == n - 1
            loss.update_(
                TensorDict(
                    {
                        ("agents", "observation"): torch.tensor([s]),
                        ("agents", "action"): torch.tensor([1]),
                        ("next", "agents", "observation"): torch.tensor([0 if end else s + 1]),
                        ("next", "agents", "reward"): torch.tensor([[10.0 if end else 0.0]]),
                        ("next", "terminated"): torch.tensor([end]),
                        ("next", "done"): torch.tensor([end]),
                    },
                    [],
                )
            )
        decay = float(torch.tensor(0.9) * torch.tensor(lambda_))
        expected = torch.tensor([0.5 * 10 * decay ** (n - 1 - s) for s in range(n)])
        torch.testing.assert_close(loss.q_table.table.detach()[0, :, 1], expected)
        assert loss.trace_value.abs().sum() == 0  # the episode ended


@pytest.mark.parametrize(("cut", "trace"), [("watkins", "replacing"), ("peng", "accumulating")])
def test_pursuit_with_epsilon_greedy_is_the_reference(cut, trace):
    team = make_team(
        PursuitEnv,
        ["hysteretic_lambda", "q_lambda"],
        runs=2,
        alpha=0.3,
        beta=0.03,
        gamma=0.9,
        explorer=partial(EpsilonGreedy, 0.2),
        seed=3,
        device=torch.device("cpu"),
    )
    loss = HystereticLambdaLoss(
        team.q_table, alpha=team.loss.alpha, beta=team.loss.beta, cut=cut, trace=trace
    )
    team.loss, team.policy = loss, TabularActor(loss, team.explorer)
    exact, textbook = ReferenceQLambda(loss, True), ReferenceQLambda(loss, False)
    one_step = ReferenceQLambda(loss, True)
    one_step.k = 1  # a trace of the current entry only: one-step Q-learning
    greedy = []
    with torch.inference_mode():
        td = team.env.reset()
        for _ in range(300):
            before = team.q_table.values(td["agents", "observation"])
            td = team.step(td)
            action = td["agents", "action"]
            greedy.append(before.gather(-1, action.unsqueeze(-1)).squeeze(-1) >= before.amax(-1))
            for reference in (exact, textbook, one_step):
                reference.step(td)
            td = team.env.maybe_reset(team.env.step_mdp(td))
    greedy = torch.stack(greedy)
    assert not greedy.all() and greedy.float().mean() > 0.5  # both kinds of actions were taken
    table = loss.q_table.table.detach()
    assert torch.equal(table, exact.table(table.shape))
    torch.testing.assert_close(table.double(), textbook.table(table.shape), rtol=1e-5, atol=1e-5)
    assert not torch.equal(table, one_step.table(table.shape))  # the traces mattered


# -- 3. the loss path ---------------------------------------------------------------------------


@pytest.mark.parametrize(("cut", "trace"), VARIANTS)
def test_one_sgd_step_on_the_loss_is_the_fast_update(cut, trace):
    fast = learner(lambda_=0.8, cut=cut, trace=trace, max_trace=6)
    slow = learner(lambda_=0.8, cut=cut, trace=trace, max_trace=6)
    optim = torch.optim.SGD(slow.parameters(), lr=1.0)
    for td in chain_steps(200):
        optim.zero_grad()
        out = td.clone()
        slow(out)["loss"].backward()
        optim.step()
        errors = fast.update_(td.clone())
        assert torch.equal(out["td_error"], errors)
        assert errors.shape == (3, 2 * 6)
    for name, tensor in fast.learner_tensors().items():
        assert torch.equal(tensor, slow.learner_tensors()[name]), name
    assert fast.trace_value.count_nonzero() > 0


# -- 4. the fused loop --------------------------------------------------------------------------


def _variant(env, runs, **options):
    team = _team(env, "hysteretic_lambda", "epsilon_greedy", runs)
    if options:
        old = team.loss
        loss = HystereticLambdaLoss(team.q_table, alpha=old.alpha, beta=old.beta, **options)
        team.loss, team.policy = loss, TabularActor(loss, team.explorer)
    return team


FUSED = [
    ("pursuit", 3, {}),
    ("pursuit", 3, {"cut": "peng", "trace": "accumulating"}),
    ("pursuit", 3, {"cut": "naive", "max_trace": 3}),
    ("po_pursuit", 2, {}),
    ("ball_balancing", 3, {}),
    ("ball_balancing", 3, {"cut": "peng"}),
]


@pytest.mark.parametrize(("env", "runs", "options"), FUSED)
def test_fused_loop_is_team_step_bit_for_bit(env, runs, options):
    reference, fused = _variant(env, runs, **options), _variant(env, runs, **options)
    with torch.inference_mode():
        expected = _reference(reference, 400)
        got = _fused(fused, 400, blocks=2)
    assert expected[1] != 0.0
    if env == "ball_balancing":
        assert expected[2] > 0  # trials ended inside the run
    _assert_same(reference, fused, expected, got)
    assert fused.loss.trace_value.count_nonzero() > 0


@pytest.mark.parametrize(
    ("env", "runs", "options"),
    [("pursuit", 2, {}), ("po_pursuit", 2, {"cut": "peng"}), ("ball_balancing", 2, {})],
)
def test_compiled_loop_is_team_step(env, runs, options):
    reference, compiled = _variant(env, runs, **options), _variant(env, runs, **options)
    with torch.inference_mode():
        expected = _reference(reference, 300)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # a compile failure must not pass
            got = _fused(compiled, 300, compile=True)
    # The compiled exp of the ball balancing reward may differ in the last bit (test_fused).
    _assert_same(reference, compiled, expected, got, exact=env != "ball_balancing")


def test_traces_are_cut_at_truncation_but_the_target_bootstraps():
    # 1 s trials (34 steps): in 200 steps every run is truncated several times.
    short = partial(BallBalancingEnv, max_time=1.0)
    team = make_team(
        short,
        ["hysteretic_lambda"],
        runs=4,
        alpha=0.3,
        beta=0.03,
        gamma=0.9,
        explorer=partial(EpsilonGreedy, 0.1),
        seed=2,
        device=torch.device("cpu"),
    )
    loss = team.loss
    truncations = 0
    with torch.inference_mode():
        td = team.env.reset()
        for _ in range(200):
            td = team.step(td)
            ended = td["next", "done"].view(-1)
            truncated = ended & ~td["next", "terminated"].view(-1)
            truncations += int(truncated.sum())
            values = loss.trace_value.view(-1, 2 * loss.max_trace)
            assert values[ended].count_nonzero() == 0
            assert (values[~ended].count_nonzero(-1) > 0).all()
            td = team.env.maybe_reset(team.env.step_mdp(td))
    assert truncations > 0
    loss.reset_traces()
    assert loss.trace_value.count_nonzero() == 0
    # A truncated step bootstraps: the same transition moves Q(s, a) as if it had gone on.
    q = random_table((), 1, 3, 2)
    cut = HystereticLambdaLoss(q, alpha=0.5, beta=0.5, lambda_=0.8)
    td = chain_steps(1, batch=(), n_agents=1, n_states=3)[0]
    td["next", "done"] = torch.tensor([True])
    one_step = AsymmetricTDLoss(random_table((), 1, 3, 2), alpha=0.5, beta=0.5)
    assert torch.equal(cut.update_(td.clone())[..., :1], one_step.update_(td.clone()))
    assert torch.equal(q.table, one_step.q_table.table)
    assert cut.trace_value.count_nonzero() == 0


# -- 5. O(K) and the hyperparameters ------------------------------------------------------------


@pytest.mark.parametrize(("cut", "trace"), VARIANTS)
def test_a_step_writes_at_most_k_entries_per_agent_each_once(cut, trace):
    loss = learner(lambda_=0.9, cut=cut, trace=trace, max_trace=5)
    tensors = loss.learner_tensors()
    duplicates = 0
    for td in chain_steps(300):  # 6 states, back and forth: many revisits within K steps
        _, update = loss.td_step(tensors, loss.transition(td))
        index, value = update.add["table"]
        index, value = index.reshape(-1, 5), value.reshape(-1, 5)  # per agent
        table_of = index // (6 * 2)
        assert (table_of == torch.arange(6).unsqueeze(-1)).all()  # each agent's own table
        for row, increments in zip(index.tolist(), value.tolist(), strict=True):
            assert len(set(row)) <= loss.max_trace
            moved = [i for i, v in zip(row, increments, strict=True) if v != 0.0]
            assert len(moved) == len(set(moved))
            duplicates += len(row) - len(set(row))
        apply_update_(tensors, update)
        ring = loss.trace_index.view(-1, 5).tolist(), loss.trace_value.view(-1, 5).tolist()
        for slots, eligibilities in zip(*ring, strict=True):
            traced = [i for i, e in zip(slots, eligibilities, strict=True) if e != 0.0]
            assert len(traced) == len(set(traced))  # no entry counted twice
    assert duplicates > 0  # the ring held revisited entries
    assert loss.trace_index.shape == loss.trace_value.shape == (3, 2, 5)


def test_k_from_gamma_lambda_and_the_cutoff():
    assert learner(lambda_=0.8).max_trace == 22 == trace_length(0.9 * 0.8)
    for decay, cutoff in ((0.72, 1e-3), (0.5, 0.1), (0.99, 1e-4), (0.3, 0.3)):
        k = trace_length(decay, cutoff)
        assert decay**k < cutoff and (k == 1 or decay ** (k - 1) >= cutoff)
    assert learner(lambda_=0.0).max_trace == 1
    assert learner(lambda_=0.5, cutoff=0.1).max_trace == trace_length(0.45, 0.1)
    # Per-row lambda: K for the longest trace of the batch.
    assert learner(lambda_=torch.tensor([0.0, 0.5, 0.8]).view(3, 1)).max_trace == 22


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"lambda_": -0.1}, "lambda_ must lie in"),
        ({"lambda_": 1.5}, "lambda_ must lie in"),
        ({"lambda_": float("nan")}, "lambda_ must lie in"),
        ({"max_trace": 0}, "max_trace must be a positive integer"),
        ({"max_trace": 2.5}, "max_trace must be a positive integer"),
        ({"cutoff": 0.0}, "cutoff must be a number in"),
        ({"cutoff": 1.0}, "cutoff must be a number in"),
        ({"cut": "tree_backup"}, "cut must be one of"),
        ({"trace": "dutch"}, "trace must be one of"),
        ({"alpha": torch.tensor([0.1, 0.2])}, "alpha must not vary per agent"),
    ],
)
def test_bad_hyperparameters_are_refused_in_one_line(kwargs, match):
    q = QTable(4, 2, n_agents=2)
    with pytest.raises(ValueError, match=match) as err:
        HystereticLambdaLoss(q, **kwargs)
    assert "\n" not in str(err.value)


def test_a_replay_minibatch_is_refused():
    loss = HystereticLambdaLoss(random_table((), 2, 5, 3), alpha=0.1, beta=0.01)
    td = random_transitions(1, (), 2, 5, 3)[0]
    with pytest.raises(ValueError, match="traces follow one step of every table"):
        loss.update_(td.expand(8).clone())


def test_registry_entries():
    hysteretic, q_lambda = LEARNERS["hysteretic_lambda"], LEARNERS["q_lambda"]
    assert hysteretic.rates(0.3, 0.03) == {"alpha": 0.3, "beta": 0.03}
    assert q_lambda.rates(0.3, 0.03) == {"alpha": 0.3, "beta": 0.3}
    assert batches(["hysteretic", "hysteretic_lambda", "q_lambda"]) == [
        ["hysteretic"],
        ["hysteretic_lambda", "q_lambda"],
    ]
    team = _team("pursuit", "q_lambda", "epsilon_greedy")
    assert isinstance(team.loss, HystereticLambdaLoss)
    assert (team.loss.cut, team.loss.trace, team.loss.max_trace) == ("watkins", "replacing", 22)
    assert math.isclose(float(team.loss.lambda_), 0.8, rel_tol=1e-6)
    FusedTeamLoop(team)  # its rule is in td_step: the fused loop runs it
