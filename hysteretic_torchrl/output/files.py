"""Result files: the output directory checked before any work, files written atomically with the
user's umask, and the identity of a run (what its results depend on). Plain Python, no torch:
the command line runs these checks before it loads anything heavy."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

from hysteretic_torchrl.atomic import UMASK as _UMASK
from hysteretic_torchrl.atomic import atomic_write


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
