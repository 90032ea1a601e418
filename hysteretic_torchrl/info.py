"""What ``hysteretic-torchrl info`` reports: the machine as the library sees it.

In the spirit of ``python -m torch.utils.collect_env``: the versions of Python and the
libraries, the platform and CPU, the compiled path a run takes here (and why each path before
it cannot run), the C compilers found, whether the C routines build, the cache folders and the
threads. :func:`gather` collects it all as a JSON-ready dict of groups; :func:`format_text`
writes it as aligned ``key: value`` lines under one heading per group.

Gathering has the side effects a run would have: it imports torch and torchrl, builds the C
routines into the cache folder (creating that folder where it can) and, where the native path
is available, imports the private torch pieces it uses. It never raises for a missing
compiler or an unusable cache: those are what it reports.
"""

from __future__ import annotations

import getpass
import os
import platform
import tempfile
from pathlib import Path
from typing import Any

# The torchrl and tensordict releases (major.minor) the suite runs on; pyproject.toml declares
# the same ([tool.hysteretic_torchrl] tested-torchrl, tested-tensordict: tested to agree).
TESTED_TORCHRL = ((0, 14), (0, 15))
TESTED_TENSORDICT = ((0, 14), (0, 15))

# The headings of the text output, one a group of gather()'s dict, in order.
HEADINGS = {
    "versions": "Versions",
    "platform": "Platform",
    "compiled_path": "Compiled path",
    "compilers": "Compilers",
    "c_routines": "C routines",
    "cache": "Cache",
    "threads": "Threads",
}
# Text labels for the keys that do not read well with their underscores turned into spaces.
LABELS = {
    "hysteretic_torchrl": "hysteretic_torchrl",
    "first_path": "first path tried",
    "tested_range": "native tested on",
    "c": "C (C routines)",
    "c_version": "C version",
    "c_tried": "C tried",
    "inductor": "C++ (Inductor)",
    "inductor_version": "C++ version",
    "mt19937": "mt19937 uniforms built",
    "trial_sums": "fig2 trial sums built",
    "size_bytes": "size",
    "torch_threads": "torch threads (here)",
    "torch_tested": "torch tested",
    "torchrl_tested": "torchrl tested",
    "tensordict_tested": "tensordict tested",
}


def gather() -> dict[str, dict[str, Any]]:
    """Everything ``hysteretic-torchrl info`` reports, grouped.

    Returns:
        A dict of groups (the keys of :data:`HEADINGS`), each a dict of JSON-ready values
        (a missing version, compiler or reason is None).
    """
    # The C routines first: building them fills the cache folder, whose size comes after.
    routines = _c_routines()
    return {
        "versions": _versions(),
        "platform": _platform(),
        "compiled_path": _compiled_path(),
        "compilers": _compilers(),
        "c_routines": routines,
        "cache": _cache(),
        "threads": _threads(),
    }


def format_text(info: dict[str, dict[str, Any]]) -> str:
    """``info`` (from :func:`gather`) as aligned ``key: value`` lines under short headings.

    Args:
        info: The groups :func:`gather` returns.

    Returns:
        The text, one heading per group and one indented line per value (a dict value as
        lines of its own, one step further in; a key ``X_note`` said beside a None ``X``),
        ending with a newline.
    """
    rows: list[tuple[str | None, str, str]] = []  # (heading, indented key, value)
    for group, values in info.items():
        rows.append((HEADINGS.get(group, group), "", ""))
        for key, value in values.items():
            if key.endswith("_note"):  # said beside the value it explains
                continue
            label = "  " + LABELS.get(key, key.replace("_", " "))
            if value is None and values.get(f"{key}_note"):
                rows.append((None, label, f"none ({values[key + '_note']})"))
                continue
            if isinstance(value, dict):
                rows.append((None, label, "none" if not value else ""))
                unset = "unset" if key == "environment" else "none"
                rows.extend((None, f"    {k}", _show(k, v, unset)) for k, v in value.items())
            else:
                rows.append((None, label, _show(key, value)))
    width = max(len(key) for heading, key, _ in rows if heading is None) + 1
    lines = []
    for heading, key, value in rows:
        if heading is not None:
            lines.append(heading if not lines else f"\n{heading}")
        else:
            lines.append(f"{key + ':':{width}} {value}".rstrip())
    return "\n".join(lines) + "\n"


def _show(key: str, value: Any, none: str = "none") -> str:
    if value is None:
        return none
    if isinstance(value, bool):
        return "yes" if value else "no"
    if key == "size_bytes":
        return f"{value / 2**20:.1f} MiB ({value} bytes)"
    if isinstance(value, list):
        return ", ".join(map(str, value))
    return str(value)


def release_range(tested: tuple[tuple[int, int], ...]) -> str:
    """Tested releases as a range, ``0.14-0.15``."""
    (a, b), (c, d) = tested[0], tested[-1]
    return f"{a}.{b}-{c}.{d}"


def _versions() -> dict[str, str | None]:
    import numpy
    import tensordict
    import torch
    import torchrl

    import hysteretic_torchrl
    from hysteretic_torchrl.engine import private

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchrl": getattr(torchrl, "__version__", None),
        "tensordict": getattr(tensordict, "__version__", None),
        "numpy": numpy.__version__,
        "hysteretic_torchrl": hysteretic_torchrl.__version__,
        "torch_tested": private.tested_range(),
        "torchrl_tested": release_range(TESTED_TORCHRL),
        "tensordict_tested": release_range(TESTED_TENSORDICT),
    }


def cpu_model(cpuinfo: Path = Path("/proc/cpuinfo")) -> str | None:
    """The CPU's ``model name`` in ``cpuinfo`` (None where there is none: not Linux, or an
    ARM kernel that does not say)."""
    try:
        text = cpuinfo.read_text(errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and value.strip():
            return value.strip()
    return None


def _platform() -> dict[str, str | None]:
    import torch

    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu": cpu_model() or platform.processor() or None,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }


def _compiled_path() -> dict[str, Any]:
    from hysteretic_torchrl.engine import compilers, private

    name, reasons = compilers.path(why=True)
    first = compilers.first_path()
    why = []
    if first != compilers.PATHS[0]:
        why.append(
            f"${compilers.CHOICE_ENV}={os.environ.get(compilers.CHOICE_ENV)}: the paths tried start at {first}"
        )
    if reasons:
        why.append(f"{' and '.join(reasons)} cannot run here (unavailable, below)")
    release = private.torch_release()
    return {
        "path": name,
        "why": "; ".join(why) or "the first path, available",
        "first_path": first,
        "unavailable": reasons,
        "torch_release": None if release is None else f"{release[0]}.{release[1]}",
        "tested_range": private.tested_range(),
        "environment": {
            compilers.CHOICE_ENV: os.environ.get(compilers.CHOICE_ENV),
            private.FORCE_ENV: os.environ.get(private.FORCE_ENV),
        },
    }


def inductor_compiler() -> tuple[str | None, str | None, str | None]:
    """The C++ compiler Inductor would use for the native path, and its ``--version``.

    Looked up only where the native path is the one taken: the lookup reads a private torch
    module, which only that path may rely on.

    Returns:
        ``(compiler, version, note)``: the compiler and the first line of its ``--version``
        (None where it does not run), note None; or ``(None, None, why it is not shown)``.
    """
    from hysteretic_torchrl import clib
    from hysteretic_torchrl.engine import compilers, private

    if compilers.path() != "native":
        return None, None, "not looked up: the native path is not taken"
    compiler = private.compiler().inductor_cxx()  # private torch: behind its one door
    return compiler, clib.compiler_version(compiler), None


def _compilers() -> dict[str, Any]:
    from hysteretic_torchrl import clib

    tried = clib.compilers()
    found = next(((c, v) for c in tried if (v := clib.compiler_version(c)) is not None), None)
    inductor, inductor_version, inductor_note = inductor_compiler()
    return {
        "c": None if found is None else found[0],
        "c_version": None if found is None else found[1],
        "c_tried": tried,
        "c_note": None if found is not None else "none runs: torch ops instead of the C routines",
        "inductor": inductor,
        "inductor_version": inductor_version,
        "inductor_note": inductor_note,
    }


def _c_routines() -> dict[str, bool]:
    from hysteretic_torchrl import mt19937
    from hysteretic_torchrl.experiments import fig2

    return {
        "mt19937": mt19937._library() is not None,
        "trial_sums": fig2._trial_sums_library() is not None,
    }


def inductor_cache_dir() -> str:
    """Inductor's cache folder: ``$TORCHINDUCTOR_CACHE_DIR``, else torch's default
    ``<tmp>/torchinductor_<user>`` (read here without importing Inductor)."""
    folder = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if folder:
        return folder
    try:
        user = getpass.getuser()
    except (KeyError, ModuleNotFoundError, OSError):
        user = f"uid_{os.getuid()}" if hasattr(os, "getuid") else "unknown_user"
    return os.path.join(tempfile.gettempdir(), f"torchinductor_{user}")


def _cache() -> dict[str, Any]:
    from hysteretic_torchrl import cache

    folder = cache.cache_dir()
    return {
        "folder": str(folder),
        "unusable": cache.unusable(folder),
        "size_bytes": cache.size_bytes(),
        "inductor_folder": inductor_cache_dir(),
    }


def _threads() -> dict[str, int]:
    import torch

    from hysteretic_torchrl.engine.threads import usable_cpus

    # This process's; a run sets its own (--threads, default 1).
    return {"torch_threads": torch.get_num_threads(), "usable_cpus": usable_cpus()}
