"""The conversion's stages as functions: typed values, the checkpoint format, and the benchmark composing them."""

from __future__ import annotations

import inspect
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torchrig import stages
from torchrig.config import ConfigError, SamplingConfig, SourceConfig, load_config
from torchrig.controller import ControllerConfig
from torchrig.errors import RunError
from torchrig.fit.ssds_config import SSDSConfig
from torchrig.refine import RefineConfig
from torchrig.stages import Converted, PoseSets, TrainingPoses

ASSETS = Path(__file__).parent / "assets"
SIMPLE = SourceConfig(kind="gltf", path=str(ASSETS / "SimpleSkin.gltf"), deformer="dqs")
SAMPLING = SamplingConfig(budget=24, per_joint=6, test_poses=8)
FIT = SSDSConfig(max_helpers=1, max_rounds=4, max_rounds_per_helper=2)


@pytest.fixture(scope="module")
def source():
    return stages.load_source(SIMPLE)


@pytest.fixture(scope="module")
def sets(source):
    return stages.sample(source, SAMPLING, seed=0)


@pytest.fixture(scope="module")
def fitted(source, sets):
    return stages.fit(source, sets.train, FIT)


def test_load_source_dtype_device_and_missing_file(tmp_path):
    src = stages.load_source(SIMPLE, dtype="float64")
    assert src.bind_vertices.dtype == torch.float64 and src.bind_vertices.device.type == "cpu"
    with pytest.raises(RunError, match="source.path: file not found"):
        stages.load_source(replace(SIMPLE, path=str(tmp_path / "nope.glb")))


def test_sample_gives_typed_sets_and_round_trips_the_checkpoint_format(source, sets):
    assert isinstance(sets.train, TrainingPoses) and sets.train.kind == "two_step"
    assert sets.train.poses.shape == (24, source.num_joints, 4)
    assert sets.train.vertices.shape == (24, source.num_vertices, 3)
    assert sets.test_poses.shape == (8, source.num_joints, 4) and sets.train.dependency is not None
    state = sets.to_state()  # the keys of checkpoints/state.pt["sets"], which evaluate_run reads
    assert set(state) == {"train_poses", "train_vertices", "test_poses", "test_vertices", "dependency", "kind"}
    back = PoseSets.from_state(state)
    assert torch.equal(back.train.poses, sets.train.poses) and torch.equal(back.test_vertices, sets.test_vertices)
    again = stages.sample(source, SAMPLING, seed=0)  # deterministic for a seed
    assert torch.equal(again.train.poses, sets.train.poses) and torch.equal(again.test_poses, sets.test_poses)
    rnd = stages.sample_training(source, SAMPLING, seed=0, method="random")
    assert rnd.kind == "random" and rnd.dependency is None and rnd.poses.shape == sets.train.poses.shape


def test_baked_source_is_split_into_train_and_test(source, tmp_path):
    from torchrig.io.npz import save_baked
    from torchrig.sampling import random_poses

    path = save_baked(tmp_path / "baked.npz", source, random_poses(source.skeleton, 10, seed=5))
    baked = stages.load_source(SourceConfig(kind="npz", path=str(path)))
    sets = stages.sample(baked, SAMPLING, seed=0)
    assert sets.train.kind == "baked" and sets.train.poses.shape[0] == 8 and sets.test_poses.shape[0] == 2
    assert stages.evaluation_sets(baked, sets).keys() == {"train", "test"}  # a baked rig cannot deform clips
    with pytest.raises(RunError, match="too few to split"):
        stages.sample(baked, replace(SAMPLING, baked_test_fraction=0.05), seed=0)


def test_fit_controller_refine_compose_and_predict(source, sets, fitted):
    assert fitted.rig.num_helpers == 1 and fitted.history
    Q, H = sets.train.poses.shape[0], fitted.rig.num_helpers
    assert fitted.motion.translation.shape == (Q, H, 3) and fitted.motion.rotation.shape == (Q, H, 4)
    cfg = ControllerConfig(alpha=0.01)
    module = stages.fit_controller(sets.train.poses, source.skeleton, fitted.rig, fitted.motion, cfg)
    converted = Converted(fitted.rig, module)
    with torch.no_grad():
        direct = fitted.rig.deform(sets.test_poses, *module(sets.test_poses))
    torch.testing.assert_close(stages.predict(fitted.rig, module, sets.test_poses, chunk=30), direct)  # chunked
    held = {"test": (sets.test_poses, sets.test_vertices)}
    before = stages.error_table(converted, held, source.bbox_diagonal())["test"]
    refined = stages.refine(converted, sets.train, RefineConfig(iterations=20), bbox_diagonal=source.bbox_diagonal())
    assert refined.module is not module and refined.rig.num_helpers == 1
    after = stages.error_table(refined, held, source.bbox_diagonal())["test"]
    assert after["rmse"] == after["rmse"] and before["rmse"] > 0
    no_helpers = Converted(replace(fitted.rig), None)
    assert stages.refine(no_helpers, sets.train, RefineConfig()) is no_helpers  # nothing to refine


def test_restore_fit_gives_the_same_rig(fitted):
    again = stages.restore_fit(FIT, fitted.fitter.state_dict())
    assert torch.equal(again.rig.weight_values, fitted.rig.weight_values)
    assert torch.equal(again.motion.translation, fitted.motion.translation) and again.history == fitted.history


def test_stage_preconditions_are_clear_errors(source, sets):
    rnd = stages.sample_training(source, SAMPLING, seed=0, method="random")
    with pytest.raises(ConfigError, match="fit.init_weights is 'dependency' but random training poses"):
        stages.fit(source, rnd, replace(FIT, init_weights="dependency"))
    with pytest.raises(ConfigError, match=r"fit\.init_weights must not be 'dependency' with sampling\.method='random'"):
        load_config(None, ["fit.init_weights=dependency", "sampling.method=random"])
    one = TrainingPoses(sets.train.poses[:1], sets.train.vertices[:1])
    with pytest.raises(RunError, match="at least 2"):
        stages.check_enough_poses(one, source, ControllerConfig(), max_helpers=0)
    few = TrainingPoses(sets.train.poses[:4], sets.train.vertices[:4])
    with pytest.raises(RunError, match="fewer than the controller's"):
        stages.check_enough_poses(few, source, ControllerConfig(), max_helpers=1)


def test_the_benchmark_composes_the_stages_instead_of_reimplementing_them():
    from torchrig.bench import cases, methods, worker

    src = inspect.getsource(methods) + inspect.getsource(cases) + inspect.getsource(worker)
    for private in ("SSDSFitter(", "LassoController(", "select_poses(", "random_sampling(", "write_export(",
                    "inspect.signature", "test_seed ==", "test_seed !=", ".test_seed == "):  # fmt: skip
        assert private not in src, private
    for stage in ("convert_in_memory(", "stages.fit_controller(", "stages.sample_training(",
                  "stages.sample_test(", "stages.clip_sets(", "stages.export(", "stages.error_table("):  # fmt: skip
        assert stage in src, stage
    assert not hasattr(methods, "controller_kwargs")


def test_the_lbs_baseline_is_the_fit_before_its_first_helper(source, sets, fitted):
    cfg = replace(FIT, candidates=4)  # the same weight candidates with and without helpers
    res = stages.fit(source, sets.train, cfg)
    fresh = stages.fit(source, sets.train, replace(cfg, max_helpers=0)).rig
    assert res.rig.num_helpers == 1 and res.lbs_rig is not None and res.lbs_rig.num_helpers == 0
    assert torch.equal(res.lbs_rig.weight_indices, fresh.weight_indices)
    assert torch.equal(res.lbs_rig.weight_values, fresh.weight_values)
    assert stages.lbs_baseline(source, sets.train, cfg, res.lbs_rig) is res.lbs_rig
    # 2 joints + 1 helper offer 3 candidates, 2 joints alone 2: not the same fit, so it is fitted afresh
    assert fitted.lbs_rig is None
    again = stages.lbs_baseline(source, sets.train, FIT, fitted.lbs_rig)
    assert again.num_helpers == 0 and again.weight_indices.shape[0] == source.num_vertices
