"""Phases (several phases' progress on one rising scale) and the command line's progress line."""
import io
import json
import time

import pytest

from treecore.cli import ProgressLine
from treecore.progress import Phases


def _recorded(weights, scale=100):
    calls = []
    return Phases(lambda done, total: calls.append((done, total)), weights, scale), calls


def test_each_phase_fills_the_share_its_weight_gives():
    phases, calls = _recorded({"trace": 1, "solve": 1, "fit": 2})
    phases.part("trace")(1, 2)
    phases.finish("trace")
    phases.part("solve")(3, 3)
    phases.part("fit")(1, 4)
    phases.finish()
    assert calls == [(12, 100), (25, 100), (50, 100), (62, 100), (100, 100)]


def test_the_count_only_rises_and_never_passes_the_scale():
    phases, calls = _recorded({"a": 1, "b": 1}, scale=10)
    phases.part("a")(0, 3)   # nothing done yet: nothing to say
    phases.part("b")(1, 2)   # a later phase first
    phases.part("a")(1, 1)   # then an earlier one: the count stays, and is not repeated
    phases.part("b")(5, 9)   # still within the same tenth
    phases.part("b")(5, 2)   # done beyond total
    phases.finish()          # the end already reported
    assert calls == [(7, 10), (10, 10)]


def test_a_phase_with_no_steps_counts_as_done():
    phases, calls = _recorded({"a": 1, "b": 1})
    phases.part("a")(0, 0)
    assert calls == [(50, 100)]


def test_without_a_callback_nothing_is_reported_and_nothing_fails():
    phases = Phases(None, {"a": 1})
    assert phases.part("a") is None
    phases.finish("a")
    phases.finish()


@pytest.mark.parametrize("weights", [{}, {"a": -1, "b": 2}, {"a": 0}])
def test_weights_that_give_no_scale_are_refused(weights):
    with pytest.raises(ValueError, match="phase weights"):
        Phases(print, weights)


def test_a_phase_the_weights_left_out_is_named():
    with pytest.raises(KeyError, match="hull"):
        Phases(print, {"trace": 1}).part("hull")


def test_the_command_line_times_a_stage_from_its_start_not_from_its_first_report():
    stream = io.StringIO()  # not a terminal: a line per report at most every few seconds, and the last
    bar = ProgressLine(stream)
    bar.begin("reconstruct")
    time.sleep(0.2)  # the stage's set-up, before its first step reports
    bar("reconstruct", 15, 100)
    bar("reconstruct", 40, 100)
    bar("reconstruct", 100, 100)
    lines = stream.getvalue().splitlines()
    assert [line.split()[1] for line in lines] == ["15/100", "100/100"]
    assert float(lines[0].split()[2]) >= 0.2


def test_a_bar_not_begun_never_shows_a_negative_time():
    stream = io.StringIO()
    bar = ProgressLine(stream)
    bar("render", 1, 1)  # before, "[render] 1/1  -0.0 s": the time was read before begin()
    assert not stream.getvalue().split()[2].startswith("-")  # float("-0.0") >= 0 holds


def test_render_is_timed_from_before_its_first_frame(tmp_path, monkeypatch, capfd):
    """``treecore render`` printed "[render] 1/6  -0.0 s" after a first frame of seconds."""
    import numpy as np

    import treecore.bundle
    import treecore.render
    from treecore.cli import main

    def slow_render(bundle, cam, **kw):
        time.sleep(0.2)
        return np.zeros((cam.height, cam.width, 4), np.float32)

    monkeypatch.setattr(treecore.bundle, "load_bundle", lambda path: type("B", (), {"manifest": {}})())
    monkeypatch.setattr(treecore.render, "render_bundle", slow_render)
    eye = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 3], [0, 0, 0, 1]]
    (tmp_path / "t.json").write_text(json.dumps({
        "camera_angle_x": 0.7, "w": 16, "h": 16,
        "frames": [{"file_path": f"./test/r_{k}", "transform_matrix": eye} for k in range(2)]}))
    assert main(["render", str(tmp_path / "b"), "--transforms", str(tmp_path / "t.json"),
                 "--out", str(tmp_path / "out")]) == 0
    lines = [line for line in capfd.readouterr().err.splitlines() if line.startswith("[render]")]
    assert lines[0].split()[1] == "1/2" and float(lines[0].split()[2]) >= 0.2
