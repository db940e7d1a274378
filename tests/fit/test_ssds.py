"""The SSDS trainer: weights step (exact QP), helper step, insertion, convergence, resume."""

import math
from dataclasses import replace
from itertools import combinations

import pytest
import torch
from demo_case import demo_case, resumed_fit

from torchrig import demos
from torchrig.configtools import ConfigError
from torchrig.deformers.base import Deformer
from torchrig.deformers.skinned import LBSDeformer
from torchrig.fit import FitDivergedError, SSDSConfig, SSDSFitter
from torchrig.fit.helper_lm import LM_MAX_GROUP, _coupled_groups, helper_step_lm
from torchrig.fit.insertion import dilate
from torchrig.fit.qp import simplex_qp
from torchrig.fit.quadratic import (
    BoneQuadratics,
    add_displacement_prior,
    bone_gram,
    helper_loss,
    helper_quadratic,
    homogeneous,
    pool_gradients,
    target_matrix,
    vertex_bone_correlation,
    vertex_error,
    vertex_quadratic,
    vertex_sse,
)
from torchrig.fit.steps import HelperProblem, helper_step
from torchrig.rotations import (
    axis_angle_to_quat,
    quat_angle,
    quat_identity,
    quat_normalize,
    random_quat,
    transform_points,
    trs_to_matrix,
)
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import lbs, sparse_to_dense, top_k_weights
from torchrig.weights import laplacian_smoothness, mesh_edges

D = torch.float64


pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numeric]  # numeric: rerun under MKL_CBWR


# ------------------------------------------------------------------------------------------ test rigs
def _tube(J=4, rings=24, around=10, length=1.0, radius=0.12, dtype=D):
    """A closed-ring tube along x on a J-joint chain with hat-function LBS weights (<= 2 per vertex)."""
    seg = length / (J - 1)
    rt = torch.zeros(J, 3, dtype=dtype)
    rt[1:, 0] = seg
    sk = Skeleton(
        [f"j{i}" for i in range(J)], torch.tensor([-1] + list(range(J - 1))), rt, quat_identity(J, dtype=dtype)
    )
    x = torch.linspace(0, length, rings, dtype=dtype)
    a = torch.arange(around, dtype=dtype) * 2 * math.pi / around
    X, A = torch.meshgrid(x, a, indexing="ij")
    verts = torch.stack([X, radius * torch.cos(A), radius * torch.sin(A)], -1).reshape(-1, 3)
    faces = []
    for r in range(rings - 1):
        for k in range(around):
            i0, i1 = r * around + k, r * around + (k + 1) % around
            faces += [[i0, i0 + around, i1], [i1, i0 + around, i1 + around]]
    d = (verts[:, :1] - torch.arange(J, dtype=dtype)[None] * seg).abs() / seg
    w = torch.clamp(1 - d, min=0) ** 2
    w = w / w.sum(1, keepdim=True)
    idx, val = top_k_weights(w, 4)
    return sk, verts, torch.tensor(faces), idx, val, w


class _BulgeTube(Deformer):
    """LBS tube whose vertices near x = centre bulge radially, proportionally to joint `drive`'s bend."""

    def __init__(self, *args, centre=0.5, width=0.08, gain=0.5, drive=2, **kwargs):
        super().__init__(*args, **kwargs)
        self.centre, self.width, self.gain, self.drive = centre, width, gain, drive

    def _deform(self, rotations):
        v = self.bind_vertices
        bump = torch.exp(-(((v[:, 0] - self.centre) / self.width) ** 2))
        radial = v * torch.tensor([0.0, 1.0, 1.0], dtype=v.dtype)
        amp = self.gain * quat_angle(rotations[:, self.drive])
        local = v + amp[:, None, None] * (bump[:, None] * radial)[None]  # (Q, V, 3)
        m = self.skin_transforms(rotations)[..., :3, :]
        blended = sum(m[:, self.weight_indices[:, k]] * self.weight_values[None, :, k, None, None] for k in range(4))
        return (blended[..., :3] @ local[..., None])[..., 0] + blended[..., 3]


def _poses(sk, Q, max_angle=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    J = sk.num_joints
    q = axis_angle_to_quat(
        torch.randn(Q, J, 3, generator=g, dtype=D), (torch.rand(Q, J, generator=g, dtype=D) * 2 - 1) * max_angle
    )
    q[:, 0] = quat_identity(Q, dtype=D)
    return q


def _lbs_case(Q=30):
    sk, v, f, idx, val, w = _tube()
    src = LBSDeformer(SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val))
    P = _poses(sk, Q)
    return src, P, src.deform(P), w


def _bulge_case(Q=40, **kw):
    sk, v, f, idx, val, _ = _tube(rings=30, around=12)
    src = _BulgeTube(SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val), **kw)
    P = _poses(sk, Q, max_angle=1.2, seed=1)
    return src, P, src.deform(P)


def _cfg(**kw):
    return SSDSConfig(**{"dtype": "float64", "max_helpers": 0, **kw})


# ------------------------------------------------------------------------------------------ LBS -> LBS
@pytest.mark.parametrize("start", ["uniform", "perturbed", "proximity"])
def test_lbs_to_lbs_recovers_source_weights(start):
    src, P, Y, w_true = _lbs_case()
    V, J = w_true.shape
    g = torch.Generator().manual_seed(5)
    dep = {"uniform": torch.ones(V, J, dtype=D), "perturbed": w_true + 0.3 * torch.rand(V, J, generator=g, dtype=D)}
    cfg = _cfg(init_weights="proximity" if start == "proximity" else "dependency")
    fitter = SSDSFitter(cfg).fit(src, P, Y, dependency=dep.get(start))
    rig = fitter.rig_
    W = sparse_to_dense(rig.weight_indices, rig.weight_values, J)
    assert float((W - w_true).abs().max()) < 1e-2
    rmse = float(((fitter.reconstruct() - Y) ** 2).sum(-1).mean().sqrt())
    assert rmse < 1e-4 * src.bbox_diagonal()
    assert fitter.history_[-1]["rmse"] == pytest.approx(rmse, abs=1e-7)
    assert rig.num_helpers == 0 and rig.max_influences == 4
    torch.testing.assert_close(rig.weight_values.sum(1), torch.ones(V, dtype=D))


def test_lbs_to_lbs_on_the_branched_demo():
    src = demos.make_demo("branched", dtype=D)
    J = src.num_joints
    g = torch.Generator().manual_seed(0)
    rel = axis_angle_to_quat(torch.randn(30, J, 3, generator=g, dtype=D), 0.8 * torch.rand(30, J, generator=g, dtype=D))
    P = src.skeleton.from_relative(rel)
    Y = src.deform(P)
    w_true = sparse_to_dense(src.weight_indices, src.weight_values, J)
    dep = w_true + 0.2 * torch.rand(w_true.shape, generator=g, dtype=D) * (w_true > 0)  # perturbed, same support
    fitter = SSDSFitter(_cfg(init_weights="dependency", max_influences=src.weight_indices.shape[1])).fit(
        src, P, Y, dependency=dep
    )
    W = sparse_to_dense(fitter.rig_.weight_indices, fitter.rig_.weight_values, J)
    assert float((W - w_true).abs().max()) < 1e-2
    assert fitter.history_[-1]["rmse"] < 1e-4 * src.bbox_diagonal()


# ------------------------------------------------------------------------------------------ helpers
def test_one_helper_fits_a_bulge_and_every_helper_lowers_the_error():
    src, P, Y = _bulge_case()
    base = SSDSFitter(_cfg()).fit(src, P, Y)
    # the plain objective (no displacement prior): the loss below is then the one each step lowers
    cfg = _cfg(max_helpers=3, max_rounds=40, max_rounds_per_helper=6, helper_prior=0.0)
    fitter = SSDSFitter(cfg).fit(src, P, Y)
    hist = fitter.history_
    final = {}
    for h in hist:
        final[h["helpers"]] = h["rmse"]
    assert final[0] == pytest.approx(base.history_[-1]["rmse"], rel=1e-5)
    assert base.history_[-1]["rmse"] / final[1] >= 5.0
    assert final[1] > final[2] > final[3]
    # the loss never goes up, insertions included
    losses = [h["loss"] for h in hist]
    assert all(b <= a * (1 + 1e-7) for a, b in zip(losses, losses[1:], strict=False))
    # the first helper sits in the bulge (x = 0.5 +- 0.08), at the region centroid's rest position
    rig = fitter.rig_
    hg = rig.skeleton.rest_globals()[rig.helper_parents] @ rig.helper_rest_local()
    x0 = float(transform_points(hg[0], torch.zeros(3, dtype=D))[0])
    assert abs(x0 - 0.5) < 0.1
    assert fitter.history_[2]["region_size"] >= 20 and "parent" in fitter.history_[2]
    # reconstruct() agrees with the quadratic-form error in the history
    rmse = float(((fitter.reconstruct() - Y) ** 2).sum(-1).mean().sqrt())
    assert rmse == pytest.approx(hist[-1]["rmse"], rel=1e-6)
    assert fitter.helper_translation_.shape == (40, 3, 3) and fitter.helper_rotation_.shape == (40, 3, 4)
    assert bool((fitter.helper_scale_ > 0).all()) and bool((fitter.helper_rotation_[..., 3] >= 0).all())
    assert bool(((rig.weight_values > 0).sum(1) <= 4).all())


def test_the_round_budget_follows_the_helper_budget_and_a_short_one_is_reported(caplog):
    src, P, Y = _bulge_case(Q=20)
    cfg = _cfg(max_helpers=3, max_rounds_per_helper=3, tol=0.0)  # never converges: every count runs 3 rounds
    assert cfg.round_budget() == 12
    full = SSDSFitter(cfg).fit(src, P, Y)
    assert full.rig_.num_helpers == 3 and len(full.history_) == 12 and full.stop_reason_ == "helper_budget"
    with caplog.at_level("WARNING", logger="torchrig.fit.ssds"):
        short = SSDSFitter(replace(cfg, max_rounds=7)).fit(src, P, Y)
    assert short.rig_.num_helpers == 2 and short.history_[-1]["stop"] == "max_rounds"
    assert "fit.max_rounds=7 ended the fit with 2 of fit.max_helpers=3 helpers" in caplog.text
    assert all("stop" not in h for h in short.history_[:-1])


def test_the_displacement_prior_keeps_helpers_from_trading_weight_for_amplitude():
    src, P, Y = _bulge_case()
    d = src.bbox_diagonal()
    # the bound of 6 (a float guard only) isolates the prior; the default bound is 1.5 (the next test)
    cfg = _cfg(max_helpers=2, max_rounds=20, max_rounds_per_helper=8, max_log_scale=6.0)
    out = {}
    for nu in (0.0, 3e-3):
        f = SSDSFitter(replace(cfg, helper_prior=nu)).fit(src, P, Y)
        r, J = f.rig_, f.rig_.skeleton.num_joints
        weight = min(float(r.weight_values[r.weight_indices == J + h].max()) for h in range(2))
        amp = float(f.helper_scale_.log().abs().max()), float(f.helper_translation_.norm(dim=-1).max()) / d
        out[nu] = weight, amp, f.history_[-1]["rmse"]
    (w0, (ls0, t0), e0), (w1, (ls1, t1), e1) = out[0.0], out[3e-3]
    assert w0 < 0.1 and ls0 > 5.0  # plain: a helper at weight < 0.1 with its log-scale at the +-6 clamp
    assert w1 > 0.3 and ls1 < 1.0 and t1 < 0.5 * t0  # the prior: real weights, moderate transforms
    assert e1 < 1.1 * e0  # at no cost in the training error here


def test_helper_log_scales_stay_inside_max_log_scale():
    src, P, Y = _bulge_case()
    cfg = _cfg(max_helpers=2, max_rounds=20, max_rounds_per_helper=8, helper_prior=0.0)
    for bound in (1.5, 0.5):
        f = SSDSFitter(replace(cfg, max_log_scale=bound)).fit(src, P, Y)
        assert float(f.helper_scale_.log().abs().max()) <= bound + 1e-5  # float32 storage
        assert f.history_[-1]["rmse"] < f.history_[0]["rmse"]  # the helpers still help


@pytest.mark.parametrize("growth", [0, 1, 3])
def test_a_helper_reach_grows_by_helper_growth_rings_around_its_weights(growth):
    src, P, Y = _bulge_case(Q=20)
    J = src.skeleton.num_joints
    seen = []  # per round end: (allowed, support) of the helper bones

    def record(fitter, info):
        idx, w = fitter._current_weights()
        support = torch.zeros(fitter._d.V, fitter._sw.num_bones, dtype=torch.bool).scatter_(1, idx, w > 0)
        seen.append((fitter._allowed[:, J : J + info["helpers"]].clone(), support[:, J:].clone()))

    cfg = _cfg(max_helpers=2, max_rounds=10, max_rounds_per_helper=3, tol=0.0, helper_growth=growth)
    fitter = SSDSFitter(cfg, callbacks=[record]).fit(src, P, Y)
    edges = fitter._d.edges
    grew = False
    for (a0, s0), (a1, _) in zip(seen, seen[1:], strict=False):
        H0 = a0.shape[1]  # helpers that existed at the end of the previous round (a new one may follow)
        assert torch.equal(a1[:, :H0], a0 | dilate(s0[:, :H0], edges, growth))
        grew |= bool((a1[:, :H0] & ~a0).any())
    assert grew == (growth > 0)
    # and no helper weight ever lies outside its reach
    idx, w = fitter._current_weights()
    on = (idx >= J) & (w > 0)
    assert bool(fitter._allowed[torch.nonzero(on)[:, 0], idx[on]].all())


def test_rigid_helpers_keep_unit_scale_and_scaled_helpers_fit_a_bulge_better():
    src, P, Y = _bulge_case()
    cfg = _cfg(max_helpers=1, max_rounds=12)
    rigid = SSDSFitter(replace(cfg, rigid_helpers=True)).fit(src, P, Y)
    scaled = SSDSFitter(cfg).fit(src, P, Y)
    assert torch.equal(rigid.helper_scale_, torch.ones_like(rigid.helper_scale_))
    assert not torch.allclose(scaled.helper_scale_, torch.ones_like(scaled.helper_scale_), atol=1e-3)
    assert rigid.history_[-1]["rmse"] < rigid.history_[0]["rmse"]  # a rigid helper still helps
    assert scaled.history_[-1]["rmse"] < rigid.history_[-1]["rmse"]


# ------------------------------------------------------------------------------------------ state
@pytest.mark.parametrize("stop", [3, 9])
def test_resume_from_a_checkpoint_gives_the_uninterrupted_result(stop):
    src, P, Y = _bulge_case(Q=24)
    cfg = _cfg(max_helpers=2, max_rounds=13, tol=0.05, region_error_ratio=0.5, helper_prior=0.0)  # the layout below
    full = SSDSFitter(cfg).fit(src, P, Y)
    # rounds 0-2 without helpers, 3-9 with one (round 8 is a first stalled round: patience counts)
    assert full.rig_.num_helpers == 2 and full.history_[9]["converged"] and not full.history_[8]["converged"]
    resumed = resumed_fit(cfg, stop, src, P, Y)  # 3: just after an insertion; 9: one stall
    assert [h["round"] for h in resumed.history_] == list(range(len(full.history_)))
    assert [h["loss"] for h in resumed.history_] == [h["loss"] for h in full.history_]
    assert torch.equal(resumed.rig_.weight_indices, full.rig_.weight_indices)
    assert torch.equal(resumed.rig_.weight_values, full.rig_.weight_values)
    for name in ("helper_translation_", "helper_rotation_", "helper_scale_"):
        assert torch.equal(getattr(resumed, name), getattr(full, name))
    # load_state_dict alone restores the learned attributes (no data needed)
    loaded = SSDSFitter(cfg)
    loaded.load_state_dict(full.state_dict())
    assert torch.equal(loaded.rig_.weight_values, full.rig_.weight_values)
    assert loaded.history_ == full.history_ and loaded.rig_.helper_names == full.rig_.helper_names
    torch.testing.assert_close(loaded.reconstruct(), full.reconstruct())
    # a finished fit resumes to itself; a checkpoint of other data is refused
    again = SSDSFitter(cfg).fit(src, P, Y, resume_state=full.state_dict())
    assert len(again.history_) == len(full.history_)
    with pytest.raises(ValueError, match="checkpoint"):
        SSDSFitter(cfg).fit(src, P[:10], Y[:10], resume_state=full.state_dict())


# ------------------------------------------------------------------------------------------ the steps' math
def _random_rig(V=30, J=3, H=2, Q=7, K=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(V, 3, generator=g, dtype=D)
    X = torch.eye(4, dtype=D).repeat(Q, J + H, 1, 1)
    X[..., :3, :] = torch.randn(Q, J + H, 3, 4, generator=g, dtype=D)
    idx = torch.stack([torch.randperm(J + H, generator=g)[:K] for _ in range(V)])
    w = torch.rand(V, K, generator=g, dtype=D)
    Y = torch.randn(Q, V, 3, generator=g, dtype=D)
    return v, X, idx, w / w.sum(1, keepdim=True), Y


def _helper_problem(Q=6, H=3, V=60, rigid=False, blocks=None, seed=0):
    """A helper-step problem whose optimum is a known TRS (``blocks``: helper groups sharing no vertex)."""
    g = torch.Generator().manual_seed(seed)

    def aff(*sh):
        s = torch.exp(0.2 * torch.randn(*sh, 3, generator=g, dtype=D))
        return trs_to_matrix(torch.randn(*sh, 3, generator=g, dtype=D), random_quat(*sh, generator=g, dtype=D), s)

    left, right = aff(Q, H), aff(H)
    vh = homogeneous(torch.randn(V, 3, generator=g, dtype=D))
    W = torch.rand(V, H, generator=g, dtype=D)
    if blocks is not None:  # vertex i only touches the helpers of block i % len(blocks)
        m = torch.zeros(V, H, dtype=torch.bool)
        for i in range(V):
            m[i, blocks[i % len(blocks)]] = True
        W = W * m
    wv = (W[:, :, None] * vh[:, None, :]).reshape(V, 4 * H)
    SH = (wv.T @ wv).reshape(H, 4, H, 4).permute(0, 2, 1, 3)
    t = torch.randn(Q, H, 3, generator=g, dtype=D)
    q = random_quat(Q, H, generator=g, dtype=D)
    ls = torch.zeros(Q, H, 3, dtype=D) if rigid else 0.3 * torch.randn(Q, H, 3, generator=g, dtype=D)
    X = (left @ trs_to_matrix(t, q, torch.exp(ls)) @ right)[..., :3, :]
    R = torch.einsum("qgcb,hgab->qhca", X, SH)  # dl/dX = 2 (S X - R) = 0 at X
    energy = float(-helper_loss(X, SH, R)) + 1.0  # the loss with zero helper weights
    noise = [torch.randn(Q, H, n, generator=g, dtype=D) for n in (3, 4, 3)]
    start = (t + 0.3 * noise[0], quat_normalize(q + 0.2 * noise[1]), ls + (0 if rigid else 0.2) * noise[2])
    return (t, q, ls), start, left, right, SH, R, energy


def _problem(start, left, right, SH, R, energy, rigid=False):
    t, q, ls = start
    return HelperProblem(
        translation=t, rotation=q, log_scale=ls, left=left, right=right, SH=SH, R=R, energy=energy, rigid=rigid
    )


def test_insertion_pairs_give_a_helper_its_left_right_counterpart_and_resume_exactly():
    src, P, Y = demo_case("quadruped_small_dqs", Q=40, dtype=torch.float32)
    names = src.skeleton.names
    cfg = SSDSConfig(max_helpers=3, max_rounds_per_helper=3, num_threads=1, insertion_pairs=True)
    paired = SSDSFitter(cfg).fit(src, P, Y)
    first, second = (names[p] for p in paired.rig_.helper_parents[:2].tolist())
    assert first[-2:] in ("_l", "_r") and second == first[:-2] + {"_l": "_r", "_r": "_l"}[first[-2:]]
    plain = SSDSFitter(replace(cfg, insertion_pairs=False)).fit(src, P, Y)
    assert names[int(plain.rig_.helper_parents[1])] != second  # without pairs the second helper goes elsewhere
    resumed = resumed_fit(cfg, 5, src, P, Y)  # interrupted after the first insertion
    assert torch.equal(resumed.rig_.helper_parents, paired.rig_.helper_parents)
    assert torch.equal(resumed.rig_.weight_values, paired.rig_.weight_values)


@pytest.mark.parametrize("rigid", [False, True])
def test_levenberg_marquardt_helper_step_finds_the_optimum(rigid):
    (t, q, ls), start, left, right, SH, R, energy = _helper_problem(rigid=rigid)
    problem = _problem(start, left, right, SH, R, energy, rigid)
    t1, q1, ls1, loss = helper_step_lm(problem, 100, tolerance=1e-15)
    *_, loss_default = helper_step_lm(problem, 30)  # tolerance 1e-7
    assert loss_default == pytest.approx(loss, rel=1e-6)
    torch.testing.assert_close(t1, t, atol=1e-6, rtol=0)
    assert float(quat_angle(q1, q).max()) < 1e-6
    torch.testing.assert_close(ls1, ls, atol=1e-6, rtol=0)
    assert loss == pytest.approx(1.0 / energy, rel=1e-9)  # (helper_loss + energy) / energy at the optimum
    _, _, _, loss_lbfgs = helper_step(problem, "lbfgs", 30, None)
    assert loss <= loss_lbfgs


def test_independent_helper_groups_are_solved_apart_with_the_same_result():
    truth, start, left, right, SH, R, energy = _helper_problem(H=4, blocks=[[0, 2], [1], [3]])
    assert _coupled_groups(SH) == [[0, 2], [1], [3]]
    split = helper_step_lm(_problem(start, left, right, SH, R, energy), 30, tolerance=1e-15)
    SH2 = SH.clone()
    for a, b in ((0, 1), (1, 0), (1, 3), (3, 1)):
        SH2[a, b] += 1e-300  # a negligible coupling: one group of all helpers
    assert _coupled_groups(SH2) == [[0, 1, 2, 3]]
    whole = helper_step_lm(_problem(start, left, right, SH2, R, energy), 30, tolerance=1e-15)
    for a, b, c in zip(split[:3], whole[:3], truth, strict=True):  # both reach the optimum (q up to sign)
        if a.shape[-1] == 4:
            a, b, c = (x * torch.sign(x[..., 3:]) for x in (a, b, c))
        torch.testing.assert_close(a, c, atol=1e-6, rtol=0)
        torch.testing.assert_close(b, c, atol=1e-6, rtol=0)
    assert split[3] == pytest.approx(whole[3], rel=1e-9)


def test_a_large_coupled_group_goes_to_lbfgs():
    truth, start, left, right, SH, R, energy = _helper_problem(Q=4, H=LM_MAX_GROUP + 1)
    assert len(_coupled_groups(SH)) == 1
    problem = _problem(start, left, right, SH, R, energy)
    *_, loss = helper_step_lm(problem, 30)
    *_, loss_lbfgs = helper_step(problem, "lbfgs", 30, None)
    assert loss == pytest.approx(loss_lbfgs, rel=1e-6)
    assert 1.0 / energy <= loss < helper_step(problem, "lbfgs", 1, None)[3]


def test_quadratic_forms_equal_direct_skinning():
    v, X, idx, w, Y = _random_rig()
    vh, Ym = homogeneous(v), target_matrix(Y)
    S, T = bone_gram(X), vertex_bone_correlation(Ym, X)
    c = (Ym**2).sum(1)
    quad = BoneQuadratics(vh, S, T, c)
    torch.testing.assert_close(vertex_error(quad, idx, w), vertex_sse(v, Y, X, idx, w), atol=1e-9, rtol=1e-9)
    # both vertex_quadratic paths (GEMM for few bones, gather for many) agree
    A1, b1 = vertex_quadratic(vh, S, T, idx)
    big = torch.eye(4, dtype=D).repeat(7, 12, 1, 1)
    big[:, :5] = X
    S12, T12 = bone_gram(big), vertex_bone_correlation(Ym, big)
    A3, b3 = vertex_quadratic(vh, S12, T12, idx)
    torch.testing.assert_close(A1, A3)
    torch.testing.assert_close(b1, b3)
    # bone gradients = autograd of the per-vertex loss w.r.t. dense weights
    Wd = sparse_to_dense(idx, w, 5).requires_grad_(True)
    all_idx = torch.arange(5).expand(30, 5)
    loss = ((Y - lbs(v, X, all_idx, Wd)) ** 2).sum()
    loss.backward()
    torch.testing.assert_close(pool_gradients(quad, idx, w, all_idx), Wd.grad, atol=1e-9, rtol=1e-9)
    # helper step: loss + skeleton-residual energy = the direct error of the affected vertices
    J = 3
    Wj, Wh = sparse_to_dense(idx, w, 5)[:, :J], sparse_to_dense(idx, w, 5)[:, J:]
    SH, R = helper_quadratic(vh, Ym, Wj, Wh, X[:, :J])
    energy = vertex_sse(v, Y, X[:, :J], torch.arange(J).expand(30, J), Wj).sum()
    direct = vertex_sse(v, Y, X, all_idx, sparse_to_dense(idx, w, 5)).sum()
    torch.testing.assert_close(helper_loss(X[:, J:], SH, R) + energy, direct, atol=1e-9, rtol=1e-9)
    # the displacement prior: + nu sum_{q, h, i: w_ih > 0} ||(X_qh - X0_qh) v~_i||^2, exactly
    nu, X0 = 0.3, X[:, torch.tensor([0, 2])]  # the helpers' "parents": joints 0 and 2
    SHp, Rp, const = add_displacement_prior(SH, R, vh, Wh, X0, nu=nu)
    disp = torch.einsum("qhab,ib->qhia", (X[:, J:] - X0)[..., :3, :], vh)  # (Q, H, V, 3)
    prior = nu * ((disp**2).sum(-1) * (Wh > 0).T[None]).sum()
    torch.testing.assert_close(helper_loss(X[:, J:], SHp, Rp) + energy + const, direct + prior, atol=1e-9, rtol=1e-9)
    assert float(prior) > 0 and add_displacement_prior(SH, R, vh, Wh, X0, nu=0.0) == (SH, R, 0.0)


def _kkt_brute_force(A, b, mask):
    """Exact simplex-QP optimum by enumerating supports (small C)."""
    C = b.shape[0]
    best, best_w = math.inf, None
    free = [i for i in range(C) if mask[i]]
    for n in range(1, len(free) + 1):
        for sup in combinations(free, n):
            s = list(sup)
            K = torch.zeros(n + 1, n + 1, dtype=D)
            K[:n, :n], K[:n, n], K[n, :n] = A[s][:, s], 1.0, 1.0
            try:
                sol = torch.linalg.solve(K, torch.cat([b[s], torch.ones(1, dtype=D)]))
            except RuntimeError:
                continue
            if bool((sol[:n] >= -1e-12).all()):
                wv = torch.zeros(C, dtype=D)
                wv[s] = sol[:n].clamp(min=0)
                f = float(wv @ A @ wv - 2 * b @ wv)
                if f < best:
                    best, best_w = f, wv
    return best, best_w


def test_simplex_qp_is_exact():
    g = torch.Generator().manual_seed(4)
    V, C = 40, 5
    L = torch.randn(V, 8, C, generator=g, dtype=D)
    A = L.transpose(1, 2) @ L
    b = torch.randn(V, C, generator=g, dtype=D) * 2
    mask = torch.rand(V, C, generator=g) > 0.25
    mask[:, 0] = True
    w = simplex_qp(A, b, mask, w0=torch.rand(V, C, generator=g, dtype=D))
    assert bool((w >= 0).all()) and bool((w[~mask] == 0).all())
    torch.testing.assert_close(w.sum(1), torch.ones(V, dtype=D))
    for i in range(V):
        f_best, w_best = _kkt_brute_force(A[i], b[i], mask[i])
        f = float(w[i] @ A[i] @ w[i] - 2 * b[i] @ w[i])
        assert f == pytest.approx(f_best, abs=1e-9)
        torch.testing.assert_close(w[i], w_best, atol=1e-6, rtol=0)


# ------------------------------------------------------------------------------------------ options
def test_locked_vertices_keep_their_weights():
    src, P, Y = _bulge_case(Q=20)
    lock = torch.zeros(src.num_vertices, dtype=torch.bool)
    lock[::2] = True
    fitter = SSDSFitter(_cfg(max_helpers=1, max_rounds=8)).fit(src, P, Y, lock=lock)
    W = sparse_to_dense(fitter.rig_.weight_indices, fitter.rig_.weight_values, fitter.rig_.num_bones)
    W_src = sparse_to_dense(src.weight_indices, src.weight_values, fitter.rig_.num_bones)
    torch.testing.assert_close(W[lock], W_src[lock], atol=1e-15, rtol=0)
    assert not torch.allclose(W[~lock], W_src[~lock])
    assert fitter.rig_.num_helpers == 1


def test_smoothness_makes_weights_smoother():
    src, P, Y, _ = _lbs_case(Q=12)
    edges_energy = []
    for lam in (0.0, 1e-2):
        fitter = SSDSFitter(_cfg(init_weights="proximity", smoothness=lam)).fit(src, P, Y)
        rig = fitter.rig_
        edges_energy.append(float(laplacian_smoothness(rig.weight_indices, rig.weight_values, mesh_edges(rig.faces))))
        assert math.isfinite(fitter.history_[-1]["loss"])
    assert edges_energy[1] < 0.9 * edges_energy[0]


@pytest.mark.parametrize("method", ["lbfgs", "adam"])
def test_softmax_weight_optimisers_reduce_the_error(method):
    src, P, Y, _ = _lbs_case(Q=12)
    cfg = _cfg(init_weights="proximity", weights_optimizer=method, weights_iterations=60, max_rounds=3)
    calls = []
    fitter = SSDSFitter(cfg, callbacks=[lambda f, info: calls.append(info)]).fit(src, P, Y)
    init = SSDSFitter(replace(cfg, max_rounds=1, weights_iterations=1)).fit(src, P, Y)
    assert fitter.history_[-1]["rmse"] < 0.5 * init.history_[-1]["rmse"]
    assert bool(((fitter.rig_.weight_values > 0).sum(1) <= 4).all())
    torch.testing.assert_close(fitter.rig_.weight_values.sum(1), torch.ones(src.num_vertices, dtype=D))
    assert [c["round"] for c in calls] == [0, 1, 2] and [c["final"] for c in calls] == [False, False, True]
    assert {"round", "helpers", "loss", "rmse", "rmse_pct_bbox", "seconds", "inserted"} <= set(calls[0])


def test_target_rmse_stops_early_and_float32_default():
    src, P, Y = _bulge_case(Q=16)
    fitter = SSDSFitter(SSDSConfig(max_helpers=3, target_rmse=0.02)).fit(src, P.float(), Y.float())
    assert len(fitter.history_) == 1 and fitter.rig_.num_helpers == 0  # LBS alone is within 2 % of the diagonal
    assert fitter.rig_.weight_values.dtype == torch.float32 and fitter.helper_translation_.dtype == torch.float32
    assert set(fitter.stage_seconds_) >= {"prepare", "weights", "evaluate"}


def test_divergence_raises_a_clear_error():
    src, P, Y = _bulge_case(Q=16)
    cfg = _cfg(max_helpers=1, helper_optimizer="adam", helper_lr=1e6, helper_iterations=20)
    with pytest.raises(FitDivergedError, match=r"helper step of round \d+"):
        SSDSFitter(cfg).fit(src, P, Y)


def test_bad_config_and_inputs_are_refused():
    with pytest.raises(ValueError, match="SSDSConfig.max_influences"):
        SSDSFitter(SSDSConfig(max_influences=0))
    with pytest.raises(ValueError, match="SSDSConfig.helper_init_weight"):
        SSDSFitter(SSDSConfig(helper_init_weight=1.5))
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match=r"SSDSConfig\.helper_growth must be an integer in \[0, 1024\], got"):
            SSDSFitter(SSDSConfig(helper_growth=bad))
    for field, bad in (("helper_optimizer", "gauss"), ("weights_optimizer", "lm"), ("init_weights", "skin")):
        # built directly (no config-file type check): validate names the field, the choices and the value
        with pytest.raises(ConfigError, match=rf"SSDSConfig\.{field} must be '.*', got '{bad}'"):
            SSDSFitter(SSDSConfig(**{field: bad}))
    src, P, Y, _ = _lbs_case(Q=5)
    with pytest.raises(ValueError, match=r"SSDSFitter.fit: poses: expected shape \(Q, 4, 4\)"):
        SSDSFitter(_cfg()).fit(src, P[:, :3], Y)
    with pytest.raises(ValueError, match=r"SSDSFitter.fit: vertices: expected shape \(5, 240, 3\)"):
        SSDSFitter(_cfg()).fit(src, P, Y[:, :10])
    with pytest.raises(ValueError, match="no dependency matrix"):
        SSDSFitter(_cfg(init_weights="dependency")).fit(src, P, Y)
    with pytest.raises(RuntimeError, match="fit"):
        SSDSFitter().reconstruct()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_fit_matches_cpu():
    src, P, Y = _bulge_case(Q=16)
    cfg = _cfg(max_helpers=1, max_rounds=6)
    cpu = SSDSFitter(cfg).fit(src, P, Y)
    gpu = SSDSFitter(replace(cfg, device="cuda")).fit(src, P, Y)
    assert gpu.rig_.weight_values.device.type == "cuda"
    assert gpu.history_[-1]["rmse"] == pytest.approx(cpu.history_[-1]["rmse"], rel=1e-3)


def test_fit_is_deterministic():
    src, P, Y = _bulge_case(Q=12)
    cfg = _cfg(max_helpers=1, max_rounds=6)
    a, b = SSDSFitter(cfg).fit(src, P, Y), SSDSFitter(cfg).fit(src, P, Y)
    assert torch.equal(a.helper_translation_, b.helper_translation_)
    assert torch.equal(a.rig_.weight_values, b.rig_.weight_values)


def _best_rmse_per_helper_count(fitter) -> dict[int, float]:
    best: dict[int, float] = {}
    for h in fitter.history_:
        best[h["helpers"]] = min(best.get(h["helpers"], math.inf), h["rmse"])
    return best


def test_cylinder_demo_one_helper_five_times_better_and_in_the_bulge():
    from torchrig.sampling import random_poses

    src = demos.make_demo("cylinder")
    poses = random_poses(src.skeleton, 120, seed=1)
    with torch.no_grad():
        y = src.deform(poses)
    f0 = SSDSFitter(SSDSConfig(max_helpers=0)).fit(src, poses, y)
    f1 = SSDSFitter(SSDSConfig(max_helpers=1, helper_prior=0.0)).fit(src, poses, y)  # the plain objective
    assert f0.history_[-1]["rmse"] > 5 * f1.history_[-1]["rmse"]
    # the helper takes the vertices the weights-only fit gets worst (the bulge behind the elbow)
    rig = f1.rig_
    helper_weight = (rig.weight_values * (rig.weight_indices >= rig.skeleton.num_joints)).sum(1)
    e0 = f0.vertex_rmse()
    worst = e0 > torch.quantile(e0, 0.95)
    assert helper_weight[worst].mean() > 0.3 and helper_weight[worst].mean() > 5 * helper_weight[~worst].mean()
    assert rig.skeleton.names[int(rig.helper_parents[0])] in ("root", "elbow")


@pytest.mark.parametrize("name", ["psd_arm", "muscle_leg"])
def test_each_added_helper_lowers_the_training_error_on_the_demos(name):
    from torchrig.sampling import random_poses

    src = demos.make_demo(name)
    poses = random_poses(src.skeleton, 100, seed=2)
    with torch.no_grad():
        y = src.deform(poses)
    best = _best_rmse_per_helper_count(SSDSFitter(SSDSConfig(max_helpers=3)).fit(src, poses, y))
    assert sorted(best) == [0, 1, 2, 3]
    assert best[0] > best[1] > best[2] > best[3]
