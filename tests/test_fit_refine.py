"""Refine: weights and controller end to end through the controller, sparsity kept, never worse on validation."""

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torchrig.config import RefineConfig
from torchrig.controller import LassoController
from torchrig.fit.refine import _loss, _Skinner, refine
from torchrig.fit.ssds import SSDSConfig, SSDSFitter
from torchrig.io.gltf import load_gltf
from torchrig.sampling import random_poses

ASSET = Path(__file__).parent / "assets" / "RiggedSimple.glb"


@pytest.fixture(scope="module")
def fitted():
    torch.manual_seed(0)
    src = load_gltf(ASSET, deformer="dqs")
    poses = random_poses(src.skeleton, 200, seed=3)
    with torch.no_grad():
        targets = src.deform(poses)
    fitter = SSDSFitter(SSDSConfig(max_helpers=1, max_rounds=6, max_rounds_per_helper=3)).fit(src, poses, targets)
    rig = fitter.rig_
    ctrl = LassoController(alpha=0.05).fit(
        poses, src.skeleton, fitter.helper_translation_, fitter.helper_rotation_, fitter.helper_scale_,
        rig.helper_rest_translation, rig.helper_rest_rotation, rig.helper_rest_scale,
    )  # fmt: skip
    return src, rig, ctrl.to_module(), poses, targets


def test_refine_lowers_the_error_through_the_controller_and_keeps_sparsity(fitted):
    src, rig, module, poses, targets = fitted
    logits0 = torch.where(rig.weight_values > 0, rig.weight_values.log(), float("-inf"))
    with torch.no_grad():
        before = float(_loss(_Skinner(rig, poses), module, logits0, targets))
    new_rig, new_module = refine(rig, module, poses, targets, RefineConfig(iterations=60, lr=3e-3))
    logits1 = torch.where(new_rig.weight_values > 0, new_rig.weight_values.log(), float("-inf"))
    with torch.no_grad():
        after = float(_loss(_Skinner(new_rig, poses), new_module, logits1, targets))
    assert after < before
    # sparsity pattern kept: zero weight slots and masked coefficients stay exactly zero
    assert torch.equal(new_rig.weight_indices, rig.weight_indices)
    assert torch.all(new_rig.weight_values[rig.weight_values == 0] == 0)
    assert torch.allclose(new_rig.weight_values.sum(1), torch.ones(rig.bind_vertices.shape[0]), atol=1e-5)
    assert torch.all(new_module.effective_coef()[module.mask == 0] == 0)
    # inputs untouched
    assert torch.equal(module.coef, fitted[2].coef)


def test_refine_with_zero_iterations_returns_the_input(fitted):
    _, rig, module, poses, targets = fitted
    new_rig, new_module = refine(rig, module, poses, targets, replace(RefineConfig(), iterations=0))
    assert torch.allclose(new_rig.weight_values, rig.weight_values, atol=1e-6)
    assert torch.allclose(new_module.coef, module.coef)


def test_skinner_equals_rig_deform(fitted):
    _, rig, module, poses, targets = fitted
    with torch.no_grad():
        expected = rig.deform(poses[:7], *module(poses[:7]))
        got = _Skinner(rig, poses[:7])(module, rig.weight_values)
    assert torch.allclose(got, expected, atol=1e-5)


def test_refine_checks_shapes(fitted):
    _, rig, module, poses, targets = fitted
    with pytest.raises(ValueError, match="poses but"):
        refine(rig, module, poses, targets[:-1], RefineConfig(iterations=1))


def test_an_anchored_controller_stays_exact_at_rest_through_refine(fitted):
    src, rig, _, poses, targets = fitted
    from torchrig.controller import LassoController

    # re-fit the controller anchored at rest (no intercept), as the pipeline does by default
    from torchrig.fit.ssds import SSDSConfig, SSDSFitter

    fitter = SSDSFitter(SSDSConfig(max_helpers=1, max_rounds=6, max_rounds_per_helper=3)).fit(src, poses, targets)
    r = fitter.rig_
    module = LassoController(alpha=0.05, fit_intercept=False).fit(
        poses, src.skeleton, fitter.helper_translation_, fitter.helper_rotation_, fitter.helper_scale_,
        r.helper_rest_translation, r.helper_rest_rotation, r.helper_rest_scale,
    ).to_module()  # fmt: skip
    new_rig, new_module = refine(r, module, poses, targets, RefineConfig(iterations=30, lr=1e-2))
    rest = src.skeleton.rest_pose(1)
    with torch.no_grad():
        err = (new_rig.deform(rest, *new_module(rest)) - src.deform(rest)).norm(dim=-1).max()
    assert float(err) < 1e-5 * src.bbox_diagonal()
    assert torch.equal(new_module.intercept, module.intercept)
