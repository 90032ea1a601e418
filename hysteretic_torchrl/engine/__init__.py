"""The engine: tabular teams stepped fast, on any torch.

A team (:mod:`~hysteretic_torchrl.engine.teams`) batches learners in their env;
:class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop` steps it on plain tensors, eager or
compiled through the first path that runs here (:mod:`~hysteretic_torchrl.engine.compilers`:
native, ``torch.compile``, eager); :mod:`~hysteretic_torchrl.engine.split` and
:mod:`~hysteretic_torchrl.engine.balance` share the CPUs between teams and parts of a team;
:class:`~hysteretic_torchrl.engine.runner.Runner` runs blocks of steps with progress,
checkpoints and resume. Every use of torch's private modules lives in
:mod:`~hysteretic_torchrl.engine.private`, behind one function. The engine imports the
library's envs, modules and learners, never its experiments or output.
"""

from hysteretic_torchrl._lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "FusedTeamLoop": "fused",
        "Runner": "runner",
        "CheckpointError": "runner",
        "SplitTeamLoop": "split",
        "Team": "teams",
        "make_team": "teams",
        "make_teams": "teams",
    },
)
