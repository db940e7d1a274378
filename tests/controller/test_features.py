"""torchrig.controller.features: monomials against brute-force enumeration, base features, gradients, targets.

(Feature counts, named values at degree 2 and the target round trip are in tests/controller/test_estimator.py.)
"""

import itertools
import math

import pytest
import torch

from torchrig.controller.features import (
    TARGETS_PER_HELPER,
    decode_targets,
    encode_targets,
    evaluate_monomials,
    feature_joints,
    feature_names,
    monomials,
    pose_features,
    relative_vector,
    target_names,
)
from torchrig.rotations import quat_multiply, random_quat, rotvec_to_quat

D = torch.float64
PARENTS = [-1, 0, 1, 1]


def _brute(J, degree, interactions, parents):
    """Every monomial of degree 1..d of the 3J base features allowed by ``interactions``, sorted as documented."""
    out = []
    for k in range(1, degree + 1):
        for m in itertools.combinations_with_replacement(range(3 * J), k):
            joints = {i // 3 for i in m}
            ok = (
                k == 1
                or interactions == "all"
                or (interactions in ("joint", "parent") and len(joints) == 1)
                or (
                    interactions == "parent"
                    and len(joints) == 2
                    and any(parents[b] == a for a in joints for b in joints)
                )
            )
            if ok:
                out.append(m)
    return sorted(out, key=lambda m: (len(m), m))


@pytest.mark.parametrize("interactions", ["none", "joint", "parent", "all"])
@pytest.mark.parametrize("degree", [1, 2, 3])
def test_monomials_are_exactly_the_allowed_products_in_order(interactions, degree):
    J = 4
    mono = monomials(J, degree, interactions, PARENTS)
    assert mono.shape[1] == degree and mono.dtype == torch.long
    rows = [tuple(i for i in row if i < 3 * J) for row in mono.tolist()]
    assert rows == _brute(J, degree, interactions, PARENTS)
    assert all(row[len(r) :] == [3 * J] * (degree - len(r)) for row, r in zip(mono.tolist(), rows, strict=True))


def test_evaluate_monomials_is_the_product_of_the_indexed_features():
    g = torch.Generator().manual_seed(0)
    base = torch.randn(5, 6, generator=g, dtype=D)
    mono = monomials(2, 3, "all")
    X = evaluate_monomials(base, mono)
    for p, row in enumerate(mono.tolist()):
        expected = torch.ones(5, dtype=D)
        for i in row:
            if i < 6:
                expected = expected * base[:, i]
        torch.testing.assert_close(X[:, p], expected)
    with pytest.raises(ValueError, match=r"base features must have shape \(N, 3J\), got \(6,\)"):
        evaluate_monomials(base[0], mono)


def test_relative_vector_is_sin_half_angle_times_axis():
    g = torch.Generator().manual_seed(1)
    rest = random_quat(3, generator=g, dtype=D)
    axis = torch.nn.functional.normalize(torch.randn(7, 3, 3, generator=g, dtype=D), dim=-1)
    angle = torch.rand(7, 3, 1, generator=g, dtype=D) * 3.0
    q = quat_multiply(rest, rotvec_to_quat(axis * angle))
    u = relative_vector(2.5 * q, rest)  # rotations are normalised
    torch.testing.assert_close(u, torch.sin(angle / 2) * axis)
    torch.testing.assert_close(relative_vector(-q, rest), u)  # q and -q: the same rotation
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 3, 4\) \(J=3\), got \(7, 2, 4\)"):
        relative_vector(q[:, :2], rest)


def test_base_features_are_half_the_rotation_vector_near_rest():
    v = torch.tensor([[[1e-3, -2e-3, 5e-4]]], dtype=D)
    X = pose_features(rotvec_to_quat(v), 1, "none")
    torch.testing.assert_close(X[0], v[0, 0] / 2, atol=1e-9, rtol=0)  # u = v / 2 + O(|v|^3)


def test_pose_features_gradients():
    g = torch.Generator().manual_seed(2)
    v = torch.randn(3, 3, 3, generator=g, dtype=D)
    v = 2.5 * v / v.norm(dim=-1, keepdim=True) * torch.rand(3, 3, 1, generator=g, dtype=D)  # angles < 2.5: w > 0.3
    rel = (1.3 * rotvec_to_quat(v)).requires_grad_(True)  # away from w = 0 (canonical sign flip), not unit
    assert torch.autograd.gradcheck(lambda r: pose_features(r, 3, "parent", [-1, 0, 1]), (rel,))


def test_option_and_parent_errors():
    with pytest.raises(ValueError, match="degree: expected an integer >= 1, got 0"):
        monomials(3, 0)
    with pytest.raises(ValueError, match="degree: expected an integer >= 1, got 2.0"):
        monomials(3, 2.0)
    with pytest.raises(ValueError, match='interactions="parent" needs the joint parents'):
        monomials(3, 2, "parent")
    with pytest.raises(ValueError, match="parents: expected 3 entries"):
        monomials(3, 2, "parent", [-1, 0])
    with pytest.raises(ValueError, match=r"parents\[1\]: expected -1 or a parent index < 1, got 2"):
        monomials(3, 2, "parent", torch.tensor([-1, 2, 0]))
    with pytest.raises(ValueError, match=r"relative must have shape \(N, J, 4\)"):
        pose_features(torch.zeros(3, 4))


def test_feature_names_and_joints():
    mono = monomials(2, 3, "all")
    names = feature_names(mono, ["hip", "knee"])
    assert len(names) == mono.shape[0] == math.comb(6 + 3, 3) - 1
    assert names[:3] == ["hip.x", "hip.y", "hip.z"]
    assert "hip.x^3" in names and "hip.x^2*knee.z" in names and "hip.y*knee.x*knee.z" in names
    assert len(set(names)) == len(names)
    joints = feature_joints(mono, 2)
    for n, js in zip(names, joints, strict=True):
        assert js == frozenset(["hip", "knee"].index(p.split(".")[0]) for p in n.split("*"))
    assert feature_names(torch.tensor([[6, 6]]), ["hip", "knee"]) == ["1"]


def test_target_layout_and_decoding_zero_gives_the_rest():
    assert target_names(["a", "b"])[:4] == ["a.tx", "a.ty", "a.tz", "a.rx"] and len(target_names(["a", "b"])) == 18
    assert target_names(["b"])[-1] == "b.sz" and TARGETS_PER_HELPER == 9
    g = torch.Generator().manual_seed(3)
    t0, q0 = torch.randn(2, 3, generator=g, dtype=D), random_quat(2, generator=g, dtype=D)
    s0 = torch.rand(2, 3, generator=g, dtype=D) + 0.5
    t, q, s = decode_targets(torch.zeros(4, 2, 9, dtype=D), t0, q0, s0)
    torch.testing.assert_close(t, t0.expand(4, 2, 3))
    torch.testing.assert_close(s, s0.expand(4, 2, 3))
    torch.testing.assert_close((q * q0).sum(-1).abs(), torch.ones(4, 2, dtype=D))
    y = torch.randn(4, 2, 9, generator=g, dtype=D) * 0.5
    t, q, s = decode_targets(y, t0, q0, s0)
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(4, 2, dtype=D))
    assert bool((s > 0).all())
    torch.testing.assert_close(encode_targets(t, q, s, t0, q0, s0), y)  # |rotvec| < pi: exact round trip


def test_encode_targets_names_the_wrong_shape():
    t = torch.zeros(2, 3, 3, dtype=D)
    q = torch.zeros(2, 3, 4, dtype=D)
    q[..., 3] = 1
    s = torch.ones(2, 3, 3, dtype=D)
    rest = (torch.zeros(3, 3, dtype=D), q[0], torch.ones(3, 3, dtype=D))
    with pytest.raises(ValueError, match=r"helper_rotation: expected shape \(2, 3, 4\), got \(2, 3, 3\)"):
        encode_targets(t, q[..., :3], s, *rest)
    with pytest.raises(ValueError, match=r"rest_scale: expected shape \(3, 3\), got \(2, 3\)"):
        encode_targets(t, q, s, rest[0], rest[1], rest[2][:2])
    with pytest.raises(ValueError, match=r"helper_translation: expected shape \(Q, H, 3\)"):
        encode_targets(t[0], q, s, *rest)
    with pytest.raises(ValueError, match="positive"):
        encode_targets(t, q, s, rest[0], rest[1], 0 * rest[2])
