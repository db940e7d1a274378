"""Fixtures shared by several test modules, and the ``numeric`` marker of the numerically sensitive stages."""

from pathlib import Path

import pytest
import torch

TESTS = Path(__file__).resolve().parent
#: test folders whose results depend on floating-point rounding: marked ``numeric``, which ``.ci/run`` runs a
#: second time under ``MKL_CBWR=COMPATIBLE`` (the rounding another CPU gives)
NUMERIC_FOLDERS = ("fit", "refine", "sampling", "controller")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        path = Path(str(item.fspath)).resolve()
        if path.is_relative_to(TESTS) and path.relative_to(TESTS).parts[0] in NUMERIC_FOLDERS:
            item.add_marker(pytest.mark.numeric)


@pytest.fixture
def one_thread():
    """Small tensors on a shared 2-core machine: one intra-op thread is much faster (restored afterwards)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
