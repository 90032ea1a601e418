"""What each choice of the compiled block costs per step: steps unrolled per call, the C++
build (``FusedTeamLoop``'s ``build``: scalar, vector, rows, and the two options that make up
"rows" one at a time), the kernel's calls replayed from C or made from Python, the wrapper's
buffers made once or at every call, the draws made a chunk ahead in a helper thread or at once,
the team's learner rows stepped in two parts side by side (``SplitTeamLoop``, teams of several
rows).

For the teams of fig4 (its independent learners' batch and its centralized learner), fig6 and
fig2 (its two teams), 20 runs each, and one game of Table II's team (3000 trials, a part as
the command steps it, in blocks of 100 plays), each variant is a
:class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop` of its own team, compiled and
warmed with one block; then every round times one block of each variant in turn (interleaved,
since this machine's speed drifts by tens of percent within minutes), and we print the
medians of ``--rounds`` rounds in us per step of the batch, with one torch thread. The
counts are compared at the end: the same in every variant, but for fig2's where a build
leaves the reward's ``exp`` to scalar tails (libm's, not eager's Sleef: the last bit differs,
and the trials with it). The compiles are not timed here (``reference_ratio.py`` times whole
commands, compiles included).

    python benchmarks/fused_block_cost.py [--teams fig4 fig6 fig2 table2] [--rounds 7]
        [--variants NAME ...] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from functools import partial

import torch
from torch._inductor import config as inductor_config

import hysteretic_torchrl.engine.fused as fused
from hysteretic_torchrl.engine.split import SplitTeamLoop
from hysteretic_torchrl.engine.teams import stochastic_game_teams
from hysteretic_torchrl.envs import BallBalancingEnv
from hysteretic_torchrl.experiments import fig4, fig6, table2
from hysteretic_torchrl.experiments.configs import Fig2Config, Fig4Config, Fig6Config, Table2Config

# The runner's block of each experiment (Table II's: matrix.play's block of plays).
BLOCK = {"fig4": 1000, "fig6": 1000, "fig2": 500, "table2": 100}
# Inductor's options beside a build's, to take the "rows" build apart: its loops in the
# buffers' order (not reordered after the inputs' strides), and short loops scalar.
NATURAL_ORDER = {"pick_loop_orders": False}
SCALAR_TAILS = {"cpp.enable_loop_tail_vec": False}
VARIANTS = {
    # name: (unroll, build (FusedTeamLoop's), pooled buffers, calls replayed from C where
    # the wrapper allows, draws made ahead, parts side by side (0: the whole team's loop),
    # Inductor's options beside the build's)
    "unroll 1": (1, "auto", True, True, False, 0, {}),
    "unroll 4 (default)": (4, "auto", True, True, False, 0, {}),
    "unroll 4, draws made ahead": (4, "auto", True, True, True, 0, {}),
    "unroll 4, rows in 2 parts side by side": (4, "auto", True, True, False, 2, {}),
    "unroll 4, calls from Python": (4, "auto", True, False, False, 0, {}),
    "unroll 4, from Python, buffers per call": (4, "auto", False, False, False, 0, {}),
    "unroll 4, vector C++": (4, "vector", True, True, False, 0, {}),
    "unroll 4, scalar C++": (4, "scalar", True, True, False, 0, {}),
    "unroll 4, vector, scalar tails": (4, "vector", True, True, False, 0, SCALAR_TAILS),
    "unroll 4, vector, natural order": (4, "vector", True, True, False, 0, NATURAL_ORDER),
    "unroll 4, scalar, natural order": (4, "scalar", True, True, False, 0, NATURAL_ORDER),
    "unroll 4, rows build": (4, "rows", True, True, False, 0, {}),
    "unroll 20 (20 steps a graph)": (20, "auto", True, True, False, 0, {}),
    "unroll 1, rows build": (1, "rows", True, True, False, 0, {}),
}


def make_teams(experiment: str):
    """The experiment's teams, with its default config and 20 runs."""
    device = torch.device("cpu")
    if experiment == "fig4":
        return fig4.make_teams(Fig4Config(runs=20), device)
    if experiment == "fig6":
        return fig6.make_teams(Fig6Config(runs=20), device)
    if experiment == "table2":  # one game's part, as the command steps it on each core
        return [table2.make_teams(Table2Config(), device)[0].rows(0, 1)]
    config = Fig2Config(runs=20)
    make_env = partial(BallBalancingEnv, max_time=config.max_time, max_speed=config.max_speed)
    return stochastic_game_teams(make_env, config, device)


def counts(out):
    return (out.reward.sum(-1).double(),)


def build(experiment: str, index: int, variant: str):
    """[loop, observation, totals, team] of the variant (None: it does not apply)."""
    unroll, build, pooled, replayed, ahead, parts, options = VARIANTS[variant]
    team = make_teams(experiment)[index]
    if parts and team.rows is None:
        return None
    # Inductor's blocks, not stored ones: a variant called from Python needs its wrapper (and
    # the store's name does not hold the options patched here).
    kwargs = dict(compile=True, tally=counts, unroll=unroll, store=False, build=build)
    if parts:
        loop = SplitTeamLoop(team, parts, **kwargs)
    else:
        loop = fused.FusedTeamLoop(team, prefetch=ahead, **kwargs)
    observation = team.env.reset()["agents", "observation"]
    total = (torch.zeros(team.q_table.batch_size, dtype=torch.double),)
    with inductor_config.patch(options):  # the loop compiles in its first block
        observation = loop.run(observation, BLOCK[experiment], totals=total)
    for inner in loop.loops if parts else [loop]:
        for block in inner._kernels.values():  # the timed blocks
            if not replayed:
                block.recorders = None
            if not pooled:
                block.pool = None
    return [loop, observation, total, team]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teams", nargs="+", default=["fig4", "fig6", "fig2", "table2"])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = {}
    with torch.inference_mode():
        for experiment in args.teams:
            for index, team in enumerate(make_teams(experiment)):
                label = f"{experiment} team {index} ({', '.join(team.learners)})"
                names = dict.fromkeys(["unroll 1", *args.variants])  # the counts compared with
                loops = {v: build(experiment, index, v) for v in names}
                loops = {v: state for v, state in loops.items() if state is not None}
                times = {v: [] for v in loops}
                steps = BLOCK[experiment]
                for _ in range(args.rounds):
                    for v, state in loops.items():
                        start = time.perf_counter()
                        state[1] = state[0].run(state[1], steps, totals=state[2])
                        times[v].append((time.perf_counter() - start) / steps * 1e6)
                same = all(
                    torch.equal(state[2][0], loops["unroll 1"][2][0]) for state in loops.values()
                )
                results[label] = {v: statistics.median(t) for v, t in times.items()}
                print(f"{label}, us per step of the batch (median of {args.rounds}):")
                for v, t in results[label].items():
                    print(f"  {v:40s} {t:7.1f}")
                print(f"  same counts in every variant: {same}", flush=True)
                for state in loops.values():
                    if isinstance(state[0], SplitTeamLoop):
                        state[0].close()
                del loops
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
