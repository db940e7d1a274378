"""torchrig.fit.quadratic: the SSDS quadratic forms against brute-force loops and autograd."""

import pytest
import torch

from torchrig.fit.quadratic import (
    bone_gram,
    extend_quadratics,
    helper_loss,
    helper_quadratic,
    homogeneous,
    pose_chunks,
    quadratic_loss,
    slot_error,
    target_matrix,
    vertex_bone_correlation,
    vertex_chunks,
    vertex_quadratic,
)

D = torch.float64


def _transforms(Q, B, g):
    X = torch.eye(4, dtype=D).repeat(Q, B, 1, 1)
    X[..., :3, :] = torch.randn(Q, B, 3, 4, generator=g, dtype=D)
    return X


@pytest.mark.parametrize(("n", "per", "budget"), [(0, 5, 10), (1, 5, 10), (17, 3, 10), (20, 100, 10), (9, 1, 3)])
def test_chunks_tile_the_axis_once_within_the_budget(n, per, budget):
    for sl in (pose_chunks(n, per, budget), vertex_chunks(n, per, budget)):
        covered = [i for s in sl for i in range(s.start, s.stop)]
        assert covered == list(range(n))
        assert all((s.stop - s.start) * per <= max(budget, per) for s in sl)  # at least one per chunk


def test_homogeneous_and_target_matrix_layout():
    g = torch.Generator().manual_seed(0)
    v = torch.randn(5, 3, generator=g)
    vh = homogeneous(v)
    assert vh.dtype == D and torch.equal(vh[:, 3], torch.ones(5, dtype=D)) and torch.equal(vh[:, :3], v.double())
    y = torch.randn(4, 5, 3, generator=g)
    Y = target_matrix(y)
    assert Y.shape == (5, 12) and Y.dtype == D
    for q in range(4):
        for c in range(3):
            assert torch.equal(Y[:, 3 * q + c], y[q, :, c].double())
    with pytest.raises(ValueError, match=r"\(Q, V, 3\).*\(5, 3\)"):
        target_matrix(y[0])


def test_bone_gram_and_correlation_equal_their_sums_over_poses():
    g = torch.Generator().manual_seed(1)
    Q, B, B2, V = 4, 3, 2, 6
    X, X2 = _transforms(Q, B, g), _transforms(Q, B2, g)
    S = bone_gram(X, X2)
    assert S.shape == (B, B2, 4, 4)
    for b in range(B):
        for d in range(B2):
            ref = sum(X[q, b, :3].T @ X2[q, d, :3] for q in range(Q))
            torch.testing.assert_close(S[b, d], ref)
    S1 = bone_gram(X)
    torch.testing.assert_close(S1, S1.transpose(0, 1).transpose(2, 3))  # S_bd = S_db^T
    torch.testing.assert_close(bone_gram(X[..., :3, :]), S1)  # (3, 4) rows are accepted as well
    y = torch.randn(Q, V, 3, generator=g, dtype=D)
    T = vertex_bone_correlation(target_matrix(y), X)
    assert T.shape == (V, B, 4)
    for i in range(V):
        for b in range(B):
            torch.testing.assert_close(T[i, b], sum(X[q, b, :3].T @ y[q, i] for q in range(Q)))


def test_bad_transform_and_target_shapes_are_refused():
    g = torch.Generator().manual_seed(2)
    X = _transforms(3, 2, g)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\) or \(\.\.\., 3, 4\)"):
        bone_gram(X[..., :2, :])
    with pytest.raises(ValueError, match=r"Y must be \(V, 9\) for 3 poses"):
        vertex_bone_correlation(torch.zeros(4, 6, dtype=D), X)


def test_extend_quadratics_equals_the_forms_of_all_bones_at_once():
    g = torch.Generator().manual_seed(3)
    Q, J, H, V = 5, 3, 2, 7
    M, Xh = _transforms(Q, J, g), _transforms(Q, H, g)
    Y = target_matrix(torch.randn(Q, V, 3, generator=g, dtype=D))
    S, T = extend_quadratics(bone_gram(M), vertex_bone_correlation(Y, M), M, Xh, Y)
    allX = torch.cat([M, Xh], 1)
    torch.testing.assert_close(S, bone_gram(allX))
    torch.testing.assert_close(T, vertex_bone_correlation(Y, allX))


def test_the_weights_quadratic_is_the_pose_sum_of_squared_residuals():
    """``w^T A w - 2 b.w + c = sum_q ||y_qi - P_qi w||^2`` for any slot weights, candidates repeated or not."""
    g = torch.Generator().manual_seed(4)
    Q, B, V, C = 6, 5, 8, 3
    X = _transforms(Q, B, g)
    v = torch.randn(V, 3, generator=g, dtype=D)
    y = torch.randn(Q, V, 3, generator=g, dtype=D)
    vh, Y = homogeneous(v), target_matrix(y)
    cand = torch.randint(0, B, (V, C), generator=g)
    cand[0] = torch.tensor([1, 1, 4])  # a repeated candidate
    A, b = vertex_quadratic(vh, bone_gram(X), vertex_bone_correlation(Y, X), cand)
    assert A.shape == (V, C, C) and b.shape == (V, C)
    torch.testing.assert_close(A, A.transpose(1, 2))
    assert float(torch.linalg.eigvalsh(A).min()) > -1e-9 * float(A.abs().max())  # PSD
    w = torch.randn(V, C, generator=g, dtype=D)  # any weights (not only the simplex)
    c = (Y**2).sum(1)
    P = torch.einsum("qvcra,va->qvrc", X[:, cand, :3, :], vh)  # (Q, V, 3, C)
    direct = ((y - (P @ w[None, :, :, None])[..., 0]) ** 2).sum((0, 2))
    torch.testing.assert_close(slot_error(w, A, b, c), direct, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(quadratic_loss(w, A, b, c), direct.sum(), atol=1e-9, rtol=1e-9)


def test_slot_error_is_clamped_at_zero():
    A = torch.ones(2, 1, 1, dtype=D)
    b = torch.ones(2, 1, dtype=D)
    w = torch.ones(2, 1, dtype=D)
    c = torch.tensor([0.5, 2.0], dtype=D)  # 1 - 2 + 0.5 < 0 (inconsistent c): clamped
    assert slot_error(w, A, b, c).tolist() == [0.0, 1.0]
    assert float(quadratic_loss(w, A, b, c)) == pytest.approx(0.5)  # the total is not clamped


def _helper_case(seed=5, Q=3, J=2, H=2, V=9):
    g = torch.Generator().manual_seed(seed)
    vh = homogeneous(torch.randn(V, 3, generator=g, dtype=D))
    y = torch.randn(Q, V, 3, generator=g, dtype=D)
    Wj = torch.rand(V, J, generator=g, dtype=D)
    Wh = torch.rand(V, H, generator=g, dtype=D) * (torch.rand(V, H, generator=g) > 0.3)
    M, Xh = _transforms(Q, J, g), _transforms(Q, H, g)
    return vh, y, Wj, Wh, M, Xh


def test_helper_loss_plus_the_residual_energy_is_the_direct_error():
    vh, y, Wj, Wh, M, Xh = _helper_case()
    SH, R = helper_quadratic(vh, target_matrix(y), Wj, Wh, M)
    resid = y - torch.einsum("vj,qjra,va->qvr", Wj, M[..., :3, :], vh)
    pred_h = torch.einsum("vh,qhra,va->qvr", Wh, Xh[..., :3, :], vh)
    direct, energy = ((resid - pred_h) ** 2).sum(), (resid**2).sum()
    torch.testing.assert_close(helper_loss(Xh, SH, R) + energy, direct, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(helper_loss(Xh[..., :3, :], SH, R), helper_loss(Xh, SH, R))


def test_helper_loss_gradient_matches_its_closed_form_and_gradcheck():
    vh, y, Wj, Wh, M, Xh = _helper_case(seed=6)
    SH, R = helper_quadratic(vh, target_matrix(y), Wj, Wh, M)
    X = Xh[..., :3, :].clone().requires_grad_(True)
    helper_loss(X, SH, R).backward()
    closed = 2 * (torch.einsum("qgca,hgba->qhcb", X.detach(), SH) - R)  # dl/dX_h = 2 (sum_g X_g S_hg^T - R_h)
    torch.testing.assert_close(X.grad, closed, atol=1e-10, rtol=1e-10)
    assert torch.autograd.gradcheck(lambda x: helper_loss(x, SH, R), (X.detach().clone().requires_grad_(True),))
