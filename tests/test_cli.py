import gc
import json
import subprocess
import sys

import pytest

from hysteretic_torchrl import cli
from hysteretic_torchrl.cli import main


@pytest.mark.parametrize(
    "argv",
    [
        ["reproduce", "table9"],
        ["reproduce", "table2", "--no-such-flag"],
        ["reproduce", "table2", "--trials", "many"],
        ["reproduce", "table2", "--trials", "-5"],
        ["reproduce", "table2", "--device", "tpu9"],
        ["reproduce", "fig2", "--max-time", "0"],
        ["reproduce", "fig6", "--teammate-order", "random"],
        ["sweep", "fig4", "--grid", "alpha=0.1,1.5"],
        ["sweep", "fig4", "--grid", "alpha=1:0:0.1"],
        ["sweep", "fig4", "--grid", "runs=2.5"],
        ["sweep", "fig4", "--grid", "out=a,b"],
        ["sweep", "fig4"],
        ["sweep", "fig4", "--grid", "beta=0.1", "--workers", "0"],
        ["sweep", "fig6", "--grid", "teammate_order=index,random"],
        ["frobnicate"],
        [],
    ],
)
def test_bad_input_is_one_line_on_stderr_and_exit_2(argv, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        code = main(
            [*argv, "--out", str(tmp_path)]
            if argv[:1] in (["reproduce"], ["sweep"]) and len(argv) > 1 and argv[1] != "table9"
            else argv
        )
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "error" in err


def test_list(capsys):
    assert main(["list"]) == 0
    assert "table2" in capsys.readouterr().out


def test_module_entry_point_runs_a_short_table2(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "hysteretic_torchrl",
        "reproduce",
        "table2",
        "--trials",
        "20",
        "--plays",
        "200",
        "--seed",
        "3",
        "--out",
        str(tmp_path),
        "--no-progress",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    data = json.loads((tmp_path / "table2.json").read_text())
    assert data["seed"] == 3 and data["trials"] == 20 and data["plays"] == 200
    assert "| fmq |" in done.stdout


def _commands():
    from hysteretic_torchrl.experiments import EXPERIMENTS, TRAINERS

    yield []
    for group, registry in (
        ("reproduce", EXPERIMENTS),
        ("train", TRAINERS),
        ("sweep", EXPERIMENTS),
    ):
        yield [group]
        for name in registry:
            yield [group, name]


@pytest.mark.parametrize("argv", list(_commands()), ids=lambda a: " ".join(a) or "top")
def test_every_help_answers(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_help_list_and_bad_flags_never_load_torch(tmp_path):
    # What makes them answer at once: the parser, the configs and the checks are plain Python.
    script = (
        f"OUT = {str(tmp_path / 'sweep')!r}\n"
        "import sys, contextlib, io\n"
        "from hysteretic_torchrl.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):\n"
        "    assert main(['list']) == 0\n"
        "    assert main(['reproduce', 'fig4', '--learners', 'nope']) == 2\n"
        "    assert main(['reproduce', 'fig6', '--alpha', '2']) == 2\n"
        "    assert main(['sweep', 'fig4', '--grid', 'alpha=0.1,2', '--out', OUT]) == 2\n"
        "    assert main(['sweep', 'fig4', '--grid', 'betta=0.1', '--out', OUT]) == 2\n"
        "    for argv in (['--help'], ['reproduce', 'fig6', '--help'], ['train', 'dqn', '--help']):\n"
        "        try:\n"
        "            main(argv)\n"
        "        except SystemExit as exit:\n"
        "            assert exit.code == 0\n"
        "assert 'torch' not in sys.modules, 'torch was loaded'\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def _run(argv, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


SHORT_TABLE2 = ["reproduce", "table2", "--trials", "5", "--plays", "20", "--no-progress"]


def test_an_out_that_cannot_be_used_is_refused_before_any_work(tmp_path, capsys):
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    for out in (a_file, a_file / "below"):
        code, _, err = _run([*SHORT_TABLE2, "--out", str(out)], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1 and "is a file" in err
    (tmp_path / "dir" / "table2.json").mkdir(parents=True)
    code, _, err = _run([*SHORT_TABLE2, "--out", str(tmp_path / "dir")], capsys)
    assert code == 2 and "is a directory" in err


@pytest.mark.skipif(
    not hasattr(__import__("os"), "geteuid") or __import__("os").geteuid() == 0,
    reason="root writes anywhere",
)
def test_an_unwritable_out_is_refused(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    code, _, err = _run([*SHORT_TABLE2, "--out", str(locked / "sub")], capsys)
    assert code == 2 and "cannot create" in err


def test_an_out_holding_results_of_another_config_is_refused(tmp_path, capsys):
    assert _run([*SHORT_TABLE2, "--out", str(tmp_path)], capsys)[0] == 0
    before = (tmp_path / "table2.json").read_bytes()
    code, _, err = _run([*SHORT_TABLE2, "--seed", "1", "--out", str(tmp_path)], capsys)
    assert code == 2 and "seed=0 there, 1 now" in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "table2.json").read_bytes() == before  # nothing lost
    # The same config again (or only runtime flags changed) reruns in place.
    assert _run([*SHORT_TABLE2, "--threads", "1", "--out", str(tmp_path)], capsys)[0] == 0


def test_result_files_follow_the_umask_and_nothing_partial_or_empty_is_left(tmp_path, capsys):
    import os
    import stat

    old = os.umask(0o022)
    try:
        code, out, _ = _run(
            [
                "reproduce",
                "fig4",
                "--runs",
                "1",
                "--steps",
                "2000",
                "--points",
                "2",
                "--no-progress",
                "--out",
                str(tmp_path),
            ],
            capsys,
        )
    finally:
        os.umask(old)
    assert code == 0
    for path in tmp_path.rglob("*"):
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode == (0o755 if path.is_dir() else 0o644), (path, oct(mode))
        assert not path.name.startswith("."), path  # no temp or partial file left
        if path.is_dir():
            assert any(path.iterdir()), f"empty folder {path}"
    # A 2000-step run says that it is not to be compared with the paper.
    assert "smoke test" in out and "5000000 steps" in out
    report = json.loads((tmp_path / "fig4.json").read_text())
    assert report["comparable_with_paper"] is False


def test_no_log_line_breaks_into_the_progress_bar(tmp_path):
    # torchrl logs an INFO line when a replay buffer's storage starts; the command keeps it out.
    cmd = [sys.executable, "-m", "hysteretic_torchrl", "train", "dqn", "--seeds", "1",
           "--frames", "20", "--frames-per-batch", "10", "--out", str(tmp_path)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "INFO" not in done.stderr and "Initialized" not in done.stderr


def test_the_collector_runs_again_after_the_libraries_load():
    """Paused while they load, on again after, an error in between too; a collector the
    caller had turned off stays off."""
    try:
        assert gc.isenabled()
        with pytest.raises(RuntimeError, match="inside"), cli._collector_paused():
            assert not gc.isenabled()
            raise RuntimeError("inside")
        assert gc.isenabled() and gc.get_freeze_count() > 0
        gc.disable()
        with cli._collector_paused():
            pass
        assert not gc.isenabled()
    finally:
        gc.enable()
        gc.unfreeze()


def test_the_process_exits_with_the_commands_status_its_output_and_exit_handlers_done():
    # torch loaded: the quick exit, after the exit handlers and with stdout flushed
    script = "import atexit, torch; from hysteretic_torchrl import cli; "
    script += "atexit.register(print, 'handler ran'); cli.run()"
    done = subprocess.run([sys.executable, "-c", script, "list"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "reproduce table2" in done.stdout and done.stdout.endswith("handler ran\n")
    bad = [sys.executable, "-c", script, "reproduce", "fig6", "--alpha", "2"]
    done = subprocess.run(bad, capture_output=True, text=True)
    assert done.returncode == 2 and "alpha" in done.stderr
