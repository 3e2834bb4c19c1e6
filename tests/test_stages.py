"""Named stages: profiler ranges and wall times for listeners (bench/synth.py --stages)."""

import time

import pytest

from hoe_train.stages import listen, stage


def test_a_listener_gets_each_stage_as_it_ends_inner_first():
    got = []
    with listen(lambda name, seconds: got.append((name, seconds))):
        with stage("outer"):
            with stage("inner"):
                time.sleep(0.01)  # sleeps at least this long
    assert [n for n, _ in got] == ["inner", "outer"]
    assert got[1][1] >= got[0][1] >= 0.01  # an outer stage includes its inner ones
    with stage("unheard"):  # no listener any more: nothing recorded
        pass
    assert len(got) == 2


def test_a_failing_stage_is_timed_and_its_error_raised():
    got = []
    with listen(lambda name, seconds: got.append(name)), pytest.raises(KeyError):
        with stage("fails"):
            raise KeyError("x")
    assert got == ["fails"]
