"""torchrig.fit.steps: the optimiser wrapper, candidate reselection, the safeguard and the two weights solvers."""

import pytest
import torch

from torchrig.fit.qp import simplex_qp
from torchrig.fit.quadratic import (
    BoneQuadratics,
    bone_gram,
    helper_loss,
    homogeneous,
    pool_gradients,
    quadratic_loss,
    slot_error,
    target_matrix,
    vertex_bone_correlation,
    vertex_error,
    vertex_quadratic,
)
from torchrig.fit.steps import (
    FitDivergedError,
    HelperProblem,
    WeightsProblem,
    helper_step,
    minimise,
    reselect_candidates,
    safeguard_weights,
    solve_weights_qp,
    solve_weights_softmax,
    top_k_mask,
)
from torchrig.rotations import quat_normalize, random_quat, trs_to_matrix

D = torch.float64

pytestmark = pytest.mark.usefixtures("one_thread")


# ------------------------------------------------------------------------------------------ minimise
def test_minimise_finds_a_quadratic_minimum_with_either_optimiser():
    target = torch.tensor([1.0, -2.0, 0.5], dtype=D)
    for method, iters, lr, tol in (("lbfgs", 20, None, 1e-12), ("adam", 150, 0.1, 1e-3)):
        p = torch.zeros(3, dtype=D, requires_grad=True)
        loss = minimise([p], lambda p=p: ((p - target) ** 2).sum(), method, iters, lr)
        assert loss < tol
        torch.testing.assert_close(p.detach(), target, atol=tol**0.5 * 3, rtol=0)


def test_minimise_returns_the_start_without_iterations_or_parameters():
    p = torch.ones(2, dtype=D, requires_grad=True)
    assert minimise([p], lambda: (p**2).sum(), "lbfgs", 0, None) == 2.0
    assert minimise([], lambda: torch.tensor(3.0), "adam", 5, None) == 3.0
    assert torch.equal(p.detach(), torch.ones(2, dtype=D))


def test_minimise_restores_the_parameters_when_the_optimiser_makes_things_worse():
    """A bounded loss with a far too large Adam step: worse than the start (but < 100x) is undone."""
    p = torch.tensor([0.05], dtype=D, requires_grad=True)

    def f():
        return 1.5 - torch.exp(-(p**2)).sum()  # min 0.5 at 0, below 1.5; from 0.05 Adam(lr=3) jumps to |p| ~ 3

    start = float(f().detach())
    assert minimise([p], f, "adam", 1, 3.0) == start
    assert torch.equal(p.detach(), torch.tensor([0.05], dtype=D))


def test_minimise_raises_on_blow_up_non_finite_loss_and_unknown_method():
    p = torch.ones(1, dtype=D, requires_grad=True)
    with pytest.raises(FitDivergedError, match="adam optimiser .*lr=1000"):
        minimise([p], lambda: (p**2).sum(), "adam", 1, 1000.0)
    q = torch.ones(1, dtype=D, requires_grad=True)
    with pytest.raises(FitDivergedError, match="from 1 to nan"):
        minimise([q], lambda: torch.sqrt(q).sum(), "adam", 1, 10.0)  # q -> -9
    r = torch.zeros(1, dtype=D, requires_grad=True)
    with pytest.raises(FitDivergedError, match=r"\(non-finite parameters\)"):
        minimise([r], lambda: r.abs().sqrt().sum(), "adam", 1, 0.1)  # a NaN gradient at 0
    with pytest.raises(ValueError, match="unknown optimiser 'sgd'"):
        minimise([p], lambda: (p**2).sum(), "sgd", 3, None)
    assert issubclass(FitDivergedError, RuntimeError)


# ------------------------------------------------------------------------------------------ top-k, candidates
def test_top_k_mask_keeps_the_k_largest_valid_entries():
    w = torch.tensor([[0.1, 0.5, 0.3, 0.9], [0.4, 0.2, 0.0, 0.7]], dtype=D)
    valid = torch.tensor([[True, True, True, False], [True, True, False, False]])
    m = top_k_mask(w, valid, 2)
    assert m.tolist() == [[False, True, True, False], [True, True, False, False]]
    assert torch.equal(top_k_mask(w, valid, 9), valid)  # k > C: every valid slot


def _rig(V=12, B=6, Q=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    X = torch.eye(4, dtype=D).repeat(Q, B, 1, 1)
    X[..., :3, :] = torch.randn(Q, B, 3, 4, generator=g, dtype=D)
    v = torch.randn(V, 3, generator=g, dtype=D)
    y = torch.randn(Q, V, 3, generator=g, dtype=D)
    vh, Y = homogeneous(v), target_matrix(y)
    S, T = bone_gram(X), vertex_bone_correlation(Y, X)
    return BoneQuadratics(vh, S, T, (Y**2).sum(1)), g


def test_reselect_keeps_the_support_and_adds_the_steepest_admissible_bones():
    quad, g = _rig()
    V, B, C = 12, 6, 4
    idx = torch.stack([torch.randperm(B, generator=g)[:2] for _ in range(V)])
    val = torch.rand(V, 2, generator=g, dtype=D)
    val[0, 1] = 0.0  # a zero slot is not support
    val = val / val.sum(1, keepdim=True)
    allowed = torch.rand(V, B, generator=g) > 0.3
    cand, valid, w0 = reselect_candidates(quad, idx, val, allowed, C)
    assert cand.shape == valid.shape == w0.shape == (V, C)
    all_bones = torch.arange(B).expand(V, B)
    grad = pool_gradients(quad, idx, val, all_bones)  # (V, B)
    for i in range(V):
        sup = {int(b) for b, w in zip(idx[i], val[i], strict=True) if w > 0}
        chosen = [int(b) for b, ok in zip(cand[i], valid[i], strict=True) if ok]
        assert len(chosen) == len(set(chosen)) == min(C, len(sup | set(torch.nonzero(allowed[i])[:, 0].tolist())))
        assert sup <= set(chosen)
        assert set(chosen) <= sup | set(torch.nonzero(allowed[i])[:, 0].tolist())
        others = [b for b in range(B) if allowed[i, b] and b not in sup]
        picked = [b for b in chosen if b not in sup]
        rest = [b for b in others if b not in picked]
        if picked and rest:  # the new slots have the most negative derivatives
            assert max(float(grad[i, b]) for b in picked) <= min(float(grad[i, b]) for b in rest) + 1e-12
        dense = torch.zeros(B, dtype=D).scatter_add(0, idx[i], val[i])
        torch.testing.assert_close(w0[i][valid[i]], dense[cand[i][valid[i]]])
        assert bool((cand[i][~valid[i]] == 0).all()) and bool((w0[i][~valid[i]] == 0).all())


def test_reselect_pads_when_fewer_bones_are_admissible_than_slots():
    quad, _ = _rig(V=3)
    idx = torch.tensor([[1], [2], [0]])
    val = torch.ones(3, 1, dtype=D)
    allowed = torch.zeros(3, 6, dtype=torch.bool)
    allowed[:, 4] = True
    cand, valid, w0 = reselect_candidates(quad, idx, val, allowed, 5)
    assert valid.sum(1).tolist() == [2, 2, 2]
    assert [sorted(cand[i][valid[i]].tolist()) for i in range(3)] == [[1, 4], [2, 4], [0, 4]]
    assert w0.sum(1).tolist() == [1.0, 1.0, 1.0]


def test_safeguard_takes_an_alternative_only_where_it_is_better():
    quad, g = _rig(V=10)
    c = quad.c
    cand = torch.stack([torch.randperm(6, generator=g)[:3] for _ in range(10)])
    valid = torch.ones(10, 3, dtype=torch.bool)
    A, b = vertex_quadratic(quad.vh, quad.S, quad.T, cand)
    w_opt = simplex_qp(A, b, valid)
    w_bad = torch.zeros(10, 3, dtype=D)
    w_bad[:, 0] = 1.0
    w = torch.where((torch.arange(10) % 2 == 0)[:, None], w_opt, w_bad)  # even rows optimal, odd rows poor
    problem = WeightsProblem(A, b, cand, valid, w, 3, torch.zeros(10, dtype=torch.bool))  # w: the step's solution
    c2, v2, w2 = safeguard_weights(quad, problem, w, [(cand, w_opt)])
    e_new = vertex_error(quad, c2, w2)
    e_old = slot_error(w, A, b, c)
    assert bool((e_new <= e_old + 1e-9 * c).all())
    torch.testing.assert_close(w2, w_opt)  # every poor row replaced, the optimal rows kept
    replaced = ~torch.isclose(w, w_opt, atol=1e-12, rtol=0).all(1)
    assert bool(replaced[1::2].all()) and not bool(replaced[::2].any())
    assert torch.equal(v2[replaced], w_opt[replaced] > 0) and bool(v2[~replaced].all())
    same = safeguard_weights(quad, problem, w_opt, [(cand[:, :1], torch.ones(10, 1, dtype=D))])
    assert torch.equal(same[0], cand) and torch.equal(same[2], w_opt)  # no better alternative: unchanged


# ------------------------------------------------------------------------------------------ weights solvers
def _weights_problem(V=16, C=5, seed=1):
    quad, g = _rig(V=V, B=7, Q=6, seed=seed)
    cand = torch.stack([torch.randperm(7, generator=g)[:C] for _ in range(V)])
    valid = torch.ones(V, C, dtype=torch.bool)
    valid[:, -1] = torch.rand(V, generator=g) > 0.5
    A, b = vertex_quadratic(quad.vh, quad.S, quad.T, cand)
    w0 = valid.to(D) / valid.sum(1, keepdim=True)
    return A, b, quad.c, cand, valid, w0


def test_the_qp_weights_step_is_exact_and_keeps_at_most_k_influences():
    A, b, c, cand, valid, w0 = _weights_problem()
    V, C = valid.shape
    lock = torch.zeros(V, dtype=torch.bool)
    lock[3] = True
    w = solve_weights_qp(WeightsProblem(A, b, cand, valid, w0, C, lock))  # k = C: the plain QP
    free = simplex_qp(A, b, valid, w0)
    torch.testing.assert_close(w[~lock], free[~lock])
    torch.testing.assert_close(w[3], w0[3])
    w2 = solve_weights_qp(WeightsProblem(A, b, cand, valid, w0, 2, lock))
    assert bool(((w2[~lock] > 0).sum(1) <= 2).all())
    torch.testing.assert_close(w2.sum(1), torch.ones(V, dtype=D))
    # each unlocked row is the exact optimum on its own top-2 support
    sup = w2 > 0
    again = simplex_qp(A, b, sup | (~sup.any(1, keepdim=True)), w2)
    torch.testing.assert_close(w2[~lock], again[~lock], atol=1e-9, rtol=0)
    assert bool((slot_error(w2, A, b, c) >= slot_error(free, A, b, c) - 1e-9 * c).all())


def test_the_smoothness_term_pulls_neighbour_weights_together():
    A, b, c, cand, valid, w0 = _weights_problem(V=6)
    cand[:] = cand[0]  # same bones on every vertex: weights are comparable along edges
    valid[:] = True
    A, b = A.clone(), b.clone()
    edges = torch.tensor([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]])
    lock = torch.zeros(6, dtype=torch.bool)
    w0 = torch.full((6, 5), 0.2, dtype=D)
    rough = solve_weights_qp(WeightsProblem(A, b, cand, valid, w0, 5, lock))
    scale = float(torch.diagonal(A, dim1=1, dim2=2).mean())
    smooth = solve_weights_qp(
        WeightsProblem(A, b, cand, valid, w0, 5, lock, smoothness=10 * scale, edges=edges), sweeps=30
    )

    def energy(w):
        return float(((w[edges[:, 0]] - w[edges[:, 1]]) ** 2).sum())

    assert energy(smooth) < 0.5 * energy(rough)
    torch.testing.assert_close(smooth.sum(1), torch.ones(6, dtype=D))


def test_the_softmax_weights_step_lowers_the_loss_and_respects_locks_and_k():
    A, b, c, cand, valid, w0 = _weights_problem(V=10)
    lock = torch.zeros(10, dtype=torch.bool)
    lock[0] = True
    norm = float(c.sum())
    problem = WeightsProblem(A, b, cand, valid, w0, 3, lock)
    w = solve_weights_softmax(problem, c, norm, method="lbfgs", iterations=30, lr=None)
    assert w.dtype == D and w.shape == (10, 5)
    torch.testing.assert_close(w[0], w0[0])
    assert bool(((w > 0).sum(1)[1:] <= 3).all()) and bool((w[~valid] == 0).all())
    torch.testing.assert_close(w.sum(1), torch.ones(10, dtype=D))
    assert float(quadratic_loss(w, A, b, c)) < float(quadratic_loss(w0, A, b, c))


# ------------------------------------------------------------------------------------------ helper step
def _helper_problem(rigid, Q=3, H=2, V=30, seed=2):
    g = torch.Generator().manual_seed(seed)
    left = trs_to_matrix(torch.randn(Q, H, 3, generator=g, dtype=D), random_quat(Q, H, generator=g, dtype=D))
    right = trs_to_matrix(torch.randn(H, 3, generator=g, dtype=D), random_quat(H, generator=g, dtype=D))
    vh = homogeneous(torch.randn(V, 3, generator=g, dtype=D))
    W = torch.rand(V, H, generator=g, dtype=D)
    wv = (W[:, :, None] * vh[:, None, :]).reshape(V, 4 * H)
    SH = (wv.T @ wv).reshape(H, 4, H, 4).permute(0, 2, 1, 3)
    t, q = torch.randn(Q, H, 3, generator=g, dtype=D), random_quat(Q, H, generator=g, dtype=D)
    ls = torch.zeros(Q, H, 3, dtype=D) if rigid else 0.2 * torch.randn(Q, H, 3, generator=g, dtype=D)
    X = (left @ trs_to_matrix(t, q, ls.exp()) @ right)[..., :3, :]
    R = torch.einsum("qgcb,hgab->qhca", X, SH)  # the optimum is X
    energy = float(-helper_loss(X, SH, R)) + 1.0
    start = HelperProblem(
        translation=t + 0.2 * torch.randn(Q, H, 3, generator=g, dtype=D),
        rotation=quat_normalize(q + 0.1 * torch.randn(Q, H, 4, generator=g, dtype=D)),
        log_scale=ls + (0.0 if rigid else 0.1),
        left=left, right=right, SH=SH, R=R, energy=energy, rigid=rigid, unit=2.0,
    )  # fmt: skip
    return start, (t, q, ls), energy


@pytest.mark.parametrize("rigid", [False, True])
def test_helper_step_reaches_the_known_optimum(rigid):
    problem, (t, q, ls), energy = _helper_problem(rigid)
    t1, q1, ls1, loss = helper_step(problem, "lbfgs", 200, None)
    assert loss == pytest.approx(1.0 / energy, rel=1e-6, abs=1e-9)  # helper_loss = -energy + 1 at the optimum
    torch.testing.assert_close(q1.norm(dim=-1), torch.ones(q1.shape[:2], dtype=D))
    torch.testing.assert_close(t1, t, atol=1e-2, rtol=0)  # LBFGS stops at a relative change of 1e-10
    if rigid:
        assert torch.equal(ls1, torch.zeros_like(ls1))
    else:
        torch.testing.assert_close(ls1, ls, atol=1e-2, rtol=0)
    *_, loss_adam = helper_step(problem, "adam", 3, 1e-3)
    X0 = problem.left @ trs_to_matrix(problem.translation, problem.rotation, problem.log_scale.exp()) @ problem.right
    start = (float(helper_loss(X0, problem.SH, problem.R)) + energy) / energy  # (rigid: log_scale is 0 here)
    assert 1.0 / energy < loss_adam <= start + 1e-12  # never above the start
    with pytest.raises(ValueError, match="unknown optimiser"):
        helper_step(problem, "newton", 3, None)


def test_helper_problem_select_takes_the_helpers_and_resets_the_constant():
    problem, _, _ = _helper_problem(False, H=3)
    problem.constant = 5.0
    sub = problem.select([2, 0], energy=7.0)
    assert sub.energy == 7.0 and sub.constant == 0.0 and sub.rigid is False and sub.unit == 2.0
    assert torch.equal(sub.translation, problem.translation[:, [2, 0]])
    assert torch.equal(sub.right, problem.right[[2, 0]])
    assert torch.equal(sub.SH, problem.SH[[2, 0]][:, [2, 0]])
    assert torch.equal(sub.R, problem.R[:, [2, 0]])
