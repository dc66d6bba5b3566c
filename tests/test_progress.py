"""Phases (several phases' progress on one rising scale) and the command line's progress line."""
import io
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
