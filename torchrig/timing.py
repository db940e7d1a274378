"""Wall and CPU seconds per stage of a run: :class:`StageTimer` (``metrics.json`` ``timing``, the log, TensorBoard).

CPU seconds are the process's (``time.process_time``: user + system of every thread), so a stage on ``n`` busy
threads shows up to ``n`` times its wall seconds; on a loaded machine wall grows while CPU stays the work done.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch

__all__ = ["StageTimer"]

log = logging.getLogger("torchrig")


class StageTimer:
    """Accumulates ``{stage: {"wall_s", "cpu_s"}}``; a stage timed twice (a resumed run) adds up.

    Args:
        start: a previous ``to_dict()`` to continue from (a resumed run's checkpoint), or None.
        device: the run's device; on CUDA each stage ends with ``torch.cuda.synchronize()`` so that its queued
            kernels count in its own seconds.
        on_done: called ``on_done(stage, wall_s, cpu_s)`` with a stage's totals after each timed block.
    """

    def __init__(
        self,
        start: dict[str, dict[str, float]] | None = None,
        device: str | torch.device = "cpu",
        on_done: Callable[[str, float, float], None] | None = None,
    ) -> None:
        self.times: dict[str, dict[str, float]] = {k: dict(v) for k, v in (start or {}).items()}
        self.cuda = torch.device(device).type == "cuda"
        self.on_done = on_done

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the block as stage ``name`` (logged when it starts and when it ends)."""
        log.info("stage %s ...", name)
        w0, c0 = time.perf_counter(), time.process_time()
        yield
        if self.cuda:
            torch.cuda.synchronize()
        t = self.times.setdefault(name, {"wall_s": 0.0, "cpu_s": 0.0})
        t["wall_s"] += time.perf_counter() - w0
        t["cpu_s"] += time.process_time() - c0
        log.info("stage %s done in %.2f s (CPU %.2f s)", name, t["wall_s"], t["cpu_s"])
        if self.on_done is not None:
            self.on_done(name, t["wall_s"], t["cpu_s"])

    def wall(self, names: tuple[str, ...] | None = None) -> dict[str, float]:
        """``{stage: wall seconds}`` of the stages ``names`` (default all, in the order they first ran)."""
        return {k: v["wall_s"] for k, v in self.times.items() if names is None or k in names}

    def to_dict(self) -> dict[str, dict[str, float]]:
        """``{stage: {"wall_s", "cpu_s"}}``, plain floats (JSON, checkpoints)."""
        return {k: {"wall_s": float(v["wall_s"]), "cpu_s": float(v["cpu_s"])} for k, v in self.times.items()}

    def summary(self) -> str:
        """One line: ``time per stage, wall / CPU s: sampling 1.2 / 1.1, fit ...; total W / C``."""
        parts = [f"{k} {v['wall_s']:.1f} / {v['cpu_s']:.1f}" for k, v in self.times.items()]
        tw = sum(v["wall_s"] for v in self.times.values())
        tc = sum(v["cpu_s"] for v in self.times.values())
        return f"time per stage, wall / CPU s: {', '.join(parts)}; total {tw:.1f} / {tc:.1f}"
