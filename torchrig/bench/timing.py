"""Runtime cost per frame: the source rig against the converted rig, measured together in one process.

The machine is shared and noisy, so absolute times are only indicative; what the benchmark reports
is the **ratio** source / converted, with every candidate timed round-robin in the same loop (one call
of each per round, after a warm-up call of each), medians over the rounds. Timed calls:

- ``source``: ``source.deform(rotations)`` (torch, no autograd);
- ``converted_torch``: the controller forward and LBS over ``J + H`` bones with ``K`` influences
  (``rig.deform(rotations, *module(rotations))``, torch, no autograd);
- ``converted_runtime``: :meth:`torchrig.runtime.RuntimeRig.deform` on the exported files
  (onnxruntime for the controller, numpy for the node transforms and LBS), what an engine would run.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch

from torchrig.errors import InputError

__all__ = ["round_robin", "runtime_cost"]


def round_robin(
    calls: dict[str, Callable[[], object]],
    min_rounds: int = 5,
    min_seconds: float = 0.5,
    max_rounds: int = 1000,
) -> dict[str, dict]:
    """Time every call once per round until ``min_rounds`` rounds and ``min_seconds`` in total have passed.

    Returns:
        ``{name: {"median": s, "best": s, "rounds": n}}`` per call (seconds per call).
    """
    if min_rounds < 1 or max_rounds < min_rounds:
        raise InputError(f"round_robin: need 1 <= min_rounds <= max_rounds, got {min_rounds}, {max_rounds}")
    for f in calls.values():  # warm-up: first-call allocations, lazy imports, onnxruntime's first run
        f()
    times: dict[str, list[float]] = {k: [] for k in calls}
    start, rounds = time.perf_counter(), 0
    while rounds < min_rounds or (time.perf_counter() - start < min_seconds and rounds < max_rounds):
        for k, f in calls.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
        rounds += 1
    return {k: {"median": statistics.median(v), "best": min(v), "rounds": len(v)} for k, v in times.items()}


def runtime_cost(
    source,
    rig,
    module,
    poses,
    runtime=None,
    batches: tuple[int, ...] = (1, 256),
    min_rounds: int = 5,
    min_seconds: float = 0.5,
) -> dict:
    """Per-frame cost of the source and the converted rig at each batch size.

    Args:
        source: the source :class:`~torchrig.deformers.base.Deformer`.
        rig, module: the converted rig and its controller module (None without helpers).
        poses: ``(N, J, 4)`` poses, ``N >= max(batches)``; batch ``b`` uses the first ``b``.
        runtime: optional :class:`torchrig.runtime.RuntimeRig` of the exported files.
        batches: batch sizes.
        min_rounds, min_seconds: see :func:`round_robin`.

    Returns:
        ``{str(batch): {"ms_per_frame": {call: ms}, "rounds": n, "ratio": {call: source / call}}}``.
    """
    if poses.shape[0] < max(batches):
        raise InputError(f"runtime_cost: need at least {max(batches)} poses, got {poses.shape[0]}")
    out = {}
    for b in batches:
        p = poses[:b].to(source.bind_vertices).contiguous()
        p_np = p.double().cpu().numpy()

        def src(p=p):
            with torch.no_grad():
                return source.deform(p)

        def conv(p=p):
            with torch.no_grad():
                return rig.deform(p, *module(p)) if module is not None and rig.num_helpers else rig.deform(p)

        calls = {"source": src, "converted_torch": conv}
        if runtime is not None:
            calls["converted_runtime"] = lambda p_np=p_np: runtime.deform(p_np)
        t = round_robin(calls, min_rounds=min_rounds, min_seconds=min_seconds)
        ms = {k: 1e3 * v["median"] / b for k, v in t.items()}
        out[str(b)] = {
            "ms_per_frame": ms,
            "rounds": t["source"]["rounds"],
            "ratio": {k: ms["source"] / v for k, v in ms.items() if k != "source"},
        }
    return out
