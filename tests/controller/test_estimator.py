"""Pose features, targets, the LASSO solver (against scikit-learn), the controller and its module."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from sklearn.linear_model import Lasso

from torchrig.controller import ControllerModule, LassoController
from torchrig.controller.features import (
    decode_targets,
    encode_targets,
    feature_joints,
    feature_names,
    monomials,
    num_features,
    pose_features,
)
from torchrig.controller.lasso import alpha_max, gram, lasso, lasso_cv
from torchrig.rotations import quat_multiply, random_quat, rotvec_to_quat
from torchrig.skeleton import Skeleton

pytestmark = pytest.mark.numeric  # rerun under MKL_CBWR=COMPATIBLE by .ci/run

F64 = torch.float64
PARENTS = [-1, 0, 1, 2]
DRIVER = [1, 2, 3]  # helper h is built to depend on joint DRIVER[h]


def make_rig(Q: int = 150, noise: float = 0.01, seed: int = 0):
    """A 4-joint chain and 3 helpers; helper h's TRS is a function of joint DRIVER[h]'s rotation (+ noise)."""
    g = torch.Generator().manual_seed(seed)
    sk = Skeleton(
        names=["root", "hip", "knee", "ankle"],
        parents=PARENTS,
        rest_translations=torch.randn(4, 3, generator=g, dtype=F64),
        rest_rotations=random_quat(4, generator=g, dtype=F64),
    )
    rel = rotvec_to_quat(0.7 * torch.randn(Q, 4, 3, generator=g, dtype=F64))
    rest = (
        torch.randn(3, 3, generator=g, dtype=F64),
        random_quat(3, generator=g, dtype=F64),
        torch.rand(3, 3, generator=g, dtype=F64) + 0.5,
    )
    A = torch.randn(3, 3, 3, generator=g, dtype=F64)

    def helpers(rel: torch.Tensor, noise: float):
        u = rel[:, DRIVER, :3]  # vector parts of the driving joints' relative rotations
        n = [noise * torch.randn(rel.shape[0], 3, 3, generator=g, dtype=F64) for _ in range(3)]
        t = rest[0] + torch.einsum("hij,qhj->qhi", A, u) + n[0]
        q = quat_multiply(rest[1], rotvec_to_quat(0.8 * u + n[1]))
        s = rest[2] * torch.exp(u**2 + n[2])
        return t, q, s

    return sk, sk.from_relative(rel), helpers(rel, noise), rest, helpers


@pytest.fixture(scope="module")
def rig():
    return make_rig()


@pytest.fixture(scope="module")
def fitted(rig):
    sk, poses, trs, rest, _ = rig
    return LassoController().fit(poses, sk, *trs, *rest)


# ------------------------------------------------------------------------------------------ features
@pytest.mark.parametrize("degree", [1, 2, 3])
def test_feature_counts_match_the_documented_formulas(degree):
    J, E, d = 4, 3, degree
    c3 = math.comb(3 + d, 3) - 1
    assert num_features(J, d, "none") == 3 * J
    assert num_features(J, d, "joint") == J * c3
    assert num_features(J, d, "parent", PARENTS) == J * c3 + E * (math.comb(6 + d, 6) - 2 * math.comb(3 + d, 3) + 1)
    assert num_features(J, d, "all") == math.comb(3 * J + d, d) - 1
    if d == 2:
        assert num_features(J, 2, "joint") == 9 * J and num_features(J, 2, "parent", PARENTS) == 9 * J + 9 * E
    assert num_features(20, 2, "all") == 1890 == 3 * 20 + 3 * 20 * (3 * 20 + 1) // 2


def test_pose_features_values_and_names():
    g = torch.Generator().manual_seed(1)
    rel = random_quat(5, 4, generator=g, dtype=F64)
    rel[0, 2] = -rel[0, 2]  # the same rotation with w < 0: canonicalised
    X = pose_features(rel, 2, "joint")
    u = torch.where(rel[..., 3:] < 0, -rel, rel)[..., :3]
    names = feature_names(monomials(4, 2, "joint"), ["root", "hip", "knee", "ankle"])
    assert names[:4] == ["root.x", "root.y", "root.z", "hip.x"] and len(names) == X.shape[1] == 36
    col = {n: X[:, i] for i, n in enumerate(names)}
    torch.testing.assert_close(col["knee.x"], u[:, 2, 0])
    torch.testing.assert_close(col["knee.x*knee.z"], u[:, 2, 0] * u[:, 2, 2])
    torch.testing.assert_close(col["ankle.y^2"], u[:, 3, 1] ** 2)
    assert not any("*" in n and n.split("*")[0].split(".")[0] != n.split("*")[1].split(".")[0] for n in names)
    # at rest every feature is zero
    assert pose_features(rotvec_to_quat(torch.zeros(2, 4, 3, dtype=F64)), 3, "all").abs().max() == 0
    # parent interactions: mixed terms only between a joint and its parent
    mono = monomials(4, 2, "parent", PARENTS)
    pairs = {tuple(sorted(js)) for js in feature_joints(mono, 4) if len(js) == 2}
    assert pairs == {(0, 1), (1, 2), (2, 3)}
    with pytest.raises(ValueError, match="interactions"):
        monomials(4, 2, "pairs")


def test_targets_round_trip_and_rest_is_zero(rig):
    _, _, (t, q, s), (t0, q0, s0), _ = rig
    y = encode_targets(t, q, s, t0, q0, s0)
    assert y.shape == (t.shape[0], 3, 9)
    t2, q2, s2 = decode_targets(y, t0, q0, s0)
    torch.testing.assert_close(t2, t)
    torch.testing.assert_close(s2, s)
    assert torch.allclose((q2 * q).sum(-1).abs(), torch.ones(()).to(q), atol=1e-12)
    rest = encode_targets(t0[None], q0[None], s0[None], t0, q0, s0)
    assert rest.abs().max() < 1e-12
    with pytest.raises(ValueError, match="positive"):
        encode_targets(t, q, -s, t0, q0, s0)


# ---------------------------------------------------------------------------------------------- lasso
def _design(N: int = 120, P: int = 30, T: int = 6, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(N, P, generator=g, dtype=F64)
    X[:, 1] = 0.95 * X[:, 0] + 0.3 * X[:, 1]  # correlated columns: slow for plain coordinate descent
    X = (X - X.mean(0)) / X.std(0)
    W = torch.zeros(P, T, dtype=F64)
    W[:4] = torch.randn(4, T, generator=g, dtype=F64)
    Y = X @ W + 0.3 * torch.randn(N, T, generator=g, dtype=F64) + 1.5
    return X, Y


@pytest.mark.parametrize("fit_intercept", [True, False])
def test_lasso_matches_sklearn(fit_intercept):
    X, Y = _design()
    _, c, _, _, _ = gram(X, Y, fit_intercept)
    a_max = alpha_max(c)
    for alpha in [1e-3, 0.03, 0.2, 0.5 * a_max]:
        coef, intercept = lasso(X, Y, alpha, fit_intercept=fit_intercept, tol=1e-10, max_iter=5000)
        sk = Lasso(alpha=alpha, fit_intercept=fit_intercept, tol=1e-12, max_iter=100000).fit(X.numpy(), Y.numpy())
        np.testing.assert_allclose(coef.numpy(), sk.coef_, atol=1e-6, rtol=0)  # brief: 1e-4
        np.testing.assert_allclose(intercept.numpy(), np.broadcast_to(sk.intercept_, (Y.shape[1],)), atol=1e-6)
        np.testing.assert_array_equal(coef.numpy() == 0, sk.coef_ == 0)  # exact zeros where sklearn has them
        if alpha == 0.5 * a_max:
            assert (coef == 0).double().mean() > 0.9  # this alpha zeros most coefficients
    coef, intercept = lasso(X, Y, a_max * 1.0001, fit_intercept=fit_intercept)
    assert (coef == 0).all()


def test_lasso_cv_deterministic_and_on_the_path():
    X, Y = _design(seed=3)
    shared = dict(folds=4, n_alphas=15, per_target=False)  # one alpha for all targets
    a = lasso_cv(X, Y, rule="min", **shared)
    b = lasso_cv(X, Y, rule="min", **shared)
    assert a.alpha == b.alpha and torch.equal(a.coef, b.coef)
    assert a.alpha in a.alphas.tolist() and a.alphas[a.index] == a.alpha
    assert a.index == int(torch.argmin(a.mse.mean(-1).mean(0)))  # least mean CV error
    one_se = lasso_cv(X, Y, rule="1se", **shared)
    assert one_se.alpha >= a.alpha
    per = lasso_cv(X, Y, folds=4, rule="min", n_alphas=15, per_target=True)
    assert per.alpha.shape == (Y.shape[1],) and all(x in per.alphas.tolist() for x in per.alpha.tolist())
    # the final fit is the plain LASSO at the chosen alpha, on all data
    coef, _ = lasso(X, Y, a.alpha, tol=1e-10)
    torch.testing.assert_close(a.coef, coef, atol=1e-5, rtol=0)


# ------------------------------------------------------------------------------------------ controller
def test_controller_matches_sklearn_on_its_standardised_data(rig):
    sk, poses, trs, rest, _ = rig
    c = LassoController(alpha=0.02, tol=1e-10, fit_intercept=True).fit(poses, sk, *trs, *rest)
    Z, Y = c.transform(poses), c.transform_targets(*trs)
    assert Z.shape == (150, 36) and Y.shape == (150, 27)
    torch.testing.assert_close(Z.mean(0), torch.zeros(36, dtype=F64), atol=1e-12, rtol=0)
    torch.testing.assert_close(Y.std(0, correction=0), torch.ones(27, dtype=F64))
    ref = Lasso(alpha=0.02, tol=1e-12, max_iter=100000).fit(Z.numpy(), Y.numpy())
    np.testing.assert_allclose(c.coef_.numpy(), ref.coef_, atol=1e-6, rtol=0)
    np.testing.assert_allclose(c.intercept_.numpy(), ref.intercept_, atol=1e-6)
    np.testing.assert_array_equal(c.coef_.numpy() == 0, ref.coef_ == 0)


def test_drivers_include_the_built_in_dependency(fitted):
    for h, j in enumerate(DRIVER):
        assert j in fitted.drivers(h)
        assert fitted.drivers(h, threshold=0.05) == [j]
    assert fitted.driver_names(2, threshold=0.05) == ["ankle"]
    assert isinstance(fitted.alpha_, torch.Tensor) and fitted.alpha_.shape == (27,)  # per-target CV default
    assert set(fitted.alpha_.tolist()) <= set(fitted.cv_alphas_.tolist())


def test_cv_alpha_is_deterministic(rig):
    sk, poses, trs, rest, _ = rig
    a = LassoController(cv_per_target=False, cv_rule="min").fit(poses, sk, *trs, *rest)
    b = LassoController(cv_per_target=False, cv_rule="min").fit(poses, sk, *trs, *rest)
    assert isinstance(a.alpha_, float) and a.alpha_ == b.alpha_ and torch.equal(a.coef_, b.coef_)
    assert a.alpha_ in a.cv_alphas_.tolist()


def test_held_out_prediction_is_accurate(fitted, rig):
    sk, _, _, rest, helpers = rig
    rel = rotvec_to_quat(0.5 * torch.randn(40, 4, 3, generator=torch.Generator().manual_seed(9), dtype=F64))
    t, q, s = fitted.predict(sk.from_relative(rel))
    tt, qt, st = helpers(rel, 0.0)
    assert (t - tt).abs().max() < 0.05 and (s / st - 1).abs().max() < 0.05
    assert ((q * qt).sum(-1).abs() > math.cos(0.05 / 2)).all()
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(40, 3, dtype=F64))


@pytest.mark.parametrize("fit_intercept", [False, True])
def test_predict_at_rest_returns_rest_trs(rig, fit_intercept):
    sk, poses, _, rest, helpers = rig
    rel = sk.relative_rotations(poses)
    trs = helpers(rel, 0.0)  # exact targets, rest TRS at the rest pose
    c = LassoController(alpha=1e-4, fit_intercept=fit_intercept, tol=1e-10).fit(poses, sk, *trs, *rest)
    t, q, s = c.predict(sk.rest_pose(1))
    tol = 1e-9 if not fit_intercept else 2e-3  # anchored fit: exact; centered fit: up to the L1 shrinkage
    torch.testing.assert_close(t[0], rest[0], atol=tol, rtol=0)
    torch.testing.assert_close(s[0], rest[2], atol=tol, rtol=0)
    assert ((q[0] * rest[1]).sum(-1).abs() > 1 - tol).all()


def test_fit_validates_inputs(rig):
    sk, poses, (t, q, s), rest, _ = rig
    with pytest.raises(ValueError, match="at least 2"):
        LassoController(alpha=0.1).fit(poses[:1], sk, t[:1], q[:1], s[:1], *rest)
    bad = t.clone()
    bad[3, 1, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        LassoController(alpha=0.1).fit(poses, sk, bad, q, s, *rest)
    with pytest.raises(ValueError, match=r"\(Q, H, 4\)|shape"):
        LassoController(alpha=0.1).fit(poses, sk, t, q[..., :3], s, *rest)
    with pytest.warns(UserWarning, match="20 training poses for 36 features"):
        LassoController(alpha=0.1).fit(poses[:20], sk, t[:20], q[:20], s[:20], *rest)
    with pytest.raises(ValueError, match="interactions"):
        LassoController(interactions="pairs")


def test_no_helpers(rig):
    sk, poses, _, _, _ = rig
    e3, e4 = torch.zeros(150, 0, 3, dtype=F64), torch.zeros(150, 0, 4, dtype=F64)
    c = LassoController().fit(poses, sk, e3, e4, e3 + 1, e3[0], e4[0], e3[0] + 1)
    t, q, s = c.predict(poses[:5])
    assert c.coef_.shape == (0, 36) and t.shape == (5, 0, 3) and q.shape == (5, 0, 4) and s.shape == (5, 0, 3)


# ---------------------------------------------------------------------------------------------- module
def test_module_matches_predict_and_round_trips(fitted, rig):
    sk, poses, _, _, _ = rig
    m32 = fitted.to_module()
    assert m32.coef.dtype == torch.float32 and not list(m32.parameters())
    ref = fitted.predict(poses[:10])
    for a, b in zip(m32(poses[:10].float()), ref, strict=True):
        torch.testing.assert_close(a.double(), b, atol=1e-5, rtol=0)
    m2 = ControllerModule.from_state_dict(fitted.to_module(F64).state_dict())
    assert m2.info["joint_names"] == sk.names and m2.info["helper_names"] == fitted.helper_names_
    back = LassoController.from_module(m2)
    torch.testing.assert_close(back.coef_, fitted.coef_, atol=0, rtol=0)
    for a, b in zip(back.predict(poses[:10]), ref, strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    assert back.drivers(1) == fitted.drivers(1) and back.feature_names_ == fitted.feature_names_


def test_trainable_module_keeps_the_sparsity_pattern(fitted, rig):
    sk, poses, trs, _, _ = rig
    m = fitted.to_module(F64, trainable=True)
    assert {n for n, _ in m.named_parameters()} == {"coef", "intercept"}
    zero = ~fitted.mask_
    assert zero.any()
    opt = torch.optim.Adam(m.parameters(), lr=1e-2)
    for _ in range(5):
        t, q, s = m(poses)
        loss = ((t - trs[0]) ** 2).mean() + ((s - trs[2]) ** 2).mean() + (1 - (q * trs[1]).sum(-1) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        assert (m.coef.grad[zero] == 0).all()
        opt.step()
    eff = m.effective_coef().detach()
    assert (eff[zero] == 0).all() and not torch.equal(eff, fitted.coef_)
    back = LassoController.from_module(m)
    assert torch.equal(back.mask_, fitted.mask_) and torch.equal(back.coef_, eff)
    m.set_trainable(False)
    assert not list(m.parameters()) and set(m.state_dict()) >= {"coef", "intercept", "mask"}


def test_poses_beyond_the_training_range_give_bounded_outputs(rig):
    """Features are clamped to the training range: a pose far outside it (e.g. beyond the joint limits)
    extrapolates no further than the most extreme training pose, so scales never overflow."""
    from torchrig.rotations import random_quat

    sk, poses, _, rest, helpers = rig
    small = sk.from_relative(rotvec_small(sk.relative_rotations(poses), 0.05))  # training poses close to rest
    trs = helpers(sk.relative_rotations(small), 0.0)
    module = LassoController(alpha=1e-3).fit(small, sk, *trs, *rest).to_module()
    wild = random_quat(200, sk.num_joints, generator=torch.Generator().manual_seed(5))
    t, q, s = module(wild)
    assert torch.isfinite(t).all() and torch.isfinite(q).all() and torch.isfinite(s).all()
    t_train, _, s_train = module(small)
    span = (t_train.amax(0) - t_train.amin(0)).max()
    assert (t - t_train.mean(0)).abs().max() < 3 * span  # bounded by the training extremes (unclamped: ~9x)
    assert torch.all(module.feature_min <= 0) and torch.all(module.feature_max >= 0)  # rest inside the range


def rotvec_small(relative, factor):
    """Relative rotations scaled towards rest: rotvec * factor."""
    from torchrig.rotations import quat_to_rotvec, rotvec_to_quat

    return rotvec_to_quat(quat_to_rotvec(relative) * factor)


def test_character_timing_case_and_benchmark_smoke(capsys):
    """The benchmark's 24-joint case has the documented sizes; its timing script runs and agrees with sklearn."""
    from torchrig.bench.controller_timing import BIPED_NAMES, character_case, main

    sk, rot, (t, q, s), rest = character_case(poses=40, helpers=2)
    assert sk.num_joints == len(BIPED_NAMES) == 24 and rot.shape == (40, 24, 4)
    assert t.shape == (40, 2, 3) and q.shape == (40, 2, 4) and s.shape == (40, 2, 3)
    assert bool(sk.limits.contains(sk.relative_rotations(rot)).all())
    assert main(["--poses", "300", "--helpers", "1", "--sklearn-targets", "2"]) == 0
    out = capsys.readouterr().out
    assert "same alpha for 2/2 targets" in out and "| controller (LassoController.fit) |" in out


def test_the_solvers_defaults_are_the_controller_sections():
    """One set of defaults: lasso / lasso_cv default to ControllerConfig's values."""
    import inspect

    from torchrig.controller import ControllerConfig
    from torchrig.controller.lasso import lasso

    cfg = ControllerConfig()
    cv = inspect.signature(lasso_cv).parameters
    same = {"n_alphas": "n_alphas", "alpha_min_ratio": "alpha_min_ratio", "folds": "cv_folds", "rule": "cv_rule",
            "per_target": "cv_per_target", "patience": "cv_patience", "seed": "cv_seed",
            "fit_intercept": "fit_intercept", "max_iter": "max_iter", "tol": "tol"}  # fmt: skip
    assert {k: cv[k].default for k in same} == {k: getattr(cfg, f) for k, f in same.items()}
    one = inspect.signature(lasso).parameters
    assert (one["fit_intercept"].default, one["max_iter"].default, one["tol"].default) == (
        cfg.fit_intercept,
        cfg.max_iter,
        cfg.tol,
    )
