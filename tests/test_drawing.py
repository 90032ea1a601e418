import json
import subprocess
import sys

import pytest
import torch

from hysteretic_torchrl.experiments import matrix
from hysteretic_torchrl.output import drawing, figures
from hysteretic_torchrl.output import files as outputs

REPORT = {
    "games": ["climbing"],
    "trials": 10,
    "plays": 5,
    "results": {
        "climbing": {
            "hysteretic": {"optimal_fraction": 0.9, "ci95": [0.6, 0.98], "paper": 0.995},
            "decentralized": {"optimal_fraction": 0.1, "ci95": [0.02, 0.4], "paper": None},
        }
    },
}


def test_the_helper_draws_a_figure_in_its_own_process(tmp_path):
    helper = drawing.Helper()
    assert helper.submit(figures.optimal_bars, (REPORT, tmp_path / "a.png", "T", matrix.TITLES), {})
    assert helper.submit(outputs.write_text, (tmp_path / "b.txt", "text"), {})
    assert helper._close() == {}  # answered: it drew both (_close never draws here)
    assert (tmp_path / "a.png").stat().st_size > 1000
    assert (tmp_path / "b.txt").read_text() == "text"


def test_a_figure_the_helper_fails_is_drawn_again_here_with_its_error(tmp_path):
    helper = drawing.Helper()
    assert helper.submit(figures.optimal_bars, ({}, tmp_path / "a.png", "T", {}), {})
    assert helper.submit(outputs.write_text, (tmp_path / "b.txt", "text"), {})
    assert helper._close() == {0: "KeyError: 'games'"}
    with pytest.raises(KeyError, match="games"), drawing.helper():
        drawing.draw(outputs.write_text, tmp_path / "c.txt", "text")
        drawing.draw(figures.optimal_bars, {}, tmp_path / "d.png", "T", {})
    assert (tmp_path / "c.txt").read_text() == "text"
    assert not (tmp_path / "d.png").exists() and not drawing._ACTIVE


def test_what_the_helper_cannot_take_is_drawn_here_at_once(tmp_path):
    helper = drawing.Helper()
    try:
        assert not helper.submit(lambda: None, (), {})  # not importable by name
        # torch's types would make the helper load torch to read them
        assert not helper.submit(outputs.write_json, (tmp_path / "x.json", torch.ones(1)), {})
        assert not helper.submit(outputs.write_text, (tmp_path / "x", torch.__version__), {})
        assert helper.submit(outputs.write_text, (tmp_path / "x", str(torch.__version__)), {})
    finally:
        assert helper._close() == {}
    with drawing.helper():
        drawing.draw(outputs.write_json, tmp_path / "y.json", {"v": torch.__version__})
        assert json.loads((tmp_path / "y.json").read_text()) == {"v": str(torch.__version__)}
    drawing.draw(outputs.write_text, tmp_path / "z.txt", "now")  # no helper: here, now
    assert (tmp_path / "z.txt").read_text() == "now"


def test_an_error_inside_stops_the_helper_without_waiting(tmp_path):
    with pytest.raises(RuntimeError, match="inside"), drawing.helper():
        started = drawing._ACTIVE[-1]
        raise RuntimeError("inside")
    assert not drawing._ACTIVE
    assert started._process.wait(timeout=60) == 0  # its stdin closed: it ends on its own


def test_the_helpers_modules_never_load_torch():
    code = (
        "import sys; import hysteretic_torchrl.output.drawing, "
        "hysteretic_torchrl.output.figures; "
        "print(sorted({'torch', 'torchrl', 'tensordict'} & set(sys.modules)))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout == "[]\n"
