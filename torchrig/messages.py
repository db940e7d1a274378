"""Repeated warnings, summarised: one console line per kind (a count and the worst value), the full list in a log.

A real asset can raise the same warning a hundred times (a Mixamo clip: one per joint whose translation channel
moves). :func:`collect_warnings` records every warning raised in its block; on leaving it writes each one, with
where it was raised, to a log file (when given) and logs one line per *kind* on the ``torchrig`` logger:

    warning x120 (worst 12.3): <the message with the worst value>

A kind is the message with its quoted names and its numbers blanked (``'mixamorig:Hips'`` and ``'Spine'``,
``3`` and ``12.3`` make one kind), plus the warning's category. A message's value is its largest number written
with a decimal point or an exponent (a measured value, not an index), else its last number; the worst is the
largest. This module imports nothing heavy.
"""

from __future__ import annotations

import logging
import re
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["WarningKind", "WarningLog", "collect_warnings", "kind_of", "value_of"]

log = logging.getLogger("torchrig")

_QUOTED = re.compile(r"'[^']*'|\"[^\"]*\"")
_NUMBER = re.compile(r"(?<![\w.])[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?(?![\w])")


def kind_of(message: str) -> str:
    """The message with quoted names as ``'…'`` and numbers as ``#``: warnings of one kind share it."""
    return _NUMBER.sub("#", _QUOTED.sub("'…'", message))


def value_of(message: str) -> float | None:
    """The message's value: its largest number with a decimal point or exponent, else its last number, else None."""
    text = _QUOTED.sub("", message)
    nums = _NUMBER.findall(text)
    floats = [float(n) for n in nums if any(c in n for c in ".eE")]
    if floats:
        return max(floats, key=abs)
    return float(nums[-1]) if nums else None


@dataclass
class WarningKind:
    """Warnings of one kind: ``count``, the ``worst`` message (largest value, else the first) and its ``value``."""

    kind: str
    category: str
    count: int = 0
    worst: str = ""
    value: float | None = None

    def line(self) -> str:
        """``warning x<count> (worst <value>): <worst message>`` (a single warning: its message alone)."""
        if self.count == 1:
            return f"warning: {self.worst}"
        worst = f", worst {self.value:.4g}" if self.value is not None else ""
        return f"warning x{self.count} ({self.category}{worst}): {self.worst}"


@dataclass
class WarningLog:
    """Every warning recorded (``records``: ``warnings.WarningMessage``), and their kinds in order of appearance."""

    records: list = field(default_factory=list)

    def kinds(self) -> list[WarningKind]:
        out: dict[tuple[str, str], WarningKind] = {}
        for r in self.records:
            msg, cat = str(r.message), r.category.__name__
            k = out.setdefault((kind_of(msg), cat), WarningKind(kind_of(msg), cat))
            k.count += 1
            v = value_of(msg)
            if not k.worst or (v is not None and (k.value is None or abs(v) > abs(k.value))):
                k.worst, k.value = msg, v
        return list(out.values())

    def full_lines(self) -> list[str]:
        """One line per warning: ``<file>:<line>: <Category>: <message>``."""
        return [f"{r.filename}:{r.lineno}: {r.category.__name__}: {r.message}" for r in self.records]


@contextmanager
def collect_warnings(log_file: str | Path | None = None) -> Iterator[WarningLog]:
    """Record every warning of the block; then append them all to ``log_file`` (if given) and log one line per
    kind on the ``torchrig`` logger (module docstring). Warnings are recorded even when the block raises."""
    wl = WarningLog()
    try:
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            try:
                yield wl
            finally:
                wl.records = list(rec)
    finally:
        if wl.records:
            if log_file is not None:
                try:
                    with open(log_file, "a", encoding="utf-8") as f:
                        f.write("".join(f"{line}\n" for line in wl.full_lines()))
                except OSError as e:
                    log.error("cannot write the warnings to %s: %s", log_file, e.strerror)
            for k in wl.kinds():
                log.warning("%s", k.line())
            if log_file is not None and len(wl.records) > len(wl.kinds()):
                log.warning("%d warnings in %d kinds; each one is in %s", len(wl.records), len(wl.kinds()), log_file)
