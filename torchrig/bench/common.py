"""What the benchmark's report modules share: a result's key, a table cell, a Markdown table."""

from __future__ import annotations

import math

__all__ = ["result_key", "ok", "cell", "md_table"]


def result_key(case: str, method: str, sampling: str, helpers: int) -> str:
    """A ``method`` or ``convert`` job's result key (and file name): ``<case>.<method>.<sampling>.H<helpers>``."""
    return f"{case}.{method}.{sampling}.H{helpers}"


def ok(res: dict | None) -> bool:
    """A result that exists and did not fail."""
    return res is not None and "error" not in res


def cell(x, fmt: str = ".3f", unit: str = "") -> str:
    """A number as a table cell: ``-`` for a missing or NaN value."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, fmt) + unit


def md_table(head: list[str], rows: list[list[str]]) -> str:
    """A Markdown table of ``head`` and ``rows`` (cells as strings)."""
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)
