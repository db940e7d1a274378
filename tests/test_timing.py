"""torchrig.timing.StageTimer: wall and CPU seconds per stage, accumulated, resumed, reported."""

import time

import pytest

from torchrig.timing import StageTimer


def test_a_stage_counts_its_wall_and_cpu_seconds_and_adds_up_when_timed_again():
    done = []
    timer = StageTimer(on_done=lambda name, wall, cpu: done.append((name, wall, cpu)))
    with timer.stage("fit"):
        time.sleep(0.05)  # wall without CPU
    first = timer.to_dict()["fit"]
    assert first["wall_s"] >= 0.05 and 0.0 <= first["cpu_s"] < first["wall_s"]
    with timer.stage("fit"):
        sum(i * i for i in range(200_000))  # CPU
    again = timer.to_dict()["fit"]
    assert again["wall_s"] > first["wall_s"] and again["cpu_s"] > first["cpu_s"]
    assert [d[0] for d in done] == ["fit", "fit"] and done[-1][1:] == (again["wall_s"], again["cpu_s"])


def test_a_resumed_timer_continues_and_reports_in_order():
    timer = StageTimer({"sampling": {"wall_s": 2.0, "cpu_s": 1.5}})
    with timer.stage("fit"):
        pass
    with timer.stage("sampling"):
        pass
    assert list(timer.wall()) == ["sampling", "fit"]  # the order they first ran
    assert timer.wall(("fit",)).keys() == {"fit"} and timer.wall()["sampling"] >= 2.0
    assert timer.to_dict()["sampling"]["cpu_s"] >= 1.5
    line = timer.summary()
    assert line.startswith("time per stage, wall / CPU s: sampling 2.0 / 1.5") and "total" in line


def test_a_failing_stage_is_not_counted_and_the_error_comes_through():
    timer = StageTimer()
    with pytest.raises(KeyError), timer.stage("export"):
        raise KeyError("boom")
    assert "export" not in timer.to_dict()
