import json
import os
import platform
import re
import subprocess
import sys
from pathlib import Path

import numpy
import pytest
import tensordict
import torch
import torchrl

from hysteretic_torchrl import cache, clib, info
from hysteretic_torchrl.engine import compilers, private

KEYS = {
    "versions": {
        "python",
        "torch",
        "torchrl",
        "tensordict",
        "numpy",
        "hysteretic_torchrl",
        "torch_tested",
        "torchrl_tested",
        "tensordict_tested",
    },
    "platform": {"platform", "machine", "cpu", "cpu_capability"},
    "compiled_path": {
        "path",
        "why",
        "first_path",
        "unavailable",
        "torch_release",
        "tested_range",
        "environment",
    },
    "compilers": {
        "c",
        "c_version",
        "c_tried",
        "c_note",
        "inductor",
        "inductor_version",
        "inductor_note",
    },
    "c_routines": {"mt19937", "trial_sums"},
    "cache": {"folder", "unusable", "size_bytes", "inductor_folder"},
    "threads": {"torch_threads", "usable_cpus"},
}


def _info(*flags, **env):
    """``python -m hysteretic_torchrl info FLAGS`` with ``env`` over this environment (a None
    value unsets), as the completed process."""
    environ = {**os.environ, **env}
    environ = {k: v for k, v in environ.items() if v is not None}
    cmd = [sys.executable, "-m", "hysteretic_torchrl", "info", *flags]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=environ)


@pytest.fixture(scope="module")
def reported():
    done = _info("--json", TORCHINDUCTOR_CACHE_DIR=None)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_the_json_has_every_key_and_the_imported_versions(reported):
    assert {group: set(values) for group, values in reported.items()} == KEYS
    assert reported["versions"] == {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchrl": torchrl.__version__,
        "tensordict": tensordict.__version__,
        "numpy": numpy.__version__,
        "hysteretic_torchrl": __import__("hysteretic_torchrl").__version__,
        "torch_tested": private.tested_range(),
        "torchrl_tested": "0.14-0.15",
        "tensordict_tested": "0.14-0.15",
    }
    assert reported["platform"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert reported["threads"]["usable_cpus"] >= 1 and reported["threads"]["torch_threads"] >= 1


def test_the_path_reported_is_the_one_a_compiled_run_takes(reported):
    name, reasons = compilers.path(why=True)
    path = reported["compiled_path"]
    assert path["path"] == name and path["unavailable"] == reasons
    assert path["tested_range"] == private.tested_range()
    assert path["torch_release"] == "{}.{}".format(*private.torch_release())
    assert set(path["environment"]) == {compilers.CHOICE_ENV, private.FORCE_ENV}
    found = reported["compilers"]
    if name == "native":
        assert found["inductor"] and found["inductor_note"] is None
    else:
        assert found["inductor"] is None and "not taken" in found["inductor_note"]


def test_the_compiler_and_the_cache_are_the_librarys(reported):
    found = reported["compilers"]
    assert found["c_tried"] == clib.compilers()
    working = [c for c in clib.compilers() if clib.compiler_version(c) is not None]
    if working:
        assert found["c"] == working[0] and found["c_version"] == clib.compiler_version(working[0])
        assert reported["c_routines"] == {"mt19937": True, "trial_sums": True}
    else:
        assert found["c"] is None and found["c_note"]
    folder = reported["cache"]
    assert folder["folder"] == str(cache.cache_dir()) and folder["unusable"] is None
    assert folder["size_bytes"] > 0 if working else folder["size_bytes"] >= 0
    # Inductor's cache: where the command's runs put it, the user's cache folder.
    assert folder["inductor_folder"] == str(cache.cache_dir() / "inductor")


def test_the_eager_choice_is_reported_and_no_private_piece_is_looked_up():
    done = _info("--json", **{compilers.CHOICE_ENV: "eager"})
    assert done.returncode == 0, done.stderr
    path = json.loads(done.stdout)["compiled_path"]
    assert path["path"] == "eager" and path["first_path"] == "eager"
    assert compilers.CHOICE_ENV in path["why"]
    assert path["environment"][compilers.CHOICE_ENV] == "eager"
    script = (
        "import sys\n"
        "from hysteretic_torchrl import info\n"
        "found = info.gather()['compilers']\n"
        "assert found['inductor'] is None, found\n"
        "assert 'hysteretic_torchrl.engine.private.build' not in sys.modules\n"
    )
    environ = {**os.environ, compilers.CHOICE_ENV: "eager"}
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=environ
    )
    assert done.returncode == 0, done.stderr


def test_a_cache_under_a_file_is_reported_unusable_and_the_command_exits_0(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    done = _info(XDG_CACHE_HOME=str(a_file / "below"))
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    cache_lines = lines[lines.index("Cache") :]
    folder = next(line for line in cache_lines if line.lstrip().startswith("folder:"))
    assert folder.split(":", 1)[1].strip() == str(a_file / "below" / "hysteretic_torchrl")
    unusable = next(line for line in cache_lines if line.lstrip().startswith("unusable:"))
    assert re.search(r"unusable:\s+cannot create it \(.+\)$", unusable), unusable
    assert not a_file.is_dir()


def test_a_bad_flag_is_one_line_on_stderr_and_exit_2():
    done = _info("--bogus")
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "--bogus" in done.stderr
    assert done.stdout == ""


def test_help_answers_without_loading_torch():
    script = (
        "import sys, contextlib, io\n"
        "from hysteretic_torchrl.cli import main\n"
        "out = io.StringIO()\n"
        "with contextlib.redirect_stdout(out):\n"
        "    for argv in (['--help'], ['info', '--help']):\n"
        "        try:\n"
        "            main(argv)\n"
        "        except SystemExit as exit:\n"
        "            assert exit.code == 0\n"
        "assert 'torch' not in sys.modules, 'torch was loaded'\n"
        "assert '--json' in out.getvalue() and 'info' in out.getvalue()\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_the_text_is_aligned_lines_under_headings(reported):
    text = info.format_text(reported)
    assert text.endswith("\n")
    headings = [line for line in text.splitlines() if line and not line.startswith(" ")]
    assert headings == list(info.HEADINGS.values())
    lines = [line for line in text.splitlines() if line.startswith(" ")]
    columns = {re.match(r"\s+\S.*?:\s+", line).end() for line in lines if not line.endswith(":")}
    assert len(columns) == 1, text  # every value starts in one column
    assert re.search(rf"^  path:\s+{re.escape(reported['compiled_path']['path'])}$", text, re.M)


def test_the_cpu_model_is_read_from_cpuinfo(tmp_path):
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Some CPU @ 3.00GHz\nflags\t\t: avx\n")
    assert info.cpu_model(cpuinfo) == "Some CPU @ 3.00GHz"
    cpuinfo.write_text("processor\t: 0\nBogoMIPS\t: 50.00\n")
    assert info.cpu_model(cpuinfo) is None
    assert info.cpu_model(tmp_path / "none") is None


def test_inductors_own_cache_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    assert info.inductor_cache_dir() == str(tmp_path)
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR")
    assert Path(info.inductor_cache_dir()).name.startswith("torchinductor_")


def _release(version: str) -> tuple[int, int]:
    major, minor = version.split("+")[0].split(".")[:2]
    return int(major), int(minor)


def test_the_tested_torchrl_and_tensordict_are_pyprojects_and_installed_here():
    text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    for name, tested in (("torchrl", info.TESTED_TORCHRL), ("tensordict", info.TESTED_TENSORDICT)):
        declared = json.loads(re.search(rf"^tested-{name} = (\[.*\])$", text, re.M).group(1))
        assert [f"{a}.{b}" for a, b in tested] == declared
        # the requirement admits exactly the tested releases (pip never replaces one of them)
        first, last = tested[0], tested[-1]
        assert f'"{name}>={first[0]}.{first[1]},<{last[0]}.{last[1] + 1}"' in text
    # the suite runs on a tested pair
    assert _release(torchrl.__version__) in info.TESTED_TORCHRL
    assert _release(tensordict.__version__) in info.TESTED_TENSORDICT
