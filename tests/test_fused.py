"""The fused loop against Team.step (+ step_mdp, + maybe_reset), bit for bit: every learner of
the registry x both explorers x every env with a step on plain tensors, eager and compiled."""

import warnings
from functools import partial

import pytest
import torch
from torch._inductor import config as inductor_config

from hysteretic_torchrl.engine.fused import UNROLL, FusedTeamLoop
from hysteretic_torchrl.engine.teams import make_team
from hysteretic_torchrl.envs import (
    BallBalancingEnv,
    MatrixGameEnv,
    MultiAgentEnv,
    PartiallyObservablePursuitEnv,
    PursuitEnv,
)
from hysteretic_torchrl.modules import BoltzmannExploration, EpsilonGreedy
from hysteretic_torchrl.objectives import AsymmetricTDLoss
from hysteretic_torchrl.objectives.learners import LEARNERS

ENVS = {
    "po_pursuit": PartiallyObservablePursuitEnv,
    # Both extra blocks of draws: everyone re-placed after a capture, predators after a collision.
    "po_pursuit_variant": partial(
        PartiallyObservablePursuitEnv, after_capture="all", collisions="penalized"
    ),
    "pursuit": PursuitEnv,
    "ball_balancing": BallBalancingEnv,
    "stochastic_climbing": partial(MatrixGameEnv.stochastic_climbing, max_plays=50),
}
EXPLORERS = {
    "epsilon_greedy": partial(EpsilonGreedy, 0.1),
    # A temperature that falls from random to greedy within the test's steps.
    "boltzmann": partial(BoltzmannExploration, 50.0, 0.98),
}


def _team(env, learner, explorer, runs=3):
    gamma = 0.0 if LEARNERS[learner].repeated_games_only else 0.9
    return make_team(
        ENVS[env],
        [learner],
        runs=runs,
        alpha=0.3,
        beta=0.03,
        gamma=gamma,
        explorer=EXPLORERS[explorer],
        seed=5,
        device=torch.device("cpu"),
    )


def _reference(team, steps):
    """Team.step, the TorchRL way; returns (captures, reward sum, trials ended, observation)."""
    captures, rewards, ended = 0, 0.0, 0
    td = team.env.reset()
    for _ in range(steps):
        td = team.step(td)
        nxt = td["next"]
        count = nxt.get("captures", None)
        captures += 0 if count is None else int(count.sum())
        rewards += float(nxt["agents", "reward"].sum())
        ended += int(nxt["done"].sum())
        td = team.env.maybe_reset(team.env.step_mdp(td))
    return captures, rewards, ended, td["agents", "observation"]


def _fused(team, steps, compile=False, blocks=1):
    """The fused loop with a per-step record (eager: the record runs in Python)."""
    totals = {"captures": 0, "rewards": 0.0, "ended": 0}

    def record(out):
        totals["captures"] += int(out.info["captures"].sum()) if "captures" in out.info else 0
        totals["rewards"] += float(out.reward.sum())
        totals["ended"] += 0 if out.done is None else int(out.done.sum())

    observation = team.env.reset()["agents", "observation"]
    loop = FusedTeamLoop(team, compile=compile)
    for _ in range(blocks):  # the loop goes on across calls of run
        observation = loop.run(observation, steps // blocks, record)
    return totals["captures"], totals["rewards"], totals["ended"], observation


def _counts(out):
    captures = out.info.get("captures", torch.zeros_like(out.reward[:, 0], dtype=torch.bool))
    done = torch.zeros_like(captures, dtype=torch.bool) if out.done is None else out.done
    return captures.long(), out.reward.sum(-1).double(), done.long()


def _fused_tallied(
    team, steps, compile=False, blocks=1, unroll=UNROLL, prefetch=False, build="auto"
):
    """The fused loop counting inside its step (its compiled kernel, with ``compile``):
    (captures, reward sum, trials ended, observation), as :func:`_fused`."""
    observation = team.env.reset()["agents", "observation"]
    n = team.env.batch_size.numel()
    totals = (torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.double))
    totals += (torch.zeros(n, dtype=torch.long),)
    loop = FusedTeamLoop(
        team, compile=compile, tally=_counts, unroll=unroll, prefetch=prefetch, build=build
    )
    for _ in range(blocks):
        observation = loop.run(observation, steps // blocks, totals=totals)
    captures, rewards, ended = totals
    return int(captures.sum()), float(rewards.sum()), int(ended.sum()), observation


def _assert_same(a, b, results_a, results_b, exact=True):
    assert results_a[0] == results_b[0] and results_a[2] == results_b[2]
    assert torch.equal(results_a[3], results_b[3])
    for x, y in zip(a.env.tensor_state(), b.env.tensor_state(), strict=True):
        assert torch.equal(x, y)
    tensors_a, tensors_b = a.loss.learner_tensors(), b.loss.learner_tensors()
    assert tensors_a.keys() == tensors_b.keys()
    for name in tensors_a:
        if exact:
            assert torch.equal(tensors_a[name], tensors_b[name]), name
        else:
            torch.testing.assert_close(tensors_a[name], tensors_b[name], rtol=1e-5, atol=1e-5)
    if exact:
        assert results_a[1] == results_b[1]
    else:
        assert results_a[1] == pytest.approx(results_b[1], rel=1e-6)
    for x, y in zip(a.explorer.explore_state(), b.explorer.explore_state(), strict=True):
        assert torch.equal(x, y)
    assert torch.equal(a.explorer.generator.get_state(), b.explorer.generator.get_state())
    assert torch.equal(a.env._generator.get_state(), b.env._generator.get_state())


CASES = [
    (env, learner, explorer)
    for env in ENVS
    for learner in LEARNERS
    for explorer in EXPLORERS
    if not (learner == "lauer_riedmiller" and explorer == "boltzmann")
    # The paper has no centralized PO pursuit: 16**4 x 5**4 values per run.
    and not (learner == "centralized" and env.startswith("po_pursuit"))
]


@pytest.mark.parametrize(("env", "learner", "explorer"), CASES)
def test_fused_loop_is_team_step_bit_for_bit(env, learner, explorer):
    reference, fused = _team(env, learner, explorer, 10), _team(env, learner, explorer, 10)
    with torch.inference_mode():
        # 410: not a multiple of the matrix game's 50 plays, so traces do not end empty.
        expected = _reference(reference, 410)
        got = _fused(fused, 410, blocks=2)
    assert expected[1] != 0.0  # the updates saw rewards
    if env in ("ball_balancing", "stochastic_climbing"):
        assert expected[2] > 0  # trials ended and were reset inside the run
    if env == "stochastic_climbing":  # rewards of both signs: every learner tensor moves
        before = _team(env, learner, explorer, 10).loss.learner_tensors()
        for name, tensor in fused.loss.learner_tensors().items():
            assert not torch.equal(tensor, before[name]), f"{name} never changed"
    _assert_same(reference, fused, expected, got)


# One compiled case per learner and explorer, over the envs: each compile takes seconds.
COMPILED = [
    ("po_pursuit", "hysteretic", "epsilon_greedy"),
    ("pursuit", "centralized", "epsilon_greedy"),
    ("ball_balancing", "distributed", "epsilon_greedy"),
    ("po_pursuit_variant", "lauer_riedmiller", "epsilon_greedy"),
    ("stochastic_climbing", "fmq", "boltzmann"),
    ("pursuit", "decentralized", "boltzmann"),
]


# The other builds than "auto" on the teams that use them: the matrix games' ("rows"), and
# every build on a Boltzmann team of 5 actions (scalar by default).
BUILDS = [
    ("stochastic_climbing", "hysteretic", "boltzmann", "rows"),
    ("pursuit", "hysteretic", "boltzmann", "rows"),
    ("pursuit", "hysteretic", "boltzmann", "vector"),
]


@pytest.mark.parametrize(
    ("env", "learner", "explorer", "build"),
    [
        # PO pursuit's variant compiles the largest graph: slow (`make test-slow`); PO
        # pursuit itself stays.
        pytest.param(*case, "auto", marks=pytest.mark.slow)
        if case[0] == "po_pursuit_variant"
        else (*case, "auto")
        for case in COMPILED
    ]
    + BUILDS,
)
def test_compiled_loop_is_the_eager_loop_bit_for_bit(env, learner, explorer, build):
    eager, compiled = _team(env, learner, explorer, 2), _team(env, learner, explorer, 2)
    with torch.inference_mode():
        # 300 steps in blocks of 150 (unrolled steps: test_unrolled_compiled_steps_...).
        expected = _fused_tallied(eager, 300, blocks=2)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # a compile failure must not pass
            got = _fused_tallied(compiled, 300, compile=True, blocks=2, build=build)
    assert expected[1] != 0.0
    # The compiled exp of the ball balancing reward may differ from eager's in the last bit:
    # the dynamics and the trials are the same, the values within float rounding.
    _assert_same(eager, compiled, expected, got, exact=env != "ball_balancing")


def test_an_unknown_build_is_refused():
    with pytest.raises(ValueError, match="build must be 'auto' or one of"):
        FusedTeamLoop(_team("pursuit", "hysteretic", "boltzmann"), compile=True, build="simd")


def test_each_build_compiles_with_its_options(monkeypatch):
    """The build's options reach Inductor (a build that lost them would still pass the
    bit-for-bit test above); "auto" is scalar C++ at 5 actions."""
    seen = {}
    compile = torch._inductor.compile

    def spy(graph, inputs):
        cpp = inductor_config.cpp
        seen[build] = (cpp.simdlen, inductor_config.pick_loop_orders, cpp.enable_loop_tail_vec)
        return compile(graph, inputs)

    monkeypatch.setattr(torch._inductor, "compile", spy)
    with torch.inference_mode():
        for build in ("auto", "scalar", "vector", "rows"):
            team = _team("pursuit", "hysteretic", "boltzmann")
            loop = FusedTeamLoop(team, compile=True, store=False, unroll=1, build=build)
            loop.run(team.env.reset()["agents", "observation"], 2)
    default = inductor_config.cpp.simdlen  # None: the CPU's widest ISA
    assert seen == {
        "auto": (1, True, True),
        "scalar": (1, True, True),
        "vector": (default, True, True),
        "rows": (default, False, False),
    }


def test_boltzmann_refuses_a_policy_table():
    with pytest.raises(TypeError, match="policy table"):
        _team("pursuit", "lauer_riedmiller", "boltzmann")


def test_a_learner_with_its_rule_outside_td_step_is_refused():
    class Custom(AsymmetricTDLoss):
        def update_(self, tensordict):
            return super().update_(tensordict)

    team = _team("pursuit", "hysteretic", "epsilon_greedy")
    team.loss = Custom(team.q_table, alpha=0.1, beta=0.01)
    with pytest.raises(TypeError, match="Custom overrides update_"):
        FusedTeamLoop(team)


def test_an_explorer_with_its_rule_outside_select_is_refused():
    class Custom(EpsilonGreedy):
        def forward(self, tensordict):
            return super().forward(tensordict)

    team = _team("pursuit", "hysteretic", "epsilon_greedy")
    team.explorer = Custom(0.1)
    with pytest.raises(TypeError, match="Custom overrides forward"):
        FusedTeamLoop(team)


def test_an_env_without_a_tensor_step_is_refused():
    class Plain(PursuitEnv):
        tensor_step = MultiAgentEnv.tensor_step

    team = _team("pursuit", "hysteretic", "epsilon_greedy")
    team.env = Plain(batch_size=(1, 3), seed=0)
    with pytest.raises(TypeError, match="Plain has no step on plain tensors"):
        FusedTeamLoop(team)


def test_fused_loop_with_argmax_ties_is_team_step():
    reference = _team("pursuit", "hysteretic", "epsilon_greedy")
    fused = _team("pursuit", "hysteretic", "epsilon_greedy")
    reference.explorer.random_tie_break = fused.explorer.random_tie_break = False
    with torch.inference_mode():
        expected = _reference(reference, 200)
        got = _fused(fused, 200)
    _assert_same(reference, fused, expected, got)


def test_a_failed_native_build_says_so_in_one_line_and_runs_torch_compile(monkeypatch, capfd):
    import torch._inductor

    def broken_compile(graph, inputs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch._inductor, "compile", broken_compile)
    eager = _team("pursuit", "centralized", "epsilon_greedy")
    fallback = _team("pursuit", "centralized", "epsilon_greedy")
    with torch.inference_mode():
        expected = _fused_tallied(eager, 100)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            got = _fused_tallied(fallback, 100, compile=True)
    _assert_same(eager, fallback, expected, got)
    (line,) = [
        x for x in capfd.readouterr().err.splitlines() if x.startswith("hysteretic_torchrl:")
    ]
    assert "native path unavailable (RuntimeError: no C++ compiler)" in line
    assert "run torch.compile" in line and "hysteretic-torchrl info" in line


@pytest.mark.parametrize("failure", ["raises", "disagrees"])
def test_when_every_compiled_path_fails_the_loop_runs_eager(monkeypatch, capfd, failure):
    # A kernel that raises at its first call, or writes what the eager steps do not, is
    # found out on copies before it touches the run: the results are eager's.
    from hysteretic_torchrl.engine import compilers

    def broken(self, args, calls):
        if failure == "raises":
            raise NameError("name 's26' is not defined")
        for x in args:
            if isinstance(x, torch.Tensor) and x.dtype.is_floating_point:
                x.add_(1.0)

    monkeypatch.setattr(compilers.GuardedBlock, "__call__", broken)
    monkeypatch.setenv(compilers.CHOICE_ENV, "torch.compile")
    eager = _team("pursuit", "hysteretic", "epsilon_greedy")
    fallback = _team("pursuit", "hysteretic", "epsilon_greedy")
    with torch.inference_mode():
        expected = _fused_tallied(eager, 100)
        got = _fused_tallied(fallback, 100, compile=True)
    _assert_same(eager, fallback, expected, got)
    (line,) = [
        x for x in capfd.readouterr().err.splitlines() if x.startswith("hysteretic_torchrl:")
    ]
    assert line.startswith("hysteretic_torchrl: torch.compile path unavailable (")
    assert ("NameError" in line) == (failure == "raises") and "run eager" in line


def test_the_torch_compile_path_gives_the_eager_results(monkeypatch):
    from hysteretic_torchrl.engine import compilers

    monkeypatch.setenv(compilers.CHOICE_ENV, "torch.compile")
    eager = _team("stochastic_climbing", "hysteretic", "boltzmann")
    public = _team("stochastic_climbing", "hysteretic", "boltzmann")
    with torch.inference_mode():
        expected = _fused_tallied(eager, 100)
        loop_got = _fused_tallied(public, 100, compile=True)
    _assert_same(eager, public, expected, loop_got)


@pytest.mark.slow  # nine torch.compile builds (`make test-slow`)
def test_many_guarded_blocks_in_one_process_each_compile_once():
    # torch.compile's cache is per code object, its recompiles limited: blocks of the same
    # function over other tensors (every loop's) get code objects of their own.
    from hysteretic_torchrl.engine import compilers

    def make(rate):
        def block(x):
            x.mul_(rate)

        return block

    blocks = [compilers.GuardedBlock(make(2.0 + i), {}) for i in range(10)]  # guarded values
    for i, block in enumerate(blocks):
        x = torch.ones(3)
        block([x], 2)
        assert torch.equal(x, torch.full((3,), (2.0 + i) ** 2))


def test_a_guarded_block_whose_options_this_torch_lacks_compiles_without_them():
    from hysteretic_torchrl.engine import compilers

    def block(x):
        x.add_(1.0)

    guarded = compilers.GuardedBlock(block, {"cpp.no_such_option": 1})
    x = torch.zeros(2)
    guarded([x], 3)
    assert torch.equal(x, torch.full((2,), 3.0))


def test_many_compiled_loops_in_one_process(monkeypatch):
    # Each loop traces its own graph: no shared cache, no recompile limit.
    from hysteretic_torchrl.engine import compilers

    teams = [_team("pursuit", "hysteretic", "epsilon_greedy", runs=2) for _ in range(10)]
    with torch.inference_mode():
        for team in teams:
            observation = team.env.reset()["agents", "observation"]
            with warnings.catch_warnings():
                warnings.simplefilter("error", RuntimeWarning)
                loop = FusedTeamLoop(team, compile=True)
                loop.run(observation, 8)
                assert loop._kernels and compilers.path() == "native"  # no path failed
                loop.run(observation, 8)


@pytest.mark.parametrize("compile", [False, True])
def test_tally_totals_are_the_recorded_sums(compile):
    def tally(out):
        return out.info["captures"].view(1, 10), out.reward.sum(-1).view(1, 10)

    def totals_of(use_tally):
        team = _team("po_pursuit", "hysteretic", "epsilon_greedy", runs=10)
        captures = torch.zeros(1, 10, 2, dtype=torch.int32)[..., 1]  # strided, as in fig6
        rewards = torch.zeros(1, 10)
        loop = FusedTeamLoop(team, compile=compile, tally=tally if use_tally else None)
        observation = team.env.reset()["agents", "observation"]
        with torch.inference_mode():
            for _ in range(3):  # totals go on across calls of run
                if use_tally:
                    observation = loop.run(observation, 200, totals=(captures, rewards))
                else:

                    def record(out):
                        captures.add_(tally(out)[0])
                        rewards.add_(tally(out)[1])

                    observation = loop.run(observation, 200, record)
        return captures, rewards, observation

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a compile failure must not pass
        tallied, recorded = totals_of(True), totals_of(False)
    for a, b in zip(tallied, recorded, strict=True):
        assert torch.equal(a, b)
    assert tallied[1].sum() > 0  # something was counted


def test_totals_exactly_with_a_tally_kept_exactly_with_a_keep():
    team = _team("pursuit", "hysteretic", "epsilon_greedy")
    observation = team.env.reset()["agents", "observation"]
    with pytest.raises(ValueError, match="totals"):
        FusedTeamLoop(team).run(observation, 1, totals=(torch.zeros(1, 3),))
    loop = FusedTeamLoop(team, tally=lambda out: (out.reward.sum(-1),))
    with pytest.raises(ValueError, match="totals"):
        loop.run(observation, 1)
    with pytest.raises(ValueError, match="kept"):
        FusedTeamLoop(team).run(observation, 2, kept=(torch.zeros(2, 3),))
    loop = FusedTeamLoop(team, keep=lambda out: (out.reward[:, 0],))
    with pytest.raises(ValueError, match="one row per step"):
        loop.run(observation, 2, kept=(torch.zeros(3, 3),))
    with pytest.raises(ValueError, match="unroll"):
        FusedTeamLoop(team, unroll=0)


@pytest.mark.slow  # unrolled blocks are not the default (UNROLL = 1): `make test-slow`
def test_unrolled_compiled_steps_are_the_eager_steps():
    # Blocks of 500 steps: unroll 4 runs 125 calls of four steps, unroll 3 falls back to one
    # step a call (gcd); every way gives the eager loop's tables, states and counts.
    teams = [_team("pursuit", "hysteretic", "epsilon_greedy", runs=10) for _ in range(3)]
    with torch.inference_mode():
        expected = _fused_tallied(teams[0], 1000, blocks=2)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            got = [
                _fused_tallied(team, 1000, compile=True, blocks=2, unroll=unroll)
                for team, unroll in zip(teams[1:], (4, 3), strict=True)
            ]
    assert expected[1] != 0.0  # rewards were counted
    for team, result in zip(teams[1:], got, strict=True):
        _assert_same(teams[0], team, expected, result)


@pytest.mark.parametrize("compile", [False, True])
def test_kept_values_are_every_steps_values(compile):
    def keep(out):
        return out.reward[:, 0], out.done

    recorded, kept = _team("ball_balancing", "hysteretic", "epsilon_greedy"), None
    team = _team("ball_balancing", "hysteretic", "epsilon_greedy")
    rewards, dones = [], []
    with torch.inference_mode():
        observation = recorded.env.reset()["agents", "observation"]
        loop = FusedTeamLoop(recorded)
        for _ in range(2):

            def record(out):
                rewards.append(out.reward[:, 0].clone())
                dones.append(out.done.clone())

            observation = loop.run(observation, 100, record)
        observation = team.env.reset()["agents", "observation"]
        loop = FusedTeamLoop(team, compile=compile, keep=keep)
        kept = []
        for _ in range(2):
            buffers = (torch.zeros(100, 3), torch.zeros(100, 3, dtype=torch.bool))
            observation = loop.run(observation, 100, kept=buffers)
            kept.append(buffers)
    assert torch.cat([k[1] for k in kept]).any()  # trials ended inside the run
    # The compiled exp of the reward may differ in the last bit (see the compiled test).
    torch.testing.assert_close(torch.cat([k[0] for k in kept]), torch.stack(rewards))
    assert torch.equal(torch.cat([k[1] for k in kept]), torch.stack(dones))


def test_loops_of_one_graph_share_its_kernel_and_buffers():
    # Same shapes, same graph: Inductor loads one module, whose scratch buffers the loops
    # share one after the other; each still gives the eager loop's results.
    eager = _team("pursuit", "centralized", "epsilon_greedy", runs=2)
    compiled = [_team("pursuit", "centralized", "epsilon_greedy", runs=2) for _ in range(2)]
    with torch.inference_mode():
        expected = _fused_tallied(eager, 200, blocks=2)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            observations = [t.env.reset()["agents", "observation"] for t in compiled]
            loops = [FusedTeamLoop(t, compile=True, tally=_counts) for t in compiled]
            totals = [
                tuple(torch.zeros(2, dtype=d) for d in (torch.long, torch.double, torch.long))
                for _ in compiled
            ]
            for _ in range(2):  # interleaved: each call finds the other's buffers
                for i, loop in enumerate(loops):
                    observations[i] = loop.run(observations[i], 100, totals=totals[i])
    for team, total, observation in zip(compiled, totals, observations, strict=True):
        got = (int(total[0].sum()), float(total[1].sum()), int(total[2].sum()), observation)
        _assert_same(eager, team, expected, got)


def test_compiled_blocks_replay_their_c_calls_bit_for_bit():
    # A pursuit block's wrapper only allocates and calls C++: after its first call in a block,
    # the calls are replayed from C. Called from Python instead, or eager, the same results.
    teams = [_team("pursuit", "hysteretic", "epsilon_greedy") for _ in range(3)]
    with torch.inference_mode():
        expected = _fused_tallied(teams[0], 400, blocks=2)
        native = _fused_tallied(teams[1], 400, compile=True, blocks=2)
        loop = FusedTeamLoop(teams[2], compile=True, tally=_counts, store=False)  # Inductor's
        observation = teams[2].env.reset()["agents", "observation"]
        n = teams[2].env.batch_size.numel()
        totals = tuple(torch.zeros(n, dtype=d) for d in (torch.long, torch.double, torch.long))
        observation = loop.run(observation, 4, totals=totals)
        (kernel,) = loop._kernels.values()
        assert kernel.recorders, "the pursuit block should replay from C"
        kernel.recorders = None  # every call from Python
        observation = loop.run(observation, 196, totals=totals)
        observation = loop.run(observation, 200, totals=totals)
    python = (int(totals[0].sum()), float(totals[1].sum()), int(totals[2].sum()), observation)
    _assert_same(teams[0], teams[1], expected, native)
    _assert_same(teams[0], teams[2], expected, python)


def test_loops_of_one_graph_in_two_threads_at_once():
    # Two threads step two loops of one graph at the same time: built one at a time, one
    # kernel module, a pool of buffers per thread, the GIL released in the replayed calls;
    # each gives the eager results.
    import threading

    eager = _team("pursuit", "centralized", "epsilon_greedy", runs=2)
    compiled = [_team("pursuit", "centralized", "epsilon_greedy", runs=2) for _ in range(2)]
    with torch.inference_mode():
        expected = _fused_tallied(eager, 2000, blocks=4)
    got, errors = [None, None], []

    def work(i):
        try:
            with torch.inference_mode():
                got[i] = _fused_tallied(compiled[i], 2000, compile=True, blocks=4)
        except Exception as error:  # reported below, not lost in the thread
            errors.append(error)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors, errors
    for team, result in zip(compiled, got, strict=True):
        _assert_same(eager, team, expected, result)


def test_a_replayed_call_that_throws_raises_and_stops():
    # A C++ kernel that throws like a failed bounds check on its fourth call: the replay
    # stops there and raises in Python (instead of taking the process down).
    from torch._inductor.codecache import CppCodeCache

    from hysteretic_torchrl.engine.private.native import _Recorder, _replay

    library = CppCodeCache.load(
        "#include <cstdint>\n#include <stdexcept>\n"
        'extern "C" void kernel(int64_t* count, int64_t limit) {\n'
        '    if (++*count > limit) throw std::runtime_error("index out of bounds: test");\n'
        "}\n"
    )
    count = torch.zeros(1, dtype=torch.long)
    replay = _replay([(_Recorder(print, library._name), (count, 3))], 1, (count, 3))
    replay(2)
    assert int(count) == 2
    with pytest.raises(RuntimeError, match="index out of bounds: test"):
        replay(5)
    assert int(count) == 4


@pytest.mark.parametrize(
    ("env", "learner", "explorer"),
    [
        ("pursuit", "hysteretic", "epsilon_greedy"),
        # The explorer's draws and the env's (the prey's moves).
        ("po_pursuit", "distributed", "boltzmann"),
    ],
)
def test_draws_made_a_chunk_ahead_are_the_draws_made_at_once(env, learner, explorer, monkeypatch):
    # Once a block runs natively, its draws are made chunk by chunk in a helper thread while
    # the kernel steps: the same draws in the same order, so the same results bit for bit.
    teams = [_team(env, learner, explorer) for _ in range(2)]
    ahead = []
    fill = FusedTeamLoop._fill
    monkeypatch.setattr(FusedTeamLoop, "_fill", lambda self, *a: ahead.append(1) or fill(self, *a))
    with torch.inference_mode():
        expected = _fused_tallied(teams[0], 1200, compile=True, blocks=3)
        assert not ahead
        got = _fused_tallied(teams[1], 1200, compile=True, blocks=3, prefetch=True)
    assert ahead, "the native loop should make its draws ahead"
    _assert_same(teams[0], teams[1], expected, got)


def test_a_block_called_on_other_tensors_of_its_layout_replays_without_python(monkeypatch):
    # Called again on the tensors its replay was recorded on (a block's next chunk), or on
    # other tensors of the same layouts (the next block's draws and carry), a compiled block
    # replays from C, its pointers moved into the new tensors: the same bits as on the old.
    from hysteretic_torchrl.engine.private.native import CompiledBlock

    team = _team("pursuit", "hysteretic", "epsilon_greedy")
    seen, python = [], []
    call = CompiledBlock.__call__
    monkeypatch.setattr(
        CompiledBlock, "__call__", lambda self, a, n: seen.append(a) or call(self, a, n)
    )
    with torch.inference_mode():
        loop = FusedTeamLoop(team, compile=True, prefetch=False, store=False)  # Inductor's
        observation = loop.run(team.env.reset()["agents", "observation"], 8)
        (kernel,) = loop._kernels.values()
        assert kernel.recorders
        python_call = kernel._call
        kernel._call = lambda args: python.append(1) or python_call(args)
        loop.run(observation, 8)
        assert not python  # new draws and carry, the same layouts: replayed
        leaves = seen[-1]
        tensors = [x for x in leaves if isinstance(x, torch.Tensor)]
        (t,) = [x for x in tensors if x.ndim == 0 and x.dtype == torch.int64]  # the step
        t.zero_()
        copies = [x.clone() if isinstance(x, torch.Tensor) else x for x in leaves]
        kernel(leaves, 2)
        kernel(copies, 2)  # the tables too: every pointer moved
        assert not python
        for a, b in zip(leaves, copies, strict=True):
            if isinstance(a, torch.Tensor):
                assert torch.equal(a, b)


def _counting_kernel():
    from torch._inductor.codecache import CppCodeCache

    from hysteretic_torchrl.engine.private.native import _Recorder

    library = CppCodeCache.load(
        '#include <cstdint>\nextern "C" void kernel(int64_t* count, int64_t step) {\n'
        "    *count += step;\n}\n"
    )
    return _Recorder(print, library._name)


def test_a_replay_moves_to_tensors_of_its_layout_only():
    from hysteretic_torchrl.engine.private.native import _replay

    recorder = _counting_kernel()
    a, b = torch.zeros(1, dtype=torch.long), torch.zeros(1, dtype=torch.long)
    replay = _replay([(recorder, (a, 3))], 1, (a, 3))
    assert replay.moved_to((a, 3))
    replay(2)
    assert replay.moved_to((b, 3))
    replay(1)
    assert (int(a), int(b)) == (6, 3)
    assert not replay.moved_to((torch.zeros(2, dtype=torch.long), 3))  # another shape
    assert not replay.moved_to((b, 4))  # another value
    # A pointer into two of the block's tensors (a view of another): only those tensors.
    view = _replay([(recorder, (a, 1))], 1, (a, a[:1], 1))
    assert view.moved_to((a, a[:1], 1))
    assert not view.moved_to((b, b[:1], 1))


def test_own_draws_are_block_draws_in_the_same_tensors():
    # The loop draws each block into the tensors of the block before (no fresh pages): the
    # same numbers as fresh draws, from the same generators.
    teams = [_team("po_pursuit", "lenient", "boltzmann") for _ in range(2)]
    with torch.inference_mode():
        own, fresh = FusedTeamLoop(teams[0]), FusedTeamLoop(teams[1])
        pointers = None
        for _ in range(3):
            mine, theirs = own.own_draws(50), fresh.block_draws(50)
            assert all(x is not None for x in mine)  # the explorer's, env's, learner's
            pointers = pointers or [x.data_ptr() for x in mine]
            assert [x.data_ptr() for x in mine] == pointers
            for a, b in zip(mine, theirs, strict=True):
                assert torch.equal(a, b)


def _blocks(cache):
    return cache / "hysteretic_torchrl" / "blocks"


def test_a_stored_block_replays_without_inductor(monkeypatch, tmp_path):
    # A compiled block's calls are kept on disk with its kernels; a later loop that traces
    # the same graph replays them from there, without Inductor: the eager results bit for bit.
    from hysteretic_torchrl.engine.private import block_store

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    teams = [_team("po_pursuit", "hysteretic", "boltzmann") for _ in range(3)]
    with torch.inference_mode():
        expected = _fused_tallied(teams[0], 400, blocks=2)
        first = _fused_tallied(teams[1], 400, compile=True, blocks=2)
        (record,) = _blocks(tmp_path).glob("*.pt")

        def refuse(*args, **kwargs):
            raise AssertionError("Inductor called for a stored block")

        monkeypatch.setattr(torch._inductor, "compile", refuse)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # a failed compile runs eager
            again = _fused_tallied(teams[2], 400, compile=True, blocks=2)
    _assert_same(teams[0], teams[1], expected, first)
    _assert_same(teams[0], teams[2], expected, again)
    calls = block_store.load(record.stem)
    with pytest.raises(ValueError, match="other layouts"):
        calls.bind([torch.zeros(3)])


def test_a_stored_block_loads_in_another_process(monkeypatch, tmp_path):
    # The stored kernels are loaded by a fresh process, which never compiles: the same bits.
    import subprocess
    import sys
    from pathlib import Path

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    script = """
import sys, torch
import tests.test_fused as t
if sys.argv[1] == "stored":
    def refuse(*args, **kwargs):
        raise AssertionError("Inductor called for a stored block")
    torch._inductor.compile = refuse
torch.set_num_threads(1)
with torch.inference_mode():
    team = t._team("pursuit", "distributed", "epsilon_greedy")
    captures, rewards, ended, observation = t._fused_tallied(team, 200, compile=True, blocks=2)
    print(captures, rewards.hex(), ended, observation.flatten().tolist(),
          [x.sum().item() for x in team.loss.learner_tensors().values()])
"""
    outs = []
    for mode in ("compile", "stored"):
        done = subprocess.run(
            [sys.executable, "-W", "error::RuntimeWarning", "-c", script, mode],
            capture_output=True,
            text=True,
            timeout=600,
            cwd=Path(__file__).parents[1],
        )
        assert done.returncode == 0, done.stderr[-2000:]
        outs.append(done.stdout)
    assert list(_blocks(tmp_path).glob("*.pt"))
    assert outs[0] == outs[1]


def test_a_damaged_stored_block_is_compiled_again(monkeypatch, tmp_path):
    # Its libraries gone, or its record unreadable: the block compiles again, same results.
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    teams = [_team("pursuit", "hysteretic", "boltzmann") for _ in range(4)]
    compile, compiled = torch._inductor.compile, []
    monkeypatch.setattr(
        torch._inductor, "compile", lambda *a, **k: compiled.append(1) or compile(*a, **k)
    )
    with torch.inference_mode():
        expected = _fused_tallied(teams[0], 200, blocks=2)
        _fused_tallied(teams[1], 200, compile=True, blocks=2)
        for library in _blocks(tmp_path).glob("*.so"):
            library.unlink()
        gone = _fused_tallied(teams[2], 200, compile=True, blocks=2)
        (record,) = _blocks(tmp_path).glob("*.pt")
        record.write_bytes(b"not a record")
        unreadable = _fused_tallied(teams[3], 200, compile=True, blocks=2)
    assert len(compiled) == 3
    _assert_same(teams[0], teams[2], expected, gone)
    _assert_same(teams[0], teams[3], expected, unreadable)


def test_loops_whose_rates_differ_share_one_compiled_block(monkeypatch, tmp_path):
    # The rates (and the env's tables) are the kernel's arguments, not constants of its
    # code: another sweep point's team traces to the same graph and replays the stored block,
    # with its own rates: its eager results bit for bit.
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))

    def team(alpha, beta):
        return make_team(
            ENVS["pursuit"],
            ["hysteretic"],
            runs=3,
            alpha=alpha,
            beta=beta,
            gamma=0.9,
            explorer=EXPLORERS["epsilon_greedy"],
            seed=5,
            device=torch.device("cpu"),
        )

    compile, compiled = torch._inductor.compile, []
    monkeypatch.setattr(
        torch._inductor, "compile", lambda *a, **k: compiled.append(1) or compile(*a, **k)
    )
    teams = [team(0.3, 0.03), team(0.5, 0.1), team(0.5, 0.1)]
    with torch.inference_mode():
        _fused_tallied(teams[0], 200, compile=True, blocks=2)
        expected = _fused_tallied(teams[1], 200, blocks=2)
        other = _fused_tallied(teams[2], 200, compile=True, blocks=2)
    assert len(compiled) == 1
    _assert_same(teams[1], teams[2], expected, other)
    a, b = teams[0].loss.learner_tensors(), teams[2].loss.learner_tensors()
    assert any(not torch.equal(a[name], b[name]) for name in a)  # the rates did differ


def test_the_stored_name_is_the_graph_its_constants_layouts_and_options():
    from torch.fx.experimental.proxy_tensor import make_fx

    from hysteretic_torchrl.engine.private.block_store import key

    def graph(constant):
        return make_fx(lambda x: x + constant)(torch.zeros(3))

    x = torch.zeros(3)
    same = key(graph(torch.ones(3)), [x], {}), key(graph(torch.ones(3)), [x.clone()], {})
    others = [
        key(graph(torch.full((3,), 2.0)), [x], {}),  # another constant
        key(graph(torch.ones(3)), [torch.zeros(3, dtype=torch.float64)], {}),  # dtype
        key(graph(torch.ones(3)), [torch.zeros(6)[::2]], {}),  # strides
        key(graph(torch.ones(3)), [x], {"cpp.simdlen": 1}),  # options
        key(make_fx(lambda x: x * torch.ones(3))(x), [x], {}),  # code
    ]
    assert same[0] == same[1]
    assert len({same[0], *others}) == len(others) + 1


def test_a_loop_told_not_to_store_leaves_no_block(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    team = _team("pursuit", "hysteretic", "epsilon_greedy")
    with torch.inference_mode():
        loop = FusedTeamLoop(team, compile=True, store=False)
        loop.run(team.env.reset()["agents", "observation"], 200)
        assert loop.native
    assert not list(_blocks(tmp_path).glob("*.pt"))
