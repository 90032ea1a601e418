"""Result files: the output directory checked before any work, files written atomically with the
user's umask, and the identity of a run (what its results depend on). Plain Python, no torch:
the command line runs these checks before it loads anything heavy."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

# The process's umask, read once (reading it means setting it): mkstemp creates files 0600,
# result files get the mode any other file of the user would get (0644 under umask 022).
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def identity(config: Any) -> dict:
    """What a run's result depends on: the config's fields but the runtime ones (and of the
    device only its type, whose random streams differ)."""
    values = {
        f.name: getattr(config, f.name)
        for f in dataclasses.fields(config)
        if not f.metadata.get("runtime")
    }
    if "device" in values:
        values["device"] = str(values["device"]).split(":")[0]
    return {k: str(v) if isinstance(v, Path) else v for k, v in values.items()}


def batch_key(config: Any) -> dict:
    """Every field of ``config`` but those the points of one batch may differ in
    (:data:`~hysteretic_torchrl.experiments.configs.BATCHED`)."""
    from hysteretic_torchrl.experiments.configs import BATCHED

    values = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    return {k: str(v) if isinstance(v, Path) else v for k, v in values.items() if k not in BATCHED}


def batch_identity(configs: Sequence[Any]) -> dict:
    """The identity of a batch of points (configs whose :func:`batch_key` is the same,
    checked): one config's own :func:`identity`, or each point's."""
    if not configs:
        raise ValueError("a batch needs at least one config")
    first = batch_key(configs[0])
    for config in configs[1:]:
        if type(config) is not type(configs[0]):
            raise ValueError("the points of a batch are configs of one experiment")
        other = batch_key(config)
        diff = sorted(k for k in first if first[k] != other[k])
        if diff:
            from hysteretic_torchrl.experiments.configs import BATCHED

            raise ValueError(
                f"the points of a batch may differ only in {', '.join(BATCHED)}, not in "
                f"{', '.join(diff)}"
            )
    if len(configs) == 1:
        return identity(configs[0])
    return {"batch": [identity(config) for config in configs]}


def check_dir(out: Path) -> Path:
    """Refuse, with a ValueError of one line, a directory a run cannot write to (a file where
    it should be, one that cannot be created or written); creates it."""
    out = Path(out)
    for parent in (out, *out.parents):
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"--out {out}: {parent} is a file, not a directory")
        if parent.exists():
            break
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {out}: cannot create it ({err.strerror})") from err
    if not os.access(out, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: not writable")
    return out


def check_out(out: Path, experiment: str, config: Any) -> Path:
    """Refuse, with a ValueError of one line, an output directory a run cannot use, before any
    work: a file where the directory should be, one that cannot be created or written, or one
    that holds ``experiment``'s results of another config (they would be lost). Creates it."""
    out = check_dir(out)
    report = out / f"{experiment}.json"
    if report.is_dir():
        raise ValueError(f"--out {out}: {report} is a directory, where the results go")
    if report.exists():
        try:
            written = json.loads(report.read_text()).get("config", {})
        except (OSError, ValueError, AttributeError):
            written = None
        now = identity(config)
        if written is None or not isinstance(written, dict):
            raise ValueError(f"--out {out}: {report} is not a results file; pick another --out")
        written = {k: written.get(k, v) for k, v in now.items()}  # fields added since
        if "device" in written:
            written["device"] = str(written["device"]).split(":")[0]
        diff = {k: (written[k], v) for k, v in now.items() if written[k] != v}
        if diff:
            what = ", ".join(f"{k}={old!r} there, {new!r} now" for k, (old, new) in diff.items())
            raise ValueError(
                f"--out {out} holds {experiment} results of another config ({what}): pick "
                "another --out, or move them away"
            )
    return out


def atomic_write(path: Path, write: Callable[[Path], None]) -> Path:
    """``write(tmp)`` to a temp file beside ``path``, then rename it to ``path``: a reader (or
    a kill) never sees a partial file under the final name. The file gets the umask's mode."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_json(path: Path, data: Any) -> Path:
    """Write ``data`` as JSON to ``path`` atomically (temp file + rename)."""
    text = json.dumps(data, indent=2, sort_keys=False, allow_nan=True) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def csv_log_dirs(out: Path, name: str) -> tuple[Path, Path]:
    """``(partial, final)``: where a TorchRL ``CSVLogger`` named ``name`` logs while a run goes
    on (``CSVLogger(name, log_dir=partial)``), and where :func:`finish_csv_log` moves its
    folder when the run ends, so that no partial log is left under the final name."""
    partial = Path(out) / f".{name}.partial"
    shutil.rmtree(partial, ignore_errors=True)  # a killed run's
    return partial, Path(out) / name


def finish_csv_log(partial: Path, final: Path) -> Path:
    """Move a finished CSV log into place, without the logger's empty folders (``videos/``,
    ``texts/``)."""
    logged = partial / final.name
    for folder in sorted(logged.rglob("*"), reverse=True):  # deepest first
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()
    shutil.rmtree(final, ignore_errors=True)
    os.replace(logged, final)
    shutil.rmtree(partial, ignore_errors=True)
    for path in [final, *final.rglob("*")]:
        os.chmod(path, (0o777 if path.is_dir() else 0o666) & ~_UMASK)
    return final
