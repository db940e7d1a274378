"""torchrig.threads: what ``num_threads: auto`` resolves to, and cpu_threads (the count inside the block, restored
afterwards, errors included)."""

import os

import pytest
import torch

from torchrig import threads
from torchrig.threads import cpu_threads

CPU = torch.device("cpu")


@pytest.fixture
def two_threads():
    n = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(n)


def test_the_block_runs_on_n_threads_and_the_setting_comes_back(two_threads):
    with cpu_threads(1, CPU):
        assert torch.get_num_threads() == 1
        with cpu_threads(2, CPU):  # nested
            assert torch.get_num_threads() == 2
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2


def test_zero_the_same_count_and_other_devices_leave_the_setting(two_threads):
    for n, dev in ((0, CPU), (-3, CPU), (2, CPU), (1, torch.device("cuda")), (1, torch.device("meta"))):
        with cpu_threads(n, dev):
            assert torch.get_num_threads() == 2
        assert torch.get_num_threads() == 2


def test_the_setting_is_restored_when_the_block_raises(two_threads):
    with pytest.raises(KeyError), cpu_threads(1, CPU):
        raise KeyError("boom")
    assert torch.get_num_threads() == 2


@pytest.fixture
def machine(monkeypatch):
    """An 8-core affinity set, no OMP_NUM_THREADS; the load average set by the test."""
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)), raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)

    def load(x: float) -> None:
        monkeypatch.setattr(os, "getloadavg", lambda: (x, x, x))

    return load


def test_auto_is_every_idle_core_the_process_may_use(machine, monkeypatch):
    machine(1.0)  # this process alone
    assert threads.available_cores() == 8 and threads.resolve_threads("auto") == 8
    machine(4.2)  # three other busy processes
    assert threads.resolve_threads("auto") == 5
    machine(30.0)  # saturated: one thread
    assert threads.resolve_threads("auto") == 1
    machine(1.0)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # a cap given to the process
    assert threads.resolve_threads("auto") == 3
    assert threads.resolve_threads(6) == 6 and threads.resolve_threads(0) == 0  # counts as they are


def test_settings_are_validated_and_cpu_threads_restores_torch():
    assert threads.is_threads("auto") and threads.is_threads(0) and threads.is_threads(4096)
    assert not any(threads.is_threads(x) for x in (-1, 4097, True, 2.0, "all", None))
    before = torch.get_num_threads()
    target = 1 if before != 1 else 2
    with threads.cpu_threads(target, "cpu"):
        assert torch.get_num_threads() == target
    assert torch.get_num_threads() == before
    with threads.cpu_threads(0, "cpu"):  # 0: torch's own setting
        assert torch.get_num_threads() == before
