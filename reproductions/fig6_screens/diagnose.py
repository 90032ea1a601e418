"""Where the Fig. 6 learners stand after the early reward collapse (Q = 0): train 10 runs for
N steps, then play 2000 more and measure, per learner, the predators' mean torus (Manhattan)
distance to the prey, how many of them stand beside it, how often a predator is rewarded, and
how often it acts in an observation where some action already has a positive value.

    python reproductions/fig6_screens/diagnose.py [N ...]
"""

import sys

import torch

from hysteretic_torchrl.engine.fused import FusedTeamLoop
from hysteretic_torchrl.experiments import fig6

PLAY = 2000


def diagnose(train_steps: int) -> None:
    config = fig6.Fig6Config(runs=10, progress=False)
    team = fig6.make_teams(config, torch.device("cpu"))[0]
    env, q_table = team.env, team.q_table
    batch = q_table.batch_size

    def tally(out):
        cells = out.state[0]
        predators, prey = cells[:, : env.n_predators], cells[:, env.n_predators]
        offset = env.grid.signed_offset(env.grid.offset(prey.unsqueeze(-1), predators))
        distance = offset.abs().sum(-1).float()
        beside = (distance == 1).sum(-1)
        values = q_table.lookup(q_table.table.detach(), out.observation.view(*batch, -1))
        valued = (values.amax(-1) > 0).float().view(-1, env.n_predators).mean(-1)
        rewarded = (out.reward > 0).float().mean(-1)
        columns = [distance.mean(-1), *[(beside == k).float() for k in range(5)], rewarded, valued]
        return (torch.stack(columns, -1).view(*batch, -1).mean(1),)

    with torch.inference_mode():
        observation = env.reset()["agents", "observation"]
        if train_steps:
            observation = FusedTeamLoop(team, compile=True).run(observation, train_steps)
        sums = torch.zeros(batch[0], 8)
        # Eager: the tally reads the table, which a compiled graph would hold as a constant.
        FusedTeamLoop(team, tally=tally).run(observation, PLAY, totals=(sums,))
    sums = sums / PLAY
    for row, name in enumerate(fig6.LEARNERS):
        s = sums[row]
        print(
            f"after {train_steps:8d} steps, {name:14s} mean distance {s[0]:.2f}, "
            f"predators beside the prey 0/1/2/3/4: {' '.join(f'{v:.3f}' for v in s[1:6])}, "
            f"rewarded per predator-step {s[6]:.5f}, steps in valued observations {s[7]:.2f}"
        )


if __name__ == "__main__":
    torch.set_num_threads(1)
    for n in [int(a) for a in sys.argv[1:]] or [0, 300_000]:
        diagnose(n)
