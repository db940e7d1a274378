"""Typed config machinery: unknown keys, wrong types, overrides."""

from dataclasses import dataclass, field
from typing import Literal

import pytest
import torch

from torchrig.configtools import (
    ConfigError,
    apply_overrides,
    check_device,
    check_fields,
    from_dict,
    is_int,
    is_number,
    load_yaml,
    to_dict,
)


@dataclass
class Inner:
    n: int = 3
    x: float = 0.5
    mode: Literal["a", "b"] = "a"
    alpha: float | str = "cv"
    path: str | None = None

    def validate(self):
        if self.n < 0:
            raise ValueError(f"inner.n must be >= 0, got {self.n}")


@dataclass
class Outer:
    inner: Inner = field(default_factory=Inner)
    flag: bool = False

    def validate(self):  # the root validates its sections (from_dict calls the root's validate only)
        self.inner.validate()


def test_defaults_and_round_trip():
    cfg = from_dict(Outer, {})
    assert cfg == Outer()
    assert from_dict(Outer, to_dict(cfg)) == cfg


def test_unknown_key_names_key_and_valid_keys():
    with pytest.raises(ConfigError, match=r"unknown key 'inner\.m'.*valid keys here: n, x, mode"):
        from_dict(Outer, {"inner": {"m": 1}}, where="my.yaml")
    with pytest.raises(ConfigError, match="my.yaml"):
        from_dict(Outer, {"bogus": 1}, where="my.yaml")


@pytest.mark.parametrize(
    "data, match",
    [
        ({"inner": {"n": "three"}}, r"'inner\.n' expects an integer, got 'three'"),
        ({"inner": {"n": 2.5}}, r"'inner\.n' expects an integer"),
        ({"inner": {"n": True}}, r"'inner\.n' expects an integer"),
        ({"inner": {"x": "abc"}}, r"'inner\.x' expects a number"),
        ({"inner": {"mode": "c"}}, r"'inner\.mode' must be one of 'a' \| 'b', got 'c'"),
        ({"flag": "yes"}, r"'flag' expects true or false"),
        ({"inner": 5}, r"'inner' is a section"),
        ({"inner": {"n": -1}}, r"inner\.n must be >= 0"),
    ],
)
def test_wrong_types_are_errors(data, match):
    with pytest.raises(ConfigError, match=match):
        from_dict(Outer, data)


def test_coercions():
    cfg = from_dict(Outer, {"inner": {"x": 2, "alpha": 0.1, "path": None}})
    assert cfg.inner.x == 2.0 and isinstance(cfg.inner.x, float)
    assert cfg.inner.alpha == 0.1
    assert from_dict(Outer, {"inner": {"x": "1e-3"}}).inner.x == 1e-3  # YAML reads 1e-3 as a string


def test_overrides():
    data = apply_overrides(
        {"inner": {"n": 1}}, ["inner.x=0.25", "flag=true", "inner.alpha=cv", "inner.path=a/b"], Outer
    )
    cfg = from_dict(Outer, data)
    assert cfg.inner.n == 1 and cfg.inner.x == 0.25 and cfg.flag is True and cfg.inner.path == "a/b"
    with pytest.raises(ConfigError, match=r"unknown key 'inner\.nn'"):
        apply_overrides({}, ["inner.nn=2"], Outer)
    with pytest.raises(ConfigError, match="expected key=value"):
        apply_overrides({}, ["inner.n"], Outer)
    with pytest.raises(ConfigError, match="not a section"):
        apply_overrides({}, ["flag.x=1"], Outer)


def test_load_yaml_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_yaml(bad)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping at the top level"):
        load_yaml(lst)


def test_only_the_root_is_validated_by_from_dict():
    calls = []

    @dataclass
    class Counted:
        n: int = 0

        def validate(self):
            calls.append("counted")

    @dataclass
    class Root:
        a: Counted = field(default_factory=Counted)

        def validate(self):
            calls.append("root")
            self.a.validate()

    from_dict(Root, {"a": {"n": 1}})
    assert calls == ["root", "counted"]  # once each: the root decides


def test_range_checks_name_key_expected_and_actual():
    @dataclass
    class S:
        lr: float = 0.1

    assert is_number(1) and is_number(0.5, 0, 1) and not is_number(True) and not is_number(float("nan"))
    assert not is_number(float("inf")) and not is_number(0.0, 0, lo_open=True) and not is_number("1")
    assert is_int(3, 0, 3) and not is_int(3.0) and not is_int(False) and not is_int(4, 0, 3)
    check_fields("opt", S(), [("lr", True, "> 0")])
    with pytest.raises(ConfigError, match=r"^opt\.lr must be > 0, got nan$"):
        check_fields("opt", S(float("nan")), [("lr", False, "> 0")])


def test_check_device(monkeypatch):
    check_device("run.device", "cpu")
    for bad in ("bogus", "mps", 3, ""):
        with pytest.raises(ConfigError, match=r"run\.device must be 'cpu', 'cuda' or 'cuda:<index>'"):
            check_device("run.device", bad)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    check_device("run.device", "cuda:0")
    with pytest.raises(ConfigError, match=r"'cuda:3' but only 1 CUDA GPU"):
        check_device("run.device", "cuda:3")
