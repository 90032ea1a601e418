"""The native path's guard: private torch in one folder, behind one function, used only where
it was tested; everywhere else a compiled run goes on through torch.compile, with one line."""

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import torch

from hysteretic_torchrl.engine import compilers, private

ROOT = Path(__file__).resolve().parents[1]


def test_the_tested_range_is_the_one_pyproject_declares():
    text = (ROOT / "pyproject.toml").read_text()
    declared = json.loads(re.search(r"^tested-torch = (\[.*\])$", text, re.M).group(1))
    assert [f"{a}.{b}" for a, b in private.TESTED] == declared
    assert private.torch_release() in private.TESTED  # the suite runs on a tested torch


def test_a_torch_outside_the_range_takes_torch_compile_with_one_line(monkeypatch, capfd):
    from tests.test_fused import _assert_same, _fused_tallied, _team

    monkeypatch.setattr(torch, "__version__", "2.16.0")
    private.compiler.cache_clear()
    try:
        assert "outside the range" in private.why_not()
        assert compilers.path() == "torch.compile"
        eager = _team("pursuit", "hysteretic", "boltzmann")
        compiled = _team("pursuit", "hysteretic", "boltzmann")
        with torch.inference_mode():
            expected = _fused_tallied(eager, 100)
            got = _fused_tallied(compiled, 100, compile=True)
    finally:
        private.compiler.cache_clear()
    _assert_same(eager, compiled, expected, got)
    err = capfd.readouterr().err
    # torch may warn of its own (the faked version string); the package says one line
    (line,) = [x for x in err.splitlines() if x.startswith("hysteretic_torchrl:")]
    assert "Traceback" not in err
    assert "torch 2.16.0 is outside the range the native path is tested on (2.13-2.14)" in line
    assert "compiled steps run torch.compile" in line


def test_a_missing_private_piece_is_not_available(monkeypatch):
    import builtins

    real = builtins.__import__

    def without_make_fx(name, *args, **kwargs):
        if name == "torch.fx.experimental.proxy_tensor":
            raise ImportError("make_fx moved")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", without_make_fx)
    monkeypatch.delitem(sys.modules, "hysteretic_torchrl.engine.private.build", raising=False)
    monkeypatch.delattr(private, "build", raising=False)  # imported by an earlier test
    private.compiler.cache_clear()
    try:
        reason = private.why_not()
    finally:
        private.compiler.cache_clear()
    assert reason.startswith("a private torch piece is missing (ImportError: make_fx moved")


def test_importing_help_and_an_eager_run_touch_no_private_torch(tmp_path):
    # Beyond what torch, tensordict and torchrl load themselves, the package loads no
    # private torch module, and never its own private folder, unless a compiled run asks.
    script = textwrap.dedent(
        f"""
        import sys
        import numpy, tensordict, torch, torchrl
        before = {{m for m in sys.modules if m.startswith("torch.")}}
        import hysteretic_torchrl, hysteretic_torchrl.experiments.fused
        from hysteretic_torchrl import cli
        try:
            cli.main(["reproduce", "table2", "--help"])
        except SystemExit:
            pass
        cli.main(["reproduce", "table2", "--trials", "20", "--plays", "50", "--no-compile",
                  "--no-progress", "--out", {str(tmp_path)!r}])
        cli.main(["reproduce", "fig4", "--runs", "2", "--steps", "2000", "--no-compile",
                  "--no-progress", "--out", {str(tmp_path)!r}])
        def private(m):
            return m.startswith("torch.") and any(p.startswith("_") for p in m.split("."))

        added = sorted(m for m in sys.modules if private(m) and m not in before)
        ours = sorted(m for m in sys.modules if m.startswith("hysteretic_torchrl.engine.private"))
        print(added, ours)
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "[] []"


def test_without_a_cxx_compiler_a_compiled_run_says_so_once_and_gives_the_eager_results(tmp_path):
    env = {
        **__import__("os").environ,
        "CXX": str(tmp_path / "no-cxx"),
        "CC": str(tmp_path / "no-cc"),
        "XDG_CACHE_HOME": str(tmp_path / "cache"),
        "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor"),
    }
    runs = {}
    for mode in ("--compile", "--no-compile"):
        out = tmp_path / mode.strip("-")
        done = subprocess.run(
            [sys.executable, "-m", "hysteretic_torchrl", "reproduce", "table2", "--trials", "20",
             "--plays", "60", mode, "--no-progress", "--out", str(out)],
            capture_output=True, text=True, env=env, cwd=ROOT, timeout=600,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr[-2000:]
        runs[mode] = (json.loads((out / "table2.json").read_text())["results"], done.stderr)
    assert runs["--compile"][0] == runs["--no-compile"][0]
    said = runs["--compile"][1].strip().splitlines()
    assert len(said) == 1 and "Traceback" not in runs["--compile"][1], said
    assert said[0].startswith(
        "hysteretic_torchrl: native and torch.compile paths unavailable (no C++ compiler: "
    )
    assert "compiled steps run eager" in said[0]
    assert runs["--no-compile"][1].strip() == ""


def test_an_unknown_compiler_choice_is_ignored_in_one_line(monkeypatch, capfd):
    monkeypatch.setenv(compilers.CHOICE_ENV, "fastest")
    assert compilers.first_path() == compilers.first_path() == "native"
    (line,) = [
        x for x in capfd.readouterr().err.splitlines() if x.startswith("hysteretic_torchrl:")
    ]
    assert "$HYSTERETIC_TORCHRL_COMPILER='fastest' is none of native, torch.compile, eager" in line


def test_the_old_module_names_are_the_moved_modules():
    import importlib

    from hysteretic_torchrl.experiments import MOVED

    # the names the README's examples and users' scripts imported before the move
    assert {"teams", "fused", "runner", "outputs", "native", "block_store"} <= set(MOVED)
    for old, new in MOVED.items():
        was = importlib.import_module(f"hysteretic_torchrl.experiments.{old}")
        assert was is importlib.import_module(f"hysteretic_torchrl.{new}"), old
    from hysteretic_torchrl.experiments.fused import FusedTeamLoop
    from hysteretic_torchrl.experiments.teams import make_team

    assert FusedTeamLoop.__module__ == "hysteretic_torchrl.engine.fused"
    assert make_team.__module__ == "hysteretic_torchrl.engine.teams"
