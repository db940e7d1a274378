"""CPU threads for a stage: :func:`cpu_threads` sets torch's intra-op thread count for a block of work."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["cpu_threads"]


@contextmanager
def cpu_threads(n: int, device: torch.device) -> Iterator[None]:
    """Run CPU work on ``n`` intra-op threads (``n = 0``: leave torch's setting), restored afterwards.

    The fit's tensors are small to medium (``(V, C, C)``, ``(Q, H, ...)``): thread hand-offs cost
    more than the arithmetic, and on a shared 2-core machine two threads ran a 16k-vertex fit about
    6x slower in CPU time than one.
    """
    if device.type != "cpu" or n <= 0 or n == torch.get_num_threads():
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
