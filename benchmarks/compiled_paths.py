"""Torch's own mechanisms against the engine's hand-written ones, on the teams of Table II, fig4
and fig6: what a step costs through each compiled path, and what a run's start costs.

Steps (in one process, one torch thread): a :class:`~hysteretic_torchrl.engine.fused.FusedTeamLoop`
per path, each warmed with one block, then ``--rounds`` rounds timing one block of each in
turn (interleaved: this machine's speed drifts); medians in us per step of the batch.

- ``eager``: the steps one by one (the reference);
- ``native``: the engine's path (one Inductor kernel, its C calls replayed without Python);
- ``torch.compile``: torch's public compiler over the same block (its guards at every call);
- ``aoti``: AOTInductor, ``torch.export`` + ``torch._inductor.aoti_compile_and_package`` and
  ``aoti_load_package``, called once per call of the block.

Start (``--start``; each a fresh process after a priming one, so that every cache is warm):
the seconds from the loop's creation to the end of its first block, through

- ``native``: the block store's kept calls (no Inductor);
- ``torch.compile``: Inductor's own FX graph cache, warm;
- ``torch.compile + artifacts``: a fresh Inductor cache folder filled by
  ``torch.compiler.load_cache_artifacts`` from the priming process's
  ``save_cache_artifacts`` (the portable way to carry compiled kernels to another machine);
- ``aoti``: the priming process's ``.pt2`` package, loaded.

The counts of each path are compared with eager's at the end. CUDA graphs (``torch.cuda.graphs``,
tensordict's ``CudaGraphModule``) need a GPU: not measured here.

    python benchmarks/compiled_paths.py [--teams table2 fig4 fig6] [--rounds 5] [--start]
        [--runs 20] [--paths eager native torch.compile aoti] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from hysteretic_torchrl.engine import compilers
from hysteretic_torchrl.engine.fused import FusedTeamLoop, _unflatten
from hysteretic_torchrl.experiments import fig4, fig6, table2
from hysteretic_torchrl.experiments.configs import Fig4Config, Fig6Config, Table2Config

BLOCK = {"fig4": 1000, "fig6": 1000, "table2": 100}  # the runner's block of each
PATHS = ("eager", "native", "torch.compile", "aoti")
STARTS = ("native", "torch.compile", "torch.compile + artifacts", "aoti")


def make_team(experiment: str, runs: int):
    """The experiment's first team at ``runs`` runs (Table II: one game's part)."""
    device = torch.device("cpu")
    if experiment == "fig4":
        return fig4.make_teams(Fig4Config(runs=runs), device)[0]
    if experiment == "fig6":
        return fig6.make_teams(Fig6Config(runs=runs), device)[0]
    return table2.make_teams(Table2Config(), device)[0].rows(0, 1)


def counts(out):
    return (out.reward.sum(-1).double(),)


class AOTILoop(FusedTeamLoop):
    """A loop whose block is compiled by AOTInductor (``package``: kept there, or loaded from
    there when it exists)."""

    package: str | None = None

    def _compiled(self, args, leaves):
        loop = self

        class Block(torch.nn.Module):
            def forward(self, *flat):
                loop._block(*_unflatten(args, list(flat)))
                return ()

        path = self.package or str(Path(tempfile.mkdtemp()) / "block.pt2")
        if not os.path.exists(path):
            example = tuple(compilers.copies(leaves))
            with torch.inference_mode(False):
                example = tuple(x.clone() if isinstance(x, torch.Tensor) else x for x in example)
                program = torch.export.export(Block(), example, strict=False)
            torch._inductor.aoti_compile_and_package(program, package_path=path)
        runner = torch._inductor.aoti_load_package(path)

        class Kernel:
            native = False

            def __call__(self, flat, calls):
                for _ in range(calls):
                    runner(*flat)

        return Kernel()


def make_loop(team, path: str, store: bool = False, package: str | None = None):
    """The loop of ``path``; its first block builds (or loads) the kernel."""
    if path == "aoti":
        loop = AOTILoop(team, compile=True, tally=counts, store=False)
        loop.package = package
        return loop
    os.environ[compilers.CHOICE_ENV] = "native" if path == "eager" else path
    return FusedTeamLoop(team, compile=path != "eager", tally=counts, store=store)


def first_block(experiment: str, runs: int, path: str, **kwargs) -> tuple[list, float]:
    """``[loop, observation, totals]`` after one block, and that block's seconds (the kernel
    built or loaded in it)."""
    team = make_team(experiment, runs)
    observation = team.env.reset()["agents", "observation"]
    totals = (torch.zeros(team.q_table.batch_size, dtype=torch.double),)
    start = time.perf_counter()
    loop = make_loop(team, path, **kwargs)
    observation = loop.run(observation, BLOCK[experiment], totals=totals)
    return [loop, observation, totals], time.perf_counter() - start


def steps(experiment: str, runs: int, rounds: int, paths: list[str]) -> dict:
    """us per step of each of ``paths`` (median of ``rounds``), and whether its counts are
    eager's."""
    loops, built = {}, {}
    for path in dict.fromkeys(["eager", *paths]):
        try:
            loops[path], built[path] = first_block(experiment, runs, path)
        except Exception as error:  # a path torch cannot take for this block
            print(f"  {path}: {compilers.short(error)}")
    times = {path: [] for path in loops}
    n = BLOCK[experiment]
    for _ in range(rounds):
        for path, state in loops.items():
            start = time.perf_counter()
            state[1] = state[0].run(state[1], n, totals=state[2])
            times[path].append((time.perf_counter() - start) / n * 1e6)
    eager = loops["eager"][2][0]
    return {
        path: {
            "us_per_step": statistics.median(times[path]),
            "first_block_s": built[path],
            "same_counts_as_eager": bool(torch.equal(state[2][0], eager)),
        }
        for path, state in loops.items()
    }


def child(experiment: str, runs: int, mode: str, folder: str, prime: bool) -> float:
    """In a fresh process: the first block's seconds through ``mode``, its caches in
    ``folder`` (``prime``: fill them)."""
    artifacts = Path(folder) / "artifacts.bin"
    package = str(Path(folder) / "block.pt2")
    if mode == "torch.compile + artifacts" and not prime:
        torch.compiler.load_cache_artifacts(artifacts.read_bytes())
    path = {"torch.compile + artifacts": "torch.compile"}.get(mode, mode)
    kwargs = {"package": package} if path == "aoti" else {"store": path == "native"}
    with torch.inference_mode():
        _, seconds = first_block(experiment, runs, path, **kwargs)
    if mode == "torch.compile + artifacts" and prime:
        saved = torch.compiler.save_cache_artifacts()
        if saved is not None:
            artifacts.write_bytes(saved[0])
    return seconds


def start(experiment: str, runs: int) -> dict:
    """The first block's seconds in a fresh process through each of :data:`STARTS`."""
    out = {}
    for mode in STARTS:
        with tempfile.TemporaryDirectory() as folder:
            env = {**os.environ, "XDG_CACHE_HOME": folder}
            env["TORCHINDUCTOR_CACHE_DIR"] = str(Path(folder) / "inductor")
            seconds = None
            for prime in (True, False):
                if mode == "torch.compile + artifacts" and not prime:
                    env["TORCHINDUCTOR_CACHE_DIR"] = str(Path(folder) / "inductor-fresh")
                command = [sys.executable, __file__, "--child", experiment, str(runs), mode]
                command += [folder, "prime" if prime else "timed"]
                done = subprocess.run(command, env=env, capture_output=True, text=True)
                if done.returncode != 0:
                    print(f"  {mode}: failed: {done.stderr.strip().splitlines()[-1:]}")
                    break
                seconds = float(done.stdout.strip().splitlines()[-1])
            out[mode] = seconds
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teams", nargs="+", default=["table2", "fig4", "fig6"])
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--paths", nargs="+", default=list(PATHS), choices=PATHS)
    parser.add_argument("--start", action="store_true", help="also time each path's start")
    parser.add_argument("--json", default=None)
    parser.add_argument("--child", nargs=5, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.child:
        experiment, runs, mode, folder, prime = args.child
        print(child(experiment, int(runs), mode, folder, prime == "prime"))
        return
    results = {"torch": torch.__version__}
    with torch.inference_mode():
        for experiment in args.teams:
            print(f"{experiment} ({BLOCK[experiment]} steps a block), us per step:", flush=True)
            results[experiment] = {"steps": steps(experiment, args.runs, args.rounds, args.paths)}
            for path, r in results[experiment]["steps"].items():
                print(
                    f"  {path:14s} {r['us_per_step']:8.1f}  first block {r['first_block_s']:6.2f} s"
                    f"  same counts as eager: {r['same_counts_as_eager']}",
                    flush=True,
                )
            if args.start:
                results[experiment]["start_s"] = start(experiment, args.runs)
                for mode, seconds in results[experiment]["start_s"].items():
                    shown = "failed" if seconds is None else f"{seconds:6.2f} s"
                    print(f"  start through {mode:26s} {shown}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
