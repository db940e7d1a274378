"""Repeated warnings: one console line per kind (count, worst value), every one in the log file."""

from __future__ import annotations

import logging
import warnings

import pytest

from torchrig import cli
from torchrig.messages import collect_warnings, kind_of, value_of


def _mixamo_like(n: int = 120) -> None:
    for j in range(n):
        warnings.warn(
            f"a.glb: animation 'mixamo.com': the translation channel of joint 'mixamorig:Bone{j}' (node {j + 3}) moves "
            f"it away from its rest translation (max deviation {0.5 + j % 7 * 1.25:.3g}); dropped",
            UserWarning,
            stacklevel=2,
        )
    warnings.warn("a.glb: mesh 'Body': morph targets (default weights 0) ignored", UserWarning, stacklevel=2)


def test_kind_blanks_names_and_numbers_and_the_value_is_the_measured_one():
    a = "joint 'Hips' (node 3): max deviation 12.3; dropped"
    b = "joint 'Spine' (node 14): max deviation 0.5; dropped"
    assert kind_of(a) == kind_of(b) == "joint '…' (node #): max deviation #; dropped"
    assert value_of(a) == 12.3 and value_of(b) == 0.5  # the decimal value, not the node index
    assert value_of("3 of 40 vertices in no group") == 40.0 and value_of("no number") is None
    assert value_of("joint 'bone.001' moved") is None  # numbers inside a quoted name are not values


def test_repeated_warnings_become_one_line_per_kind_and_all_go_to_the_log(tmp_path, caplog):
    log_file = tmp_path / "convert.log"
    with caplog.at_level(logging.WARNING, logger="torchrig"), collect_warnings(log_file) as wl:
        _mixamo_like()
    assert len(wl.records) == 121
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3, lines  # two kinds, and where the full list is
    assert lines[0].startswith("warning x120 (UserWarning, worst 8): ") and "max deviation 8)" in lines[0]
    assert lines[1] == "warning: a.glb: mesh 'Body': morph targets (default weights 0) ignored"
    assert "121 warnings in 2 kinds" in lines[2] and str(log_file) in lines[2]
    full = log_file.read_text().splitlines()
    assert len(full) == 121 and "mixamorig:Bone119" in full[119] and "test_messages.py" in full[0]


def test_warnings_are_kept_when_the_block_raises(tmp_path):
    log_file = tmp_path / "w.log"
    with pytest.raises(RuntimeError), collect_warnings(log_file):
        warnings.warn("before the error 1.5", UserWarning, stacklevel=1)
        raise RuntimeError("boom")
    assert "before the error 1.5" in log_file.read_text()


def test_the_cli_prints_one_line_per_kind_and_writes_each_to_log(tmp_path, monkeypatch, caplog):
    import torchrig.report.inspect as inspect_mod

    def noisy(asset, fps=30.0):
        _mixamo_like(50)
        return {}

    monkeypatch.setattr(inspect_mod, "inspect_asset", noisy)
    monkeypatch.setattr(inspect_mod, "format_inspection", lambda info: "inspected")
    monkeypatch.setattr(inspect_mod, "unreadable_reason", lambda info: None)  # the stand-in asset reads
    log_file = tmp_path / "inspect.log"
    with caplog.at_level(logging.WARNING, logger="torchrig"):
        assert cli.main(["--log", str(log_file), "inspect", "whatever.glb"]) == 0
    err = "\n".join(r.getMessage() for r in caplog.records)
    assert err.count("warning x50") == 1 and err.count("mixamorig") == 1
    assert len(log_file.read_text().splitlines()) == 51
