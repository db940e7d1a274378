"""The top-K NNLS weight re-solve (torchrig.refine.weight_solve)."""

import pytest
import torch

from torchrig.demos import make_demo
from torchrig.refine.weight_solve import resolve_weights, weight_normal_equations
from torchrig.sampling import random_poses
from torchrig.skinning import lbs, top_k_weights


def _case(noise: float, seed: int = 0):
    """The branched demo's skeleton + 3 extra free bones; targets from known 4-sparse weights."""
    src = make_demo("branched", dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    poses = random_poses(src.skeleton, 40, seed=seed).double()
    joints = src.skin_transforms(poses)  # (Q, J, 4, 4)
    Q, J = joints.shape[:2]
    extra = torch.eye(4, dtype=torch.float64).repeat(Q, 3, 1, 1)
    extra[..., :3, :] += 0.1 * torch.randn(Q, 3, 3, 4, generator=g, dtype=torch.float64)
    m = torch.cat([joints, extra], 1)
    V, B = src.num_vertices, J + 3
    dense = torch.zeros(V, B, dtype=torch.float64).scatter_(1, src.weight_indices, src.weight_values)
    dense[:, J:] = 0.3 * torch.rand(V, 3, generator=g, dtype=torch.float64) * (dense[:, :1] > 0.2)
    true_idx, true_val = top_k_weights(dense / dense.sum(1, keepdim=True), 4)
    true_val = true_val / true_val.sum(1, keepdim=True)
    y = lbs(src.bind_vertices, m, true_idx, true_val)
    y = y + noise * torch.randn(y.shape, generator=g, dtype=torch.float64)
    return src, m, y, true_idx, true_val


def _rmse(src, m, y, idx, val) -> float:
    return float(torch.sqrt(((lbs(src.bind_vertices, m, idx, val) - y) ** 2).sum(-1).mean()))


def test_normal_equations_give_the_error():
    src, m, y, idx, val = _case(noise=0.01)
    G, g, yy = weight_normal_equations(src.bind_vertices, m, y)
    w = torch.zeros(src.num_vertices, m.shape[1], dtype=torch.float64).scatter_(1, idx, val)
    err = torch.einsum("vb,vbc,vc->v", w, G, w) - 2 * (g * w).sum(1) + yy
    direct = ((lbs(src.bind_vertices, m, idx, val) - y) ** 2).sum(-1).sum(0)
    torch.testing.assert_close(err, direct, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_resolve_lowers_the_error_and_keeps_valid_weights(noise):
    src, m, y, true_idx, true_val = _case(noise)
    # start from the true supports with equal weights: clearly worse than the truth
    on = (true_val > 0).double()
    start_idx, start_val = true_idx, on / on.sum(1, keepdim=True)
    before = _rmse(src, m, y, start_idx, start_val)
    res = resolve_weights(src.bind_vertices, src.faces, m, y, start_idx, start_val, max_influences=4, rings=2)
    after = _rmse(src, m, y, res.weight_indices, res.weight_values)
    assert res.weight_indices.shape == (src.num_vertices, 4)
    assert (res.weight_values >= 0).all()
    torch.testing.assert_close(res.weight_values.sum(1), torch.ones(src.num_vertices, dtype=torch.float64))
    assert after <= before + 1e-12
    assert after < 0.5 * before
    assert res.rmse_after == pytest.approx(after, rel=1e-6, abs=1e-5 * before)
    assert res.rmse_before == pytest.approx(before, rel=1e-6)
    if noise == 0.0:  # the exact weights are recovered where the candidates hold them
        assert after < 1e-3 * before
    # the re-solve is idempotent in error: a second pass cannot raise it
    again = resolve_weights(src.bind_vertices, src.faces, m, y, res.weight_indices, res.weight_values, 4)
    assert again.rmse_after <= res.rmse_after + 1e-12


def test_resolve_never_raises_a_vertex_error_and_respects_k():
    src, m, y, true_idx, true_val = _case(noise=0.02, seed=1)
    res = resolve_weights(src.bind_vertices, src.faces, m, y, true_idx, true_val, max_influences=2)
    assert (res.weight_values > 0).sum(1).max() <= 2
    assert res.weight_indices.shape[1] == 2
    G, g, yy = weight_normal_equations(src.bind_vertices, m, y)

    def per_vertex(idx, val):
        w = torch.zeros(src.num_vertices, m.shape[1], dtype=torch.float64).scatter_(1, idx, val)
        return torch.einsum("vb,vbc,vc->v", w, G, w) - 2 * (g * w).sum(1) + yy

    # vertices that had <= 2 influences may only improve
    few = (true_val > 0).sum(1) <= 2
    assert (per_vertex(res.weight_indices, res.weight_values)[few] <= per_vertex(true_idx, true_val)[few] + 1e-9).all()


def test_fewer_bones_than_slots_pads_with_bone_0_at_weight_0():
    """K = 4 slots over B = 3 bones (a rig with J + H < K): K columns come back, the extra ones padding."""
    src, m, y, true_idx, true_val = _case(noise=0.0)
    m3 = m[:, :3]
    dense = torch.zeros(src.num_vertices, 3, dtype=torch.float64)
    dense[:, 0] = 1.0
    idx = torch.zeros(src.num_vertices, 4, dtype=torch.long)
    val = torch.zeros(src.num_vertices, 4, dtype=torch.float64)
    val[:, 0] = 1.0
    y3 = lbs(src.bind_vertices, m3, *top_k_weights(dense + 0.5 * (torch.arange(3) == 1).double(), 2))
    res = resolve_weights(src.bind_vertices, src.faces, m3, y3, idx, val, max_influences=4)
    assert res.weight_indices.shape == (src.num_vertices, 4) and res.weight_values.shape == (src.num_vertices, 4)
    assert (res.weight_values[:, 3] == 0).all() and (res.weight_indices[:, 3] == 0).all()
    torch.testing.assert_close(res.weight_values.sum(1), torch.ones(src.num_vertices, dtype=torch.float64))
    assert res.rmse_after <= res.rmse_before


def test_resolve_rejects_bad_shapes():
    src, m, y, idx, val = _case(noise=0.0)
    with pytest.raises(ValueError, match="targets"):
        resolve_weights(src.bind_vertices, src.faces, m, y[:-1], idx, val)
    with pytest.raises(ValueError, match="max_influences"):
        resolve_weights(src.bind_vertices, src.faces, m, y, idx, val, max_influences=0)
