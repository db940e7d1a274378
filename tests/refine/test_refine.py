"""Refine: weights and controller end to end through the controller, sparsity kept, never worse on validation.

``resolve="none"`` where a test checks refine's own optimisation (the NNLS re-solve around it:
test_fit_resolve_step.py).
"""

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torchrig.config import RefineConfig
from torchrig.controller import LassoController
from torchrig.fit.ssds import SSDSConfig, SSDSFitter
from torchrig.io.gltf import load_gltf
from torchrig.refine import refine
from torchrig.refine.common import Patience
from torchrig.refine.masked import _loss, _Skinner
from torchrig.sampling import random_poses

pytestmark = pytest.mark.numeric  # rerun under MKL_CBWR=COMPATIBLE by .ci/run

ASSET = Path(__file__).parents[1] / "assets" / "RiggedSimple.glb"


@pytest.fixture(scope="module")
def fitted():
    torch.manual_seed(0)
    src = load_gltf(ASSET, deformer="dqs")
    poses = random_poses(src.skeleton, 200, seed=3)
    with torch.no_grad():
        targets = src.deform(poses)
    # helper_prior=0 and the float guard of 6 as the log-scale bound: the plain-objective fit these refine tests
    # were written against (weights ~0.001, a controller the masked refine barely improves); with the default prior
    # masked ends below joint (0.0048 vs 0.0080)
    cfg = SSDSConfig(max_helpers=1, max_rounds=6, max_rounds_per_helper=3, helper_prior=0.0, max_log_scale=6.0)
    fitter = SSDSFitter(cfg).fit(src, poses, targets)
    rig = fitter.rig_
    ctrl = LassoController(alpha=0.05, fit_intercept=True).fit(
        poses, src.skeleton, fitter.helper_translation_, fitter.helper_rotation_, fitter.helper_scale_,
        rig.helper_rest_translation, rig.helper_rest_rotation, rig.helper_rest_scale,
    )  # fmt: skip
    return src, rig, ctrl.to_module(), poses, targets


def test_refine_lowers_the_error_through_the_controller_and_keeps_sparsity(fitted):
    src, rig, module, poses, targets = fitted
    logits0 = torch.where(rig.weight_values > 0, rig.weight_values.log(), float("-inf"))
    with torch.no_grad():
        before = float(_loss(_Skinner(rig, poses), module, logits0, targets))
    cfg = RefineConfig(resolve="none", method="masked", iterations=60, lr=3e-3)
    new_rig, new_module = refine(rig, module, poses, targets, cfg)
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


def _anchored(src, poses, targets):
    """A one-helper fit and its controller anchored at rest (no intercept), as the pipeline fits it by default."""
    fitter = SSDSFitter(SSDSConfig(max_helpers=1, max_rounds=6, max_rounds_per_helper=3)).fit(src, poses, targets)
    r = fitter.rig_
    module = LassoController(alpha=0.05, fit_intercept=False).fit(
        poses, src.skeleton, fitter.helper_translation_, fitter.helper_rotation_, fitter.helper_scale_,
        r.helper_rest_translation, r.helper_rest_rotation, r.helper_rest_scale,
    ).to_module()  # fmt: skip
    return r, module


def test_an_anchored_controller_stays_exact_at_rest_through_refine(fitted):
    src, rig, _, poses, targets = fitted
    r, module = _anchored(src, poses, targets)
    new_rig, new_module = refine(r, module, poses, targets, RefineConfig(resolve="none", iterations=30, lr=1e-2))
    rest = src.skeleton.rest_pose(1)
    with torch.no_grad():
        err = (new_rig.deform(rest, *new_module(rest)) - src.deform(rest)).norm(dim=-1).max()
    assert float(err) < 1e-5 * src.bbox_diagonal()
    assert torch.equal(new_module.intercept, module.intercept)


# ------------------------------------------- refine.method = "joint" (refine/end_to_end.py, refine/prox.py)
def test_soft_threshold_gives_exact_zeros():
    from torchrig.refine.prox import soft_threshold

    x = torch.tensor([2.0, 0.3, -0.05, -1.0], dtype=torch.float64)
    assert torch.equal(soft_threshold(x, 0.5), torch.tensor([1.5, 0.0, 0.0, -0.5], dtype=torch.float64))


def test_adam_proximal_step_solves_a_lasso_with_exact_zeros():
    from torchrig.refine.prox import adam_prox_l1_

    # min 0.5 |x - a|^2 + l1 |x|_1 has the solution soft_threshold(a, l1): small entries exactly 0
    a = torch.tensor([2.0, 0.3, -0.05, -1.0], dtype=torch.float64)
    x = torch.zeros(4, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([x], lr=1e-2)
    for i in range(3000):
        for g in opt.param_groups:
            g["lr"] = 1e-2 * (1 - i / 3000) + 1e-4
        opt.zero_grad()
        (0.5 * ((x - a) ** 2).sum()).backward()
        opt.step()
        adam_prox_l1_(x, opt, 0.5)
    assert x[1] == 0 and x[2] == 0
    assert torch.allclose(x.detach()[[0, 3]], torch.tensor([1.5, -0.5], dtype=torch.float64), atol=1e-2)
    with pytest.raises(ValueError, match="l1"):
        adam_prox_l1_(x, opt, -1.0)


def test_candidate_supports_keep_the_support_and_add_neighbour_bones():
    from torchrig.refine.end_to_end import candidate_supports

    # a strip of triangles over vertices 0..5; bone 1 appears at vertex 2, bone 2 only at vertices 4 and 5
    faces = torch.tensor([[0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4, 5]])
    idx = torch.tensor([[0, 1], [0, 1], [0, 1], [1, 0], [2, 1], [2, 1]])
    w = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.5, 0.5], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    cand, valid = candidate_supports(idx, w, faces, num_bones=3, extra=2, rings=1)
    assert torch.equal(cand[:, :2], idx) and torch.equal(valid[:, :2], w > 0)
    assert cand[0, 2] == 1 and bool(valid[0, 2])  # bone 1 is used by vertex 0's neighbour 2
    assert not bool(valid[0, 3])  # bone 2 is further than one ring
    cand, valid = candidate_supports(idx, w, faces, num_bones=3, extra=2, rings=3)
    assert 2 in cand[0][valid[0]].tolist()
    cand, valid = candidate_supports(idx, w, faces, num_bones=3, extra=0)
    assert torch.equal(cand, idx)


def _val_rmse(rig, module, poses, targets, every=10):
    val = torch.arange(poses.shape[0]) % every == every - 1
    with torch.no_grad():
        p = poses[val]
        return float(((rig.deform(p, *module(p)) - targets[val]) ** 2).sum(-1).mean()) ** 0.5


def test_joint_refine_lowers_held_out_error_where_the_masked_refine_barely_moves(fitted):
    src, rig, module, poses, targets = fitted
    test = random_poses(src.skeleton, 100, seed=11)
    with torch.no_grad():
        test_y = src.deform(test)

    def test_rmse(r, m):
        with torch.no_grad():
            return float(((r.deform(test, *m(test)) - test_y) ** 2).sum(-1).mean()) ** 0.5

    cfg = RefineConfig(resolve="none", iterations=150, lr=1e-2, batch_poses=0)
    start = test_rmse(rig, module)
    masked = test_rmse(*refine(rig, module, poses, targets, replace(cfg, method="masked")))
    full = replace(cfg, method="joint", learn_pattern=True, l1=1e-3, phases=2, candidates_extra=4)  # every part on
    j_rig, j_module = refine(rig, module, poses, targets, full)
    joint = test_rmse(j_rig, j_module)
    assert joint < masked and joint < 0.97 * start
    # the result is a valid K-sparse rig whose controller zeros are exact and whose mask matches them
    assert torch.allclose(j_rig.weight_values.sum(1), torch.ones(rig.bind_vertices.shape[0]), atol=1e-5)
    assert j_rig.weight_indices.shape == rig.weight_indices.shape
    assert torch.equal(j_module.mask != 0, j_module.coef != 0)
    with torch.no_grad():  # helper binds in the rig and the controller's decoding rest move together
        assert torch.allclose(j_rig.helper_rest_translation, j_module.helper_rest_translation.to(rig.bind_vertices))


def test_joint_refine_is_never_worse_on_the_held_back_poses(fitted):
    _, rig, module, poses, targets = fitted
    before = _val_rmse(rig, module, poses, targets)
    for lr in (1e-2, 10.0):  # a wild learning rate is caught by the best-iterate selection
        cfg = RefineConfig(resolve="none", method="joint", iterations=20, lr=lr, batch_poses=0, phases=1)
        new_rig, new_module = refine(rig, module, poses, targets, cfg)
        assert _val_rmse(new_rig, new_module, poses, targets) <= before * (1 + 1e-5)


def test_joint_refine_keeps_an_anchored_controller_exact_at_rest(fitted):
    src, _, _, poses, targets = fitted
    r, module = _anchored(src, poses, targets)
    cfg = RefineConfig(resolve="none", method="joint", iterations=40, lr=1e-2, phases=1)
    new_rig, new_module = refine(r, module, poses, targets, cfg)
    rest = src.skeleton.rest_pose(1)
    with torch.no_grad():
        err = (new_rig.deform(rest, *new_module(rest)) - src.deform(rest)).norm(dim=-1).max()
    assert float(err) < 1e-5 * src.bbox_diagonal()


def test_refine_method_is_checked(fitted):
    _, rig, module, poses, targets = fitted
    with pytest.raises(ValueError, match=r"RefineConfig\.method must be .masked. or .joint., got .nope."):
        refine(rig, module, poses, targets, RefineConfig(method="nope", iterations=1))


def test_joint_refine_with_the_lasso_pattern_kept_trains_inside_it(fitted):
    _, rig, module, poses, targets = fitted
    cfg = RefineConfig(resolve="none", method="joint", learn_pattern=False, iterations=20, lr=1e-2, phases=1)
    _, new_module = refine(rig, module, poses, targets, cfg)
    assert torch.all(new_module.effective_coef()[module.mask == 0] == 0)
    assert not torch.equal(new_module.effective_coef(), module.effective_coef())


class _Scalars:
    """A SummaryWriter stand-in that records the scalars refine writes."""

    def __init__(self):
        self.steps: dict[str, list[int]] = {}

    def add_scalar(self, tag, value, step):
        self.steps.setdefault(tag, []).append(step)


@pytest.mark.parametrize("method", ["joint", "masked"])
def test_refine_stops_when_the_held_back_error_is_flat(fitted, method):
    _, rig, module, poses, targets = fitted
    runs = {}
    for patience, min_improvement in ((0, 1e-3), (0.25, 0.5)):  # a 50 % fall in 20 of the 80 steps never comes
        tb = _Scalars()
        cfg = RefineConfig(resolve="none", method=method, iterations=80, patience=patience,
                           min_improvement=min_improvement)  # fmt: skip
        runs[patience] = refine(rig, module, poses, targets, cfg, tb=tb)
        assert tb.steps["refine/val_rmse_pct"] == ([10, 20] if patience else list(range(10, 81, 10)))
    # stopped early, the result is still never worse than the input on the held-back poses
    before = _val_rmse(rig, module, poses, targets)
    assert _val_rmse(*runs[0.25], poses, targets) <= before * (1 + 1e-5)


def test_patience_counts_steps_since_the_last_real_improvement():
    flat = Patience(30, 0.1, start=1.0)
    assert not flat.stop(0.95, 10)  # RMSE 2.5 % lower: not progress, 10 steps since step 0
    assert not flat.stop(0.5, 20)  # RMSE 29 % lower: progress, the reference moves to step 20
    assert not flat.stop(0.49, 40) and flat.stop(0.49, 50)  # 30 steps without progress
    assert not Patience(0, 0.1, start=1.0).stop(1.0, 10**6)  # 0: never
