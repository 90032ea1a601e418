"""The ``hysteretic-torchrl`` command: ``reproduce <experiment> [--flag value ...]``,
``train <trainer> [--flag value ...]``, ``sweep <experiment> --grid FIELD=VALUES ...``,
``list``, ``info [--json]``.

Flags are generated from each experiment's config dataclass
(:mod:`hysteretic_torchrl.experiments.configs`). Everything up to the run itself is light: the
parser, ``--help``, ``list`` and the checks of every flag and of ``--out`` answer without
loading torch. Bad input (an unknown experiment, learner or flag, a value of the wrong type or
range, an unusable ``--out``, a checkpoint that cannot be resumed) is one line on stderr and
exit status 2, before any work. Every run uses ``--threads`` CPU threads (default 1), set
before torch starts.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import dataclasses
import gc
import os
import sys
import typing
from collections.abc import Sequence
from pathlib import Path

PROG = "hysteretic-torchrl"


class _Parser(argparse.ArgumentParser):
    """argparse, but an error is one line on stderr, not the usage plus the message."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{PROG}: error: {message}\n")


def _add_config_flags(
    parser: argparse.ArgumentParser, config_cls: type, defaults: dict | None = None
) -> None:
    from hysteretic_torchrl.experiments.configs import field_types

    kinds = field_types(config_cls)  # X | None: a flag of X
    for f in dataclasses.fields(config_cls):
        flag = "--" + f.name.replace("_", "-")
        kind = kinds[f.name]
        help_text = f.metadata.get("help", "")
        default = (defaults or {}).get(f.name, f.default)
        if default is not None:
            help_text += f" (default: {default})"
        help_text = help_text.replace("%", "%%")  # argparse %-formats help
        if kind is bool:
            parser.add_argument(
                flag,
                dest=f.name,
                action=argparse.BooleanOptionalAction,
                default=default,
                help=help_text,
            )
        else:
            parser.add_argument(
                flag,
                dest=f.name,
                type=Path if kind is Path else kind,
                default=default,
                help=help_text,
                metavar=f.name.upper(),
            )


def _add_group(commands, name: str, help_text: str, registry: dict) -> None:
    group = commands.add_parser(name, help=help_text, description=help_text)
    choices = group.add_subparsers(dest=name, required=True, parser_class=_Parser, metavar="NAME")
    for key, experiment in registry.items():
        sub = choices.add_parser(key, help=experiment.summary, description=experiment.summary)
        _add_config_flags(sub, experiment.config)
        sub.set_defaults(run=experiment)


def build_parser() -> argparse.ArgumentParser:
    from hysteretic_torchrl.experiments import EXPERIMENTS, TRAINERS

    parser = _Parser(
        prog=PROG,
        description="Reproduce the results of Hysteretic Q-learning "
        "(Matignon et al., 2007) with TorchRL components.",
    )
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    _add_group(commands, "reproduce", "reproduce a result of the paper", EXPERIMENTS)
    _add_group(commands, "train", "train a function approximator", TRAINERS)
    _add_sweep(commands, EXPERIMENTS)
    commands.add_parser(
        "list", help="list the experiments, trainers and learners", description="list them"
    )
    text = (
        "show the versions, the compiled path this machine takes and why, the compilers, "
        "the C routines, the cache and the threads"
    )
    info = commands.add_parser("info", help=text, description=text)
    info.add_argument("--json", action="store_true", help="print it as JSON")
    return parser


def _add_sweep(commands, registry: dict) -> None:
    text = "run an experiment over a grid of its config's fields (resumable; local or Ray)"
    group = commands.add_parser("sweep", help=text, description=text)
    choices = group.add_subparsers(
        dest="sweep", required=True, parser_class=_Parser, metavar="NAME"
    )
    for key, experiment in registry.items():
        sub = choices.add_parser(
            key,
            help=experiment.summary,
            description=f"{experiment.summary}. The experiment's flags fix the fields that are "
            "not swept; --seed is the sweep's seed, --out its directory.",
        )
        _add_config_flags(sub, experiment.config, {"out": Path("sweeps") / key})
        sweep = sub.add_argument_group("sweep")
        sweep.add_argument(
            "--grid",
            action="append",
            default=[],
            metavar="FIELD=VALUES",
            help="a swept field: a list a,b,c; a range start:stop:step (inclusive); a log range "
            "log:start:stop:n; list fields join a point's items with + (learners=a+b,c); "
            "repeat for more fields",
        )
        sweep.add_argument("--seeds", type=int, default=1, help="seeds (replicates) per point")
        sweep.add_argument("--workers", type=int, default=1, help="shards run at once")
        sweep.add_argument(
            "--engine",
            choices=("local", "ray"),
            default="local",
            help="local processes, or Ray tasks (extra [ray])",
        )
        sweep.add_argument(
            "--ray-address",
            default=None,
            help="a Ray cluster's address (default: start a local Ray)",
        )
        sweep.add_argument(
            "--batch-points", type=int, default=64, help="most points in one vectorized batch"
        )
        sweep.add_argument(
            "--metric",
            default=None,
            help="the result plotted (a suffix of the CSV's columns, e.g. "
            "optimal_fraction, final.mean)",
        )
        sweep.add_argument(
            "--axes",
            default=None,
            help="two swept fields for the heatmaps, down,across (default: the "
            "first two numeric ones)",
        )
        sub.set_defaults(run=experiment, experiment_name=key)


def _list() -> None:
    from hysteretic_torchrl.experiments import EXPERIMENTS, TRAINERS
    from hysteretic_torchrl.objectives.learners import ALIASES, LEARNERS

    for group, registry in (("reproduce", EXPERIMENTS), ("train", TRAINERS)):
        for name, experiment in registry.items():
            print(f"{group} {name:8s} {experiment.summary}")
    aliases = {name: alias for alias, name in ALIASES.items()}
    for name, learner in LEARNERS.items():
        alias = f" (alias {aliases[name]})" if name in aliases else ""
        print(f"learner {name:17s} {learner.summary}{alias}")


def _info(args: argparse.Namespace) -> int:
    """Print :func:`hysteretic_torchrl.info.gather`, as text or JSON, with the environment a
    run sets before torch loads (so the Inductor cache folder shown is the one runs use)."""
    import json

    from hysteretic_torchrl import info

    _run_environment()
    with _collector_paused():  # gathering loads the libraries
        gathered = info.gather()
    sys.stdout.write(
        json.dumps(gathered, indent=2) + "\n" if args.json else info.format_text(gathered)
    )
    return 0


def _run_environment() -> None:
    """What every command that loads torch sets first (where not set already): Inductor's
    cache in the user's cache folder (compiled steps are reused across runs), and torchrl's
    info logging off (it would break into the progress bars)."""
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")  # read by torchrl when it loads
    if "TORCHINDUCTOR_CACHE_DIR" not in os.environ:
        from hysteretic_torchrl import cache

        # Unusable (one warning line): Inductor keeps its default folder.
        inductor = cache.writable("inductor")
        if inductor is not None:
            os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(inductor)


def _start_torch(threads: int) -> None:
    """Load torch with ``threads`` CPU threads (the OpenMP pool is sized when it starts) and
    :func:`_run_environment`."""
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    _run_environment()
    import torch

    torch.set_num_threads(threads)


@contextlib.contextmanager
def _collector_paused() -> typing.Iterator[None]:
    """The cyclic garbage collector off while the libraries load, their objects frozen after.

    Loading torch, tensordict and torchrl makes millions of objects that live as
    long as the process, and the collector would walk the growing heap again and again
    (measured by ``benchmarks/startup_cost.py``). :func:`gc.freeze` then leaves them out of
    every later collection."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if enabled:
            gc.enable()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "list":
        _list()
        return 0
    if args.command == "info":
        return _info(args)
    if args.command == "sweep":
        return _guarded(lambda: _sweep(args), "finished points are kept; rerun to go on")
    return _guarded(lambda: _reproduce(args))


def run() -> typing.NoReturn:
    """The console script and ``python -m hysteretic_torchrl``: :func:`main`, its status the
    process's exit status."""
    status = main()
    if "torch" in sys.modules:
        # Tearing the interpreter down frees the libraries' millions of objects one by one
        # (~0.2-0.3 s); the exit handlers run (logs flushed, temporary files removed), then
        # the process ends at once, as mypy ends its runs.
        atexit._run_exitfuncs()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except OSError:  # a closed pipe, a full disk: the interpreter's own exit says 120
                status = status or 120
        os._exit(status)
    sys.exit(status)


def _guarded(work: typing.Callable[[], int], on_interrupt: str | None = None) -> int:
    """``work()``'s exit status; a ValueError is one line on stderr and status 2, an
    interrupt status 130."""
    try:
        return work()
    except ValueError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(
            f"{PROG}: interrupted" + (f" ({on_interrupt})" if on_interrupt else ""), file=sys.stderr
        )
        return 130


def _reproduce(args: argparse.Namespace) -> int:
    from hysteretic_torchrl.output.files import check_out

    experiment = args.run
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(experiment.config)}
    config = experiment.config(**values)
    check_out(config.out, experiment.result_name(config), config)
    from hysteretic_torchrl.output import drawing

    # Started before the libraries load: the helper loads matplotlib on the core they leave
    # idle, and draws the figures while the command writes its other files (a trainer's
    # figure needs its task, and torch with it: drawn here).
    drawing_helper = drawing.helper if args.command == "reproduce" else contextlib.nullcontext
    with drawing_helper():
        with _collector_paused():
            _start_torch(config.threads)
            run = experiment.main  # imports its module, and so the libraries
        run(config)
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from hysteretic_torchrl.sweeps.sweep import plan, run_sweep

    experiment = args.run
    base = {f.name: getattr(args, f.name) for f in dataclasses.fields(experiment.config)}
    for name in ("workers", "batch_points"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1")
    if args.engine == "ray":
        from hysteretic_torchrl.sweeps.engines import ray_available

        if not ray_available():
            raise ValueError("--engine ray needs Ray: pip install 'hysteretic_torchrl[ray]'")
    experiment.config(**base)  # the fixed flags, checked on their own first
    axes = None if args.axes is None else [a.strip() for a in args.axes.split(",")]
    sweep = plan(
        args.experiment_name,
        base,
        args.grid,
        replicates=args.seeds,
        out=args.out,
        metric=args.metric,
        axes=axes,
    )
    with _collector_paused():
        _start_torch(base["threads"])
    summary = run_sweep(
        sweep,
        workers=args.workers,
        engine=args.engine,
        ray_address=args.ray_address,
        batch_points=args.batch_points,
        progress=base.get("progress", True),
    )
    print(f"sweep: {len(summary['points'])} points in {args.out}/sweep.json", file=sys.stderr)
    return 1 if summary["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
