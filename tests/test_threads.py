"""torchrig.threads.cpu_threads: the thread count inside the block, restored afterwards (errors included)."""

import pytest
import torch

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
