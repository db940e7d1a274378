"""torchrig.bench.common: a result's key, a table cell, a Markdown table.

(Not ``test_common.py``: pytest imports test files by basename and ``tests/refine/test_common.py`` has it.)
"""

from __future__ import annotations

import math

import pytest

from torchrig.bench.common import cell, md_table, ok, result_key


def test_result_key_is_the_file_name_of_a_result():
    assert result_key("biped", "ssds", "grid", 4) == "biped.ssds.grid.H4"
    assert result_key("a", "b", "c", 0).endswith(".H0")
    assert result_key("x", "m", "s", 1) != result_key("x", "m", "s", 10)


def test_ok_needs_a_result_without_an_error():
    assert ok({"rmse": 1.0})
    assert ok({})
    assert not ok(None)
    assert not ok({"error": "boom", "rmse": 1.0})


@pytest.mark.parametrize(
    ("x", "kw", "want"),
    [
        (1.23456, {}, "1.235"),
        (2, {"fmt": "d"}, "2"),
        (0.5, {"fmt": ".1f", "unit": " s"}, "0.5 s"),
        (float("nan"), {"unit": " s"}, "-"),
        (None, {}, "-"),
        (math.inf, {"fmt": ".1f"}, "inf"),
        (0.0, {}, "0.000"),  # zero is a value, not a missing one
    ],
)
def test_cell(x, kw, want):
    assert cell(x, **kw) == want


def test_cell_refuses_a_format_its_value_cannot_take():
    with pytest.raises(ValueError):
        cell("text", ".3f")


def test_md_table_has_a_header_a_rule_and_one_line_per_row():
    text = md_table(["case", "rmse"], [["a", "1.0"], ["b", "-"]])
    lines = text.split("\n")
    assert lines == ["| case | rmse |", "|---|---|", "| a | 1.0 |", "| b | - |"]
    assert all(line.count("|") == 3 for line in lines)


def test_md_table_without_rows_is_its_header():
    assert md_table(["only"], []) == "| only |\n|---|"
