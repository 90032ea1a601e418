"""Fig. 2: sum of rewards per trial in the collaborative ball balancing task, over 5000 trials.

The paper's protocol (Sec. V-A): each trial starts at (x, x') = (0.5, 0.1) and lasts until the
ball falls or 20 s pass; alpha = 0.9, beta = 0.1 (hysteretic), gamma = 0.9, epsilon-greedy with
epsilon = 0.1; 20 runs of 5000 successive trials, the tables kept from one trial to the next.
The figure plots the sum of rewards of each trial, averaged over the runs.

Trials end at different steps in different runs: every run resets on its own (as TorchRL's
``maybe_reset``) and the batch goes on until every run has played its trials. The three
independent learners run as one batch (learner, run), the centralized learner beside them; both
step through :class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop` (``Team.step`` on
plain tensors, bit for bit), driven by :class:`~hysteretic_torchrl.engine.runner.Runner`
(checkpoints every ``checkpoint_every`` batch steps; a rerun resumes).
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hysteretic_torchrl import clib
from hysteretic_torchrl.engine.runner import Runner
from hysteretic_torchrl.engine.teams import stochastic_game_teams
from hysteretic_torchrl.envs import BallBalancingEnv, TensorStep
from hysteretic_torchrl.experiments import paper
from hysteretic_torchrl.experiments.batching import batch_identity
from hysteretic_torchrl.experiments.common import (
    announce,
    config_dict,
    environment_info,
    learner_curves,
    progress_bar,
    protocol,
    resolve_device,
    torch_threads,
    write_curve_report,
)
from hysteretic_torchrl.experiments.configs import (
    CHECK_EVERY,
    FIG2_LEARNERS,
    FIG2_STEPS_PER_TRIAL,
    Fig2Config,
    should_compile,
)
from hysteretic_torchrl.objectives.learners import resolve
from hysteretic_torchrl.output.files import check_out

LEARNERS = FIG2_LEARNERS
PAPER_PROTOCOL, PAPER = paper.FIG2_PROTOCOL, paper.FIG2


def run(config: Fig2Config, on_block: Callable[[int], None] | None = None) -> dict:
    """Train every learner and return the sums of rewards per trial (see :func:`main`);
    ``on_block(blocks_done)`` is called after every block of 500 steps."""
    return run_batch([config], on_block)[0]


def run_batch(
    configs: Sequence[Fig2Config], on_block: Callable[[int], None] | None = None
) -> list[dict]:
    """:func:`run` for points that differ only in seed and rates, side by side in one batch
    (each point's report is the one :func:`run` gives it alone; the batch goes on until the
    slowest run of every point has played its trials)."""
    config = configs[0]
    device = resolve_device(config.device)
    make_env = partial(BallBalancingEnv, max_time=config.max_time, max_speed=config.max_speed)
    teams = stochastic_game_teams(make_env, config, device, configs)
    trials = config.trials
    results = {}
    for i, team in enumerate(teams):
        shape = team.q_table.batch_size
        # Sum of rewards of each trial, per point, team row and run, and the trials played.
        results[f"returns_{i}"] = torch.zeros(*shape, trials, device=device)
        results[f"played_{i}"] = torch.zeros(shape, dtype=torch.int64, device=device)
        results[f"carry_{i}"] = torch.zeros(shape, dtype=torch.float64, device=device)
    records = [
        _TrialReturns(
            results[f"returns_{i}"], results[f"played_{i}"], results[f"carry_{i}"], CHECK_EVERY
        )
        for i in range(len(teams))
    ]

    def slowest() -> int:
        return min(int(record.played.min()) for record in records)

    def step(i: int) -> None:
        runner.step(i, kept=records[i].kept)
        records[i].flush()

    with torch.inference_mode(), torch_threads(config.threads):
        runner = Runner(
            "fig2",
            batch_identity(configs),
            teams,
            results,
            block_steps=CHECK_EVERY,
            keeps=[_TrialReturns.keep] * len(teams),
            checkpoint_every=config.checkpoint_every // CHECK_EVERY,
            out=config.out,
            resume=config.resume,
            compile=should_compile(config.compile, config.trials * FIG2_STEPS_PER_TRIAL),
            parallel=config.parallel_teams,
            announce=announce,
            progress_bar=progress_bar,
        )
        wall = runner.run(
            lambda b: runner.each_team(step),
            lambda b: slowest() >= trials,
            progress=lambda b: slowest(),
            total=trials,
            desc="fig2 trials (slowest run)",
            show=config.progress,
            on_block=on_block,
        )

    reports = []
    for p, point in enumerate(configs):
        per_learner = {}
        for i, team in enumerate(teams):
            for row, name in enumerate(team.learners):
                sums = results[f"returns_{i}"][p, row, :, :trials]
                per_learner[name] = sums.cpu().numpy().astype(np.float64)
        reports.append(summarize(point, per_learner, runner, wall, device))
    return reports


# _TrialReturns.flush as one pass over the block (torch's ops make ~30 passes, each with its
# Python call): the same float64 sums and differences in the same order as the cumulative
# sums there, so the same numbers bit for bit. Per env e of a [steps, n_envs] block.


def _trial_sums_library() -> Any | None:
    """The C loop of :meth:`_TrialReturns.flush`; None where it cannot be built."""
    return clib.load(
        "trial_sums",
        clib.source("trial_sums.c"),
        {"trial_sums": ([ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64,
                         ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p],
                        None)},
    )  # fmt: skip


class _TrialReturns:
    """The sum of the team's reward (agent 0's) over each trial, written to
    ``returns[..., k]`` for the ``k``-th trial of every run (``k < trials``); ``played`` counts
    the trials that ended.

    The fused loop keeps every step's reward and end-of-trial flags of a block in
    :attr:`kept` (:meth:`keep`, inside its kernel); :meth:`flush` turns them into trial sums
    (cumulative sums, in float64, less the sum at the trial's start): in one C pass on CPU,
    else with a few vectorised torch ops, the same numbers.
    """

    def __init__(
        self, returns: torch.Tensor, played: torch.Tensor, carry: torch.Tensor, steps: int
    ) -> None:
        self.returns, self.played = returns, played
        self.trials = returns.shape[-1]
        # What the trial still going on at the start of the block has collected so far.
        self.carry = carry
        n_envs, device = played.numel(), played.device
        self.kept = (
            torch.zeros(steps, n_envs, device=device),
            torch.zeros(steps, n_envs, dtype=torch.bool, device=device),
        )

    @staticmethod
    def keep(out: TensorStep) -> tuple[torch.Tensor, torch.Tensor]:
        """What a step leaves for :meth:`flush`: agent 0's reward and the envs that ended."""
        return out.reward[:, 0], out.done

    def flush(self, steps: int | None = None) -> None:
        """Count the trials of the block kept (its first ``steps`` steps; None: all)."""
        reward, done = self.kept[0][:steps], self.kept[1][:steps]
        played, returns, carry = self.played, self.returns, self.carry
        dtypes = (torch.float32, torch.bool, torch.float32, torch.int64, torch.float64)
        plain = all(
            x.device.type == "cpu" and x.dtype == dtype and x.is_contiguous()
            for x, dtype in zip((reward, done, returns, played, carry), dtypes, strict=True)
        )
        library = _trial_sums_library() if plain else None
        if library is None:  # another device or dtype, or no C compiler
            self._flush_torch(reward, done)
            return
        library.trial_sums(
            reward.data_ptr(),
            done.data_ptr(),
            reward.shape[0],
            played.numel(),
            returns.data_ptr(),
            self.trials,
            played.data_ptr(),
            carry.data_ptr(),
        )

    def _flush_torch(self, reward: torch.Tensor, done: torch.Tensor) -> None:
        """:meth:`flush` in torch ops (the C loop's numbers, bit for bit: tested)."""
        shape = self.played.shape
        reward = reward.view(-1, *shape).double()  # [T, *shape]
        done = done.view(-1, *shape)
        total = reward.cumsum(0)  # the block's sum up to and including step t
        t = torch.arange(total.shape[0], device=total.device).view(-1, *[1] * len(shape))
        last_end = torch.where(done, t, -1).cummax(0).values  # the last trial end <= t
        start = torch.cat((torch.full_like(last_end[:1], -1), last_end[:-1]))
        # A trial that started in the block subtracts the block's sum at its start; the one
        # that started before adds what it had collected then.
        base = torch.where(start >= 0, total.gather(0, start.clamp(min=0)), -self.carry)
        trial_sum = total - base
        slot = done.cumsum(0) - 1 + self.played
        write = done & (slot < self.trials)
        env = write.nonzero()[:, 1:].unbind(-1)  # one host sync per block
        self.returns.index_put_((*env, slot[write]), trial_sum[write].to(self.returns.dtype))
        end = last_end[-1]
        carry = total[-1] - torch.where(
            end >= 0, total.gather(0, end.clamp(min=0).unsqueeze(0))[0], -self.carry
        )
        self.carry.copy_(carry)  # in place: the runner checkpoints these tensors
        self.played += done.sum(0)


def summarize(
    config: Fig2Config,
    per_learner: dict[str, np.ndarray],
    runner: Runner,
    wall: float,
    device: torch.device,
) -> dict:
    """Curves on the paper's axis (trials) and final values (the last 2% of the trials)."""
    x, last, results = learner_curves(
        {name: per_learner[name] for name in resolve(config.learners)},
        PAPER,
        config.points,
        0.02,
    )
    report = {
        "experiment": "fig2",
        "seed": config.seed,
        "runs": config.runs,
        "trials": config.trials,
        "x_trials": x.tolist(),
        "final_over_last_trials": last,
        "batch_steps": runner.blocks * CHECK_EVERY,
        "wall_time_s": runner.elapsed_s,
        "resumed_at_batch_step": runner.resumed_blocks * CHECK_EVERY,
        "config": config_dict(config),
        "environment": environment_info(device),
        "results": results,
    }
    report.update(protocol(report, PAPER_PROTOCOL))
    return report


def main(config: Fig2Config, on_block: Callable[[int], None] | None = None) -> dict:
    """Run Fig. 2 and write ``fig2.json``, the CSV curves and ``fig2.png`` to ``config.out``
    (beside the checkpoint ``fig2_checkpoint.pt``)."""
    check_out(config.out, "fig2", config)
    report = run(config, on_block)
    write_curve_report(
        report,
        Path(config.out),
        x_key="x_trials",
        paper=PAPER,
        title=f"Ball balancing, {report['runs']} runs (Fig. 2)",
        xlabel="trials",
        ylabel="sum of rewards per trial",
    )
    return report
