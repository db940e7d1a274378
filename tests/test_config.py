"""The conversion config schema: every shipped config loads, overrides and errors name the key."""

from pathlib import Path

import pytest
import yaml

from torchrig.config import ConfigError, TrainConfig, dump_config, load_config

CONFIGS = sorted((Path(__file__).parent.parent / "configs").glob("*.yaml"))


def test_configs_exist_for_demos_and_assets():
    names = {p.stem for p in CONFIGS}
    assert {"branched", "cylinder", "psd_arm", "muscle_leg", "big_arm", "riggedsimple_dqs"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_config_loads_and_round_trips(path, tmp_path):
    cfg = load_config(path)
    assert isinstance(cfg, TrainConfig)
    if cfg.source.path:
        assert Path(cfg.source.path).is_file(), f"{path.name}: source.path does not exist"
    again = tmp_path / "again.yaml"
    again.write_text(dump_config(cfg))
    assert load_config(again) == cfg


def test_overrides_typed():
    cfg = load_config(None, ["fit.max_helpers=2", "controller.alpha=0.01", "run.name=x", "refine.lr=1e-2"])
    assert cfg.fit.max_helpers == 2 and cfg.controller.alpha == 0.01 and cfg.run.name == "x"
    assert cfg.refine.lr == 0.01
    assert load_config(None, ["controller.alpha=cv"]).controller.alpha == "cv"


@pytest.mark.parametrize(
    "override, match",
    [
        ("fit.max_helper=2", r"unknown key 'fit\.max_helper'"),
        ("fit.max_helpers=two", r"'fit\.max_helpers' expects an integer"),
        ("sampling.method=sobol", r"'sampling\.method' must be one of"),
        ("controller.alpha=fast", r"controller\.alpha must be a number or 'cv'"),
        ("sampling.budget=0", r"sampling\.budget must be >= 1"),
        ("source.kind=gltf", r"source\.path is required"),
        ("bogus=1", r"unknown key 'bogus'"),
    ],
)
def test_bad_values_name_the_key(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, [override])


def test_relative_source_path_is_resolved_against_the_config(tmp_path):
    (tmp_path / "a.glb").write_bytes(b"")
    cfg_file = tmp_path / "sub" / "c.yaml"
    cfg_file.parent.mkdir()
    cfg_file.write_text(yaml.safe_dump({"source": {"kind": "gltf", "path": "../a.glb"}}))
    assert Path(load_config(cfg_file).source.path) == (tmp_path / "a.glb").resolve()
