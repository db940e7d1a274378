"""Sparse skin weights: softmax over each vertex's top-K candidate logits."""

import pytest
import torch

from torchrig.skinning import sparse_to_dense
from torchrig.weights import (
    SparseWeights,
    bone_segments,
    laplacian_smoothness,
    mesh_edges,
    proximity_weights,
    sparse_softmax,
    support_logits,
)

D = torch.float64


def _random_module(V=50, B=9, C=6, K=3, seed=0, lock=None):
    g = torch.Generator().manual_seed(seed)
    cand = torch.stack([torch.randperm(B, generator=g)[:C] for _ in range(V)])
    valid = torch.rand(V, C, generator=g) > 0.2
    valid[:, 0] = True
    logits = torch.randn(V, C, generator=g, dtype=D) * 3
    return SparseWeights(cand, logits, K, B, valid=valid, lock=lock)


def test_weights_are_a_sparse_partition_of_unity():
    sw = _random_module()
    idx, w = sw()
    assert idx.shape == (50, 3) and w.shape == (50, 3)
    assert bool((w >= 0).all())
    torch.testing.assert_close(w.sum(1), torch.ones(50, dtype=D))
    dense = sw.dense()
    assert bool(((dense > 0).sum(1) <= 3).all())
    # exactly zero outside the support: every bone that is not among the top-K valid logits
    z = sw.logits.detach().masked_fill(~sw.valid, -float("inf"))
    top = torch.topk(z, 3, dim=1).indices
    allowed = torch.zeros(50, 9, dtype=torch.bool)
    allowed.scatter_(1, torch.where(sw.valid.gather(1, top), sw.candidates.gather(1, top), 0), True)
    assert bool((dense[~allowed] == 0).all())
    # the kept weights are the softmax of the kept logits
    expect = torch.softmax(z.gather(1, top), dim=1)
    expect = torch.where(sw.valid.gather(1, top), expect, torch.zeros_like(expect))
    expect = expect / expect.sum(1, keepdim=True)
    torch.testing.assert_close(w.sort(1).values, expect.sort(1).values)


def test_padding_slots_carry_exactly_zero_weight():
    cand = torch.tensor([[2, 0, 0, 0]])
    valid = torch.tensor([[True, False, False, False]])
    sw = SparseWeights(cand, torch.zeros(1, 4, dtype=D), k=3, num_bones=3, valid=valid)
    idx, w = sw()
    assert w.tolist() == [[1.0, 0.0, 0.0]]
    assert idx[0, 0] == 2 and idx[0, 1:].tolist() == [0, 0]


def test_candidate_stage_and_gradients():
    sw = _random_module()
    wc = sw.candidate_weights()
    torch.testing.assert_close(wc.sum(1), torch.ones(50, dtype=D))
    assert bool((wc[~sw.valid] == 0).all()) and bool((wc[sw.valid] > 0).all())
    # top-K weights: gradient reaches exactly the support logits
    idx, w = sw()
    (w * torch.arange(3, dtype=D)).sum().backward()
    g = sw.logits.grad
    assert bool((g[~sw.support()] == 0).all())
    assert bool((g[sw.support()] != 0).any())


def test_from_dense_reproduces_weights_and_ranks_candidates():
    g = torch.Generator().manual_seed(1)
    V, B = 40, 7
    w = torch.rand(V, B, generator=g, dtype=D) * (torch.rand(V, B, generator=g) > 0.6)
    w[:, 3] += 0.01
    w = w / w.sum(1, keepdim=True)
    top_i = torch.topk(w, 3, dim=1).indices
    w3 = torch.zeros_like(w).scatter(1, top_i, w.gather(1, top_i))
    w3 = w3 / w3.sum(1, keepdim=True)
    prior = torch.rand(V, B, generator=g, dtype=D)
    sw = SparseWeights.from_dense(prior, k=3, num_candidates=5, weights=w3, floor=None)
    torch.testing.assert_close(sw.dense(), w3, atol=1e-12, rtol=0)
    # non-support candidates are the best of the prior among the other bones
    for i in range(5):
        others = [b for b in torch.argsort(prior[i], descending=True).tolist() if w3[i, b] == 0]
        cands = set(sw.candidates[i].tolist()) - set(torch.nonzero(w3[i])[:, 0].tolist())
        assert cands == set(others[: len(cands)])
    # more slots than bones: padding slots, invalid until bones are added
    sw2 = SparseWeights.from_dense(prior[:, :3], k=4, num_candidates=6)
    assert sw2.num_candidates == 6 and bool((~sw2.valid[:, 3:]).all()) and sw2.k == 4
    torch.testing.assert_close(sw2().__getitem__(1).sum(1), torch.ones(V, dtype=D))


def test_support_logits_round_trip():
    w = torch.tensor([[0.7, 0.3, 0.0, 0.0], [1e-6, 0.0, 1 - 1e-6, 0.0]], dtype=D)
    valid = torch.ones(2, 4, dtype=torch.bool)
    z = support_logits(w, exact=torch.ones(2, dtype=torch.bool))
    idx, v = sparse_softmax(z, torch.arange(4).expand(2, 4), valid, 4)
    torch.testing.assert_close(sparse_to_dense(idx, v, 4), w, atol=1e-15, rtol=0)
    assert bool((sparse_to_dense(idx, v, 4)[w == 0] == 0).all())
    # with a floor, zero slots rank below every positive slot and start at ~floor relative weight
    zf = support_logits(w, floor=1e-3)
    assert bool((zf[0, 2:] < zf[0, :2].min()).all())
    wc = torch.softmax(zf[0], 0)
    assert 0 < float(wc[2]) < 2e-3


def test_lock_mask_freezes_locked_rows():
    lock = torch.zeros(50, dtype=torch.bool)
    lock[::3] = True
    sw = _random_module(lock=lock)
    before_idx, before_w = (x.clone() for x in sw())
    opt = torch.optim.Adam(sw.parameters(), lr=0.3)
    target = torch.rand(50, 9, dtype=D)
    for _ in range(20):
        opt.zero_grad()
        ((sw.dense() - target) ** 2).sum().backward()
        assert bool((sw.logits.grad[lock] == 0).all())
        opt.step()
    idx, w = sw()
    assert torch.equal(idx[lock], before_idx[lock]) and torch.equal(w[lock], before_w[lock])
    assert not torch.allclose(w[~lock], before_w[~lock])
    # editing never touches locked rows either
    sw.add_bones(1)
    sw.insert_candidate(torch.arange(50), 9, 0.5)
    sw.set_candidates(torch.zeros_like(sw.candidates), sw.valid, torch.zeros_like(sw.logits))
    idx, w = sw()
    assert torch.equal(idx[lock], before_idx[lock]) and torch.equal(w[lock], before_w[lock])


def test_insert_candidate_and_add_bones():
    sw = _random_module(V=20, B=9, C=6, K=3)
    _, w_old = sw(support=sw.support())
    assert sw.add_bones(2) == [9, 10] and sw.num_bones == 11
    rows = torch.tensor([0, 3, 5])
    sw.insert_candidate(rows, 10, 0.4)
    dense = sw.dense()
    torch.testing.assert_close(dense[rows, 10], torch.full((3,), 0.4, dtype=D))
    torch.testing.assert_close(dense.sum(1), torch.ones(20, dtype=D))
    assert bool((dense[:, 10][[i for i in range(20) if i not in (0, 3, 5)]] == 0).all())
    with pytest.raises(ValueError, match="weight must lie in"):
        sw.insert_candidate(rows, 10, 1.0)
    with pytest.raises(ValueError, match="not in"):
        sw.insert_candidate(rows, 11, 0.5)


def test_laplacian_smoothness_zero_for_constant_weights_and_matches_dense():
    faces = torch.tensor([[0, 1, 2], [1, 3, 2], [2, 3, 4]])
    edges = mesh_edges(faces)
    assert edges.tolist() == [[0, 1], [0, 2], [1, 2], [1, 3], [2, 3], [2, 4], [3, 4]]
    # constant weights, stored in a different slot order per vertex: zero
    idx = torch.tensor([[1, 4, 0], [4, 0, 1], [0, 1, 4], [1, 0, 4], [4, 1, 0]])
    base = {1: 0.5, 4: 0.3, 0: 0.2}
    val = torch.tensor([[base[int(b)] for b in row] for row in idx], dtype=D)
    assert float(laplacian_smoothness(idx, val, edges)) == pytest.approx(0.0, abs=1e-15)
    # random sparse weights (duplicates included): equals the dense computation
    g = torch.Generator().manual_seed(3)
    idx = torch.randint(0, 6, (5, 3), generator=g)
    val = torch.rand(5, 3, generator=g, dtype=D)
    W = sparse_to_dense(idx, val, 6)
    expect = ((W[edges[:, 0]] - W[edges[:, 1]]) ** 2).sum()
    torch.testing.assert_close(laplacian_smoothness(idx, val, edges), expect)
    assert float(expect) > 0


def test_proximity_prefers_the_nearest_bone():
    # a chain along x: joints at 0, 1, 2
    ibm = torch.eye(4, dtype=D).repeat(3, 1, 1)
    ibm[:, 0, 3] = -torch.tensor([0.0, 1.0, 2.0], dtype=D)
    heads, tails = bone_segments(ibm, torch.tensor([-1, 0, 1]))
    torch.testing.assert_close(heads[:, 0], torch.tensor([0.0, 1.0, 2.0], dtype=D))
    torch.testing.assert_close(tails[:, 0], torch.tensor([1.0, 2.0, 2.5], dtype=D))
    v = torch.tensor([[0.5, 0.1, 0.0], [1.5, 0.0, 0.1], [2.3, 0.1, 0.1]], dtype=D)
    w = proximity_weights(v, heads, tails)
    torch.testing.assert_close(w.sum(1), torch.ones(3, dtype=D))
    assert w.argmax(1).tolist() == [0, 1, 2]


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(4, 3\)"):
        SparseWeights(torch.zeros(4, 3, dtype=torch.long), torch.zeros(4, 2), k=2, num_bones=3)
    with pytest.raises(ValueError, match="K <= C"):
        SparseWeights(torch.zeros(4, 3, dtype=torch.long), torch.zeros(4, 3), k=4, num_bones=3)
    with pytest.raises(ValueError, match=r"\[0, 3\)"):
        SparseWeights(torch.full((4, 3), 5), torch.zeros(4, 3), k=2, num_bones=3)
