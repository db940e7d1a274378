"""torchrig.fit.helper_lm: the analytic pieces of the Levenberg-Marquardt helper step and its guarantees.

(The optimum, group splitting and the LBFGS hand-over are in tests/fit/test_ssds.py.)
"""

import pytest
import torch

from torchrig.fit.helper_lm import _KIJ, _SK, _coupled_groups, _skew_columns, helper_step_lm
from torchrig.fit.quadratic import helper_loss, homogeneous
from torchrig.fit.steps import FitDivergedError, HelperProblem
from torchrig.rotations import quat_normalize, random_quat, trs_to_matrix

D = torch.float64

pytestmark = pytest.mark.usefixtures("one_thread")


def _hat(w):
    """``[w]_x (3, 3)`` of ``w (3,)``, differentiable."""
    z = torch.zeros((), dtype=w.dtype)
    return torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]), torch.stack([-w[1], w[0], z])])


def test_skew_columns_are_cross_products_with_the_basis():
    g = torch.Generator().manual_seed(0)
    Dm = torch.randn(2, 3, 5, generator=g, dtype=D)
    out = _skew_columns(Dm)
    assert out.shape == (2, 3, 5, 3)
    for k in range(3):
        e = torch.zeros(3, dtype=D)
        e[k] = 1.0
        ref = torch.linalg.cross(e.expand(2, 5, 3), Dm.transpose(1, 2)).transpose(1, 2)
        torch.testing.assert_close(out[..., k], ref)
    for i in range(3):
        w = torch.zeros(3, dtype=D)
        w[i] = 1.0
        torch.testing.assert_close(_SK[i], _hat(w))


def test_kij_is_the_hessian_of_the_rotation_exponential_at_zero():
    g = torch.Generator().manual_seed(1)
    G = torch.randn(3, 3, generator=g, dtype=D)
    hess = torch.autograd.functional.hessian(
        lambda w: (G * torch.linalg.matrix_exp(_hat(w))).sum(), torch.zeros(3, dtype=D)
    )
    torch.testing.assert_close(hess, torch.einsum("ab,ijab->ij", G, _KIJ), atol=1e-12, rtol=0)
    torch.testing.assert_close(_KIJ, _KIJ.transpose(0, 1))


def test_coupled_groups_are_the_connected_components():
    S = torch.zeros(5, 5, 4, 4, dtype=D)
    for h in range(5):
        S[h, h] = torch.eye(4, dtype=D)
    assert _coupled_groups(S) == [[0], [1], [2], [3], [4]]
    S[0, 3, 1, 2] = S[3, 0, 2, 1] = -1e-200  # any non-zero entry couples
    S[3, 4, 0, 0] = S[4, 3, 0, 0] = 2.0  # 0-3-4 by transitivity
    assert _coupled_groups(S) == [[0, 3, 4], [1], [2]]


def _problem(rigid=False, Q=4, H=2, V=40, seed=3, noise=0.25):
    g = torch.Generator().manual_seed(seed)

    def aff(*sh):
        s = torch.exp(0.2 * torch.randn(*sh, 3, generator=g, dtype=D))
        return trs_to_matrix(torch.randn(*sh, 3, generator=g, dtype=D), random_quat(*sh, generator=g, dtype=D), s)

    left, right = aff(Q, H), aff(H)
    vh = homogeneous(torch.randn(V, 3, generator=g, dtype=D))
    wv = (torch.rand(V, H, 1, generator=g, dtype=D) * vh[:, None, :]).reshape(V, 4 * H)
    SH = (wv.T @ wv).reshape(H, 4, H, 4).permute(0, 2, 1, 3)
    t, q = torch.randn(Q, H, 3, generator=g, dtype=D), random_quat(Q, H, generator=g, dtype=D)
    ls = torch.zeros(Q, H, 3, dtype=D) if rigid else 0.3 * torch.randn(Q, H, 3, generator=g, dtype=D)
    X = (left @ trs_to_matrix(t, q, ls.exp()) @ right)[..., :3, :]
    R = torch.einsum("qgcb,hgab->qhca", X, SH)  # the optimum is X
    energy = float(-helper_loss(X, SH, R)) + 1.0

    def make(t0, q0, ls0):
        return HelperProblem(translation=t0, rotation=q0, log_scale=ls0, left=left, right=right, SH=SH, R=R,
                             energy=energy, rigid=rigid)  # fmt: skip

    start = (t + noise * torch.randn(Q, H, 3, generator=g, dtype=D),
             quat_normalize(q + noise * torch.randn(Q, H, 4, generator=g, dtype=D)),
             ls + (0 if rigid else noise) * torch.randn(Q, H, 3, generator=g, dtype=D))  # fmt: skip
    return make, (t, q, ls), start, energy


def _relative_loss(problem):
    X = problem.left @ trs_to_matrix(problem.translation, problem.rotation, problem.log_scale.exp()) @ problem.right
    return (float(helper_loss(X, problem.SH, problem.R)) + problem.energy) / problem.energy


@pytest.mark.parametrize("rigid", [False, True])
def test_started_at_the_optimum_it_stays_there(rigid):
    make, truth, _, energy = _problem(rigid)
    t, q, ls, loss = helper_step_lm(make(*truth), 10)
    assert loss == pytest.approx(1.0 / energy, rel=1e-9)
    torch.testing.assert_close(t, truth[0], atol=1e-7, rtol=0)
    torch.testing.assert_close(ls, truth[2], atol=1e-7, rtol=0)
    torch.testing.assert_close(q * torch.sign(q[..., 3:]), truth[1] * torch.sign(truth[1][..., 3:]), atol=1e-7, rtol=0)


@pytest.mark.parametrize("rigid", [False, True])
def test_newton_steps_converge_fast_and_never_raise_the_loss(rigid):
    make, truth, start, energy = _problem(rigid)
    problem = make(*start)
    begin = _relative_loss(problem)
    losses = [helper_step_lm(problem, n, tolerance=0.0)[3] for n in (1, 2, 4, 12)]
    assert losses[0] <= begin
    assert all(b <= a + 1e-15 for a, b in zip(losses, losses[1:], strict=False))
    assert losses[-1] == pytest.approx(1.0 / energy, rel=1e-9)  # a dozen iterations reach the optimum
    t, q, ls, _ = helper_step_lm(problem, 12, tolerance=0.0)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(q.shape[:2], dtype=D))
    if rigid:
        assert torch.equal(ls, torch.zeros_like(ls))
    torch.testing.assert_close(t, truth[0], atol=1e-5, rtol=0)


def test_the_reported_loss_is_the_relative_loss_of_the_returned_transforms():
    make, _, start, _ = _problem(seed=4)
    t, q, ls, loss = helper_step_lm(make(*start), 3)
    assert loss == pytest.approx(_relative_loss(make(t, q, ls)), rel=1e-10)


def test_a_non_finite_problem_raises_a_clear_error():
    make, _, start, _ = _problem(seed=5)
    problem = make(*start)
    problem.R = problem.R.clone()
    problem.R[0, 0, 0, 0] = float("nan")
    with pytest.raises(FitDivergedError, match="Levenberg-Marquardt helper step"):
        helper_step_lm(problem, 3)


@pytest.mark.parametrize("method", ["lm", "lbfgs"])
def test_log_scales_stay_inside_max_log_scale(method):
    from dataclasses import replace

    from torchrig.fit.steps import helper_step

    make, truth, start, _ = _problem(seed=6, noise=0.05)
    big = 1.5 * truth[2] / truth[2].abs().max()  # an optimum whose log-scales reach +-1.5
    problem = make(truth[0], truth[1], big)
    X = (problem.left @ trs_to_matrix(truth[0], truth[1], big.exp()) @ problem.right)[..., :3, :]
    problem.R = torch.einsum("qgcb,hgab->qhca", X, problem.SH)
    problem.log_scale = start[2]
    for bound in (6.0, 1.0):
        p = replace(problem, max_log_scale=bound)
        if method == "lm":
            _, _, ls, loss = helper_step_lm(p, 30, tolerance=0.0)
        else:
            _, _, ls, loss = helper_step(p, "lbfgs", 50, None)
        assert float(ls.abs().max()) <= bound + 1e-12
        if bound == 6.0:  # the optimum is inside the bound (Levenberg-Marquardt reaches it)
            assert method != "lm" or float((ls - big).abs().max()) < 1e-3
            free = loss
        else:  # the bound binds: it costs loss, and some log-scale sits on it
            assert loss > free
            assert float(ls.abs().max()) == pytest.approx(bound, abs=1e-9)
