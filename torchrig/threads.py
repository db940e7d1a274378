"""CPU threads for a stage: ``num_threads`` settings (``"auto"``, a count, or 0) and :func:`cpu_threads`.

``"auto"`` (every stage's default) is every core the process may run on (``os.sched_getaffinity``: a container's
or ``taskset``'s CPU set, not the machine's count), capped by ``OMP_NUM_THREADS`` when that is set to a positive
integer (the usual way to give a process fewer threads), less the cores other processes keep busy (the 1-minute
load average beyond this process, :func:`idle_cores`): the stages' parallel regions are short, and a thread that
waits for a descheduled sibling at every one of them costs more than it brings. On a 2-core machine with a load
average near 10, a 1,728-vertex refine took 12 CPU s on one thread and several times that on two.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Literal

import torch

__all__ = ["Threads", "available_cores", "idle_cores", "resolve_threads", "is_threads", "THREADS_HELP", "cpu_threads"]

#: a ``num_threads`` setting: ``"auto"``, or a count (0: leave torch's setting)
Threads = int | Literal["auto"]

#: the expected value, for a config error
THREADS_HELP = "'auto' (every idle core the process may use) or an integer in [0, 4096] (0: torch's setting)"


def available_cores() -> int:
    """The cores this process may run on (``os.sched_getaffinity``; ``os.cpu_count`` where that is missing)."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        n = os.cpu_count() or 1
    return max(1, n)


def idle_cores(cores: int) -> int:
    """Of ``cores``, those not kept busy by other processes: ``cores + 1 - load`` (the 1-minute load average
    counts this process too), at least 1; ``cores`` where the load average is unknown."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        return cores
    return max(1, min(cores, cores + 1 - round(load)))


def resolve_threads(n: Threads) -> int:
    """The thread count a setting means: ``"auto"`` -> :func:`available_cores`, capped by a positive integer
    ``OMP_NUM_THREADS`` and by :func:`idle_cores`; a count as it is (0: leave torch's setting)."""
    if n != "auto":
        return int(n)
    cores = available_cores()
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        cores = min(cores, int(env))
    return idle_cores(cores)


def is_threads(n: object) -> bool:
    """True for a valid ``num_threads`` setting (see :data:`THREADS_HELP`)."""
    if n == "auto":
        return True
    return isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= 4096


@contextmanager
def cpu_threads(n: Threads, device: torch.device | str) -> Iterator[None]:
    """Run CPU work on ``n`` intra-op threads (``"auto"``: :func:`resolve_threads`; 0: leave torch's setting),
    restored afterwards. A CUDA device leaves the setting alone (the host only launches kernels).

    Results do not depend on the count beyond rounding: torch splits reductions differently with more threads,
    so sums may differ in the last bits (the pipeline's test converts a rig on 1 and on 2 threads and
    compares the metrics).
    """
    k = resolve_threads(n)
    if torch.device(device).type != "cpu" or k <= 0 or k == torch.get_num_threads():
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(k)
    try:
        yield
    finally:
        torch.set_num_threads(old)
