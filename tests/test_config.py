"""The conversion config schema: every shipped config loads, overrides and errors name the key."""

import dataclasses
from pathlib import Path

import pytest
import torch
import yaml

from torchrig.config import MAX_BUDGET, ConfigError, TrainConfig, dump_config, load_config
from torchrig.controller import ControllerConfig, LassoController
from torchrig.fit.ssds_config import SSDSConfig
from torchrig.io.blender_build import BENCH_RIGS
from torchrig.refine import RefineConfig

CONFIGS = sorted((Path(__file__).parent.parent / "configs").glob("*.yaml"))


def test_configs_exist_for_demos_and_assets():
    names = {p.stem for p in CONFIGS}
    assert {"branched", "cylinder", "psd_arm", "muscle_leg", "big_arm", "riggedsimple_dqs"} <= names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_config_loads_and_round_trips(path, tmp_path):
    cfg = load_config(path)
    assert isinstance(cfg, TrainConfig)
    if cfg.source.path and cfg.source.kind == "blender":  # built by scripts/build_blender_rigs.py, not shipped
        rigs = Path(__file__).parent.parent / "runs" / "blender_rigs"
        built = {rigs / f"{n}.blend" for n in BENCH_RIGS}
        assert Path(cfg.source.path) in built, f"{path.name}: source.path is no rig the script builds"
    elif cfg.source.path:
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
        ("fit.max_helpers=two", r"'fit\.max_helpers' expects int \| 'auto', got 'two'"),
        ("sampling.method=sobol", r"'sampling\.method' must be one of"),
        ("controller.alpha=fast", r"controller\.alpha must be a finite number >= 0 or 'cv', got 'fast'"),
        ("sampling.budget=0", r"sampling\.budget must be an integer in \[1, 10000\].*got 0$"),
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


# every probe of issue 9 that used to give a traceback, or to fail only after the whole fit: each is refused
# on loading with the key, the expected and the actual value (today's code accepted all but the last two)
@pytest.mark.parametrize(
    "override, match",
    [
        ("run.checkpoint_every=0", r"run\.checkpoint_every must be an integer >= 1.*got 0$"),
        ("fit.device=bogus", r"run\.device must be 'cpu', 'cuda' or 'cuda:<index>', got 'bogus' \(fit\.device is"),
        ("run.device=tpu", r"run\.device must be 'cpu', 'cuda' or 'cuda:<index>', got 'tpu'"),
        ("sampling.test_poses=0", r"sampling\.test_poses must be an integer in \[1, 20000\], got 0$"),
        ("export.fps=0", r"export\.fps must be a number in \(0, 10000\], got 0\.0$"),
        ("refine.lr=nan", r"refine\.lr must be a finite number > 0, got nan$"),
        ("refine.lr=.inf", r"refine\.lr must be a finite number > 0, got inf$"),
        ("refine.iterations=-1", r"refine\.iterations must be an integer in \[0, 1e7\], got -1$"),
        ("refine.batch_poses=-3", r"refine\.batch_poses must be an integer >= 0.*got -3$"),
        ("refine.num_threads=-1", r"refine\.num_threads must be .auto. .*or an integer in \[0, 4096\].*got -1$"),
        ("fit.num_threads=-1", r"fit\.num_threads must be .auto. .*or an integer in \[0, 4096\].*got -1$"),
        ("sampling.budget=1000000000", r"sampling\.budget must be an integer in \[1, 10000\].*got 1000000000$"),
        ("sampling.per_joint=0", r"sampling\.per_joint must be an integer in \[1, 1000\], got 0$"),
        ("sampling.test_seed=0", r"sampling\.test_seed must differ from run\.seed \(0\).*got 0$"),
        ("sampling.baked_test_fraction=1", r"sampling\.baked_test_fraction must be in \(0, 1\), got 1\.0$"),
        ("run.seed=-1", r"run\.seed must be an integer in \[0, 2\^63\), got -1$"),
        ("run.name=''", r"run\.name must be a non-empty name.*got ''$"),
        ("run.name=a/b", r"run\.name must be a non-empty name.*got 'a/b'$"),
        ("source.demo=nope", r"source\.demo must be one of \['big_arm'.*got 'nope'$"),
        ("source.delta_mush_step=0", r"source\.delta_mush_step must be in \(0, 1\], got 0\.0$"),
        ("controller.degree=0", r"controller\.degree must be an integer in \[1, 4\], got 0$"),
        ("controller.tol=0", r"controller\.tol must be a finite number > 0, got 0\.0$"),
        ("controller.cv_folds=1", r"controller\.cv_folds must be an integer in \[2, 100\], got 1$"),
        ("controller.alpha=-1", r"controller\.alpha must be a finite number >= 0 or 'cv', got -1\.0$"),
        ("fit.max_influences=0", r"fit\.max_influences must be an integer in \[1, 64\], got 0$"),
        ("fit.helper_lr=nan", r"fit\.helper_lr must be null or a number > 0, got nan$"),
        ("fit.tol=.inf", r"fit\.tol must be a finite number >= 0, got inf$"),
        ("fit.seed=-5", r"fit\.seed must be an integer in \[0, 2\^63\), got -5$"),
    ],
)
def test_out_of_range_values_name_key_expected_and_actual(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, [override])


def test_cuda_without_a_gpu_is_a_config_error(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for key in ("fit.device", "run.device"):
        with pytest.raises(ConfigError, match=r"run\.device is 'cuda' but no CUDA GPU is available"):
            load_config(None, [f"{key}=cuda"])


def test_budget_limit_is_documented_and_inclusive():
    assert load_config(None, [f"sampling.budget={MAX_BUDGET}"]).sampling.budget == MAX_BUDGET
    with pytest.raises(ConfigError, match="MAX_BUDGET"):
        load_config(None, [f"sampling.budget={MAX_BUDGET + 1}"])


def test_defaults_are_valid_and_validate_checks_a_programmatic_config():
    cfg = TrainConfig()
    cfg.validate()
    cfg.refine.iterations = -1
    with pytest.raises(ConfigError, match=r"refine\.iterations"):
        cfg.validate()


def test_old_fit_device_and_dtype_keys_move_to_run(tmp_path):
    cfg = load_config(None, ["fit.dtype=float64", "fit.device=cpu"])
    assert cfg.run.dtype == "float64" and cfg.run.device == "cpu"
    assert cfg.fit_config().dtype == "float64" and cfg.fit_config().device == "cpu"
    old = tmp_path / "old.yaml"  # a config file written before run.dtype existed
    old.write_text(yaml.safe_dump({"fit": {"dtype": "float64", "max_helpers": 1}}))
    cfg = load_config(old)
    assert cfg.run.dtype == "float64" and cfg.fit.max_helpers == 1
    dumped = yaml.safe_load(dump_config(cfg))
    assert "dtype" not in dumped["fit"] and "device" not in dumped["fit"] and dumped["run"]["dtype"] == "float64"
    with pytest.raises(ConfigError, match=r"fit\.dtype='float64' \(read as run\.dtype\) disagrees"):
        load_config(None, ["run.dtype=float32", "fit.dtype=float64"])
    cfg = TrainConfig()
    cfg.fit.dtype = "float64"  # a programmatic config setting the old field: refused, not silently ignored
    with pytest.raises(ConfigError, match=r"fit\.dtype is 'float64' but run\.dtype is 'float32'"):
        cfg.validate()


def test_each_component_owns_its_config_and_its_defaults():
    cfg = TrainConfig()
    assert type(cfg.fit) is SSDSConfig and type(cfg.controller) is ControllerConfig
    assert type(cfg.refine) is RefineConfig
    # one set of defaults: the controller built from nothing, from the config, and from keywords agree
    plain, from_cfg = LassoController(), LassoController(cfg.controller)
    for f in dataclasses.fields(ControllerConfig):
        assert getattr(plain, f.name) == getattr(from_cfg, f.name) == getattr(cfg.controller, f.name), f.name
    assert plain.fit_intercept is False and plain.max_iter == 5000
    assert LassoController(alpha=0.1, degree=1).config == dataclasses.replace(ControllerConfig(), alpha=0.1, degree=1)
    with pytest.raises(ConfigError, match=r"LassoController\.degree must be an integer in \[1, 4\], got 0"):
        LassoController(degree=0)
    with pytest.raises(TypeError, match="unknown settings"):
        LassoController(alphas=1)
    with pytest.raises(ConfigError, match=r"RefineConfig\.batch_poses"):
        RefineConfig(batch_poses=-1).validate()
