"""Tests of torchrig.sampling: the SO(3) grid, in-limit sampling, the measures and the pose selection."""

from __future__ import annotations

import math

import pytest
import torch

from torchrig import sampling
from torchrig.deformers import BakedDeformer, LBSDeformer, NotEvaluableError
from torchrig.rotations import (
    axis_angle_to_quat,
    quat_angle,
    quat_conjugate,
    quat_multiply,
    random_quat,
    swing_twist,
    trs_to_matrix,
)
from torchrig.sampling.selection import _farthest_points, _max_coverage
from torchrig.skeleton import JointLimits, Skeleton
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import sparse_to_dense, top_k_weights

pytestmark = pytest.mark.numeric  # rerun under MKL_CBWR=COMPATIBLE by .ci/run

F64 = torch.float64


def _dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Geodesic angles ``(n, m)`` between two sets of rotations."""
    return 2 * torch.acos((a @ b.T).abs().clamp(max=1))


def _min_nn(q: torch.Tensor) -> float:
    d = _dist(q, q)
    d.fill_diagonal_(10.0)
    return float(d.min())


def _min_nn_rows(x: torch.Tensor) -> float:
    d = torch.cdist(x, x)
    d.fill_diagonal_(math.inf)
    return float(d.min())


def tube(
    J: int = 4, rings: int = 6, seg: int = 6, dtype=F64, limits=None, rest=None, mesh_transform=None
) -> tuple[LBSDeformer, torch.Tensor]:
    """A chain of ``J`` unit bones along +x, a tube of radius 0.15 with smooth (logistic) blend weights."""
    t = torch.zeros(J, 3, dtype=dtype)
    t[1:, 0] = 1.0
    rest = torch.tensor([[0.0, 0.0, 0.0, 1.0]] * J, dtype=dtype) if rest is None else rest
    sk = Skeleton([f"j{i}" for i in range(J)], [-1] + list(range(J - 1)), t, rest, limits=limits)
    xs = torch.linspace(0, J, rings * J + 1, dtype=dtype)
    ang = torch.arange(seg, dtype=dtype) * 2 * math.pi / seg
    X, A = torch.meshgrid(xs, ang, indexing="ij")
    # the bind pose is the rest pose: place the tube along the rest chain
    rest_globals = sk.rest_globals()
    local = torch.stack([X, 0.15 * torch.cos(A), 0.15 * torch.sin(A)], -1).reshape(-1, 3)
    bone = local[:, 0].floor().clamp(0, J - 1).long()
    offset = local.clone()
    offset[:, 0] -= bone.to(dtype)  # the vertex in its bone's frame
    g = rest_globals[bone]
    verts = (g[:, :3, :3] @ offset[..., None])[..., 0] + g[:, :3, 3]
    x = local[:, 0]
    cum = torch.stack([torch.sigmoid((x - j) / 0.08) if j else torch.ones_like(x) for j in range(J)], 1)
    w = cum.clone()
    w[:, :-1] = cum[:, :-1] - cum[:, 1:]
    idx, val = top_k_weights(w, 3)
    faces = [
        [i * seg + a, (i + 1) * seg + a, i * seg + (a + 1) % seg] for i in range(xs.shape[0] - 1) for a in range(seg)
    ]
    mesh = SkinnedMesh(
        skeleton=sk,
        bind_vertices=verts,
        faces=torch.tensor(faces),
        mesh_transform=mesh_transform,
        weight_indices=idx,
        weight_values=val,
    )
    d = LBSDeformer(mesh)
    return d, sparse_to_dense(idx, val, J)


def tight_limits(J: int = 4) -> JointLimits:
    """Tight, asymmetric limits about tilted axes (one joint with a full twist and a full cone)."""
    axes = torch.tensor([[1.0, 0.2, 0.0], [0.3, 1.0, 0.4], [0.0, 0.0, 1.0], [1.0, -1.0, 0.5]], dtype=F64)[:J]
    return JointLimits(
        twist_axis=axes / axes.norm(dim=1, keepdim=True),
        swing=torch.tensor([0.05, 0.3, math.pi, 1.2], dtype=F64)[:J],
        twist_min=torch.tensor([-0.1, 0.2, -math.pi, -1.0], dtype=F64)[:J],
        twist_max=torch.tensor([0.4, 0.25, math.pi, -0.5], dtype=F64)[:J],
    )


# --- the SO(3) grid ------------------------------------------------------------------------------------
def test_so3_grid_is_incremental_canonical_and_unit():
    g = sampling.so3_grid(700)
    assert g.shape == (700, 4) and g.dtype == F64
    for m in (0, 1, 7, 72, 100, 650):
        assert torch.equal(sampling.so3_grid(m), g[:m])
    assert bool((g[:, 3] >= 0).all())
    torch.testing.assert_close(g.norm(dim=1), torch.ones(700, dtype=F64))
    assert _min_nn(g) > 0.1  # no duplicates
    assert sampling.so3_grid(5, dtype=torch.float32).dtype == torch.float32
    with pytest.raises(ValueError, match="n must be >= 0"):
        sampling.so3_grid(-1)


@pytest.mark.parametrize("n", [30, 200, 648])
def test_so3_grid_is_more_regular_than_random(n):
    g = sampling.so3_grid(n)
    gen = torch.Generator().manual_seed(0)
    probes = random_quat(4000, generator=gen, dtype=F64)
    cover = float(_dist(probes, g).min(1).values.max())
    for _ in range(5):
        r = random_quat(n, generator=gen, dtype=F64)
        assert _min_nn(g) > 1.5 * _min_nn(r)
        assert cover < float(_dist(probes, r).min(1).values.max())


def test_so3_grid_is_haar_uniform():
    for n, tol in [(72, 1e-9), (648, 1e-9), (2000, 3e-3)]:  # complete levels: exact second moments
        q = sampling.so3_grid(n)
        m = (q[:, :, None] * q[:, None, :]).mean(0)
        assert float((m - torch.eye(4, dtype=F64) / 4).abs().max()) < tol
    # rotation angles follow the Haar density (1 - cos t) / pi: CDF (t - sin t) / pi
    t = quat_angle(sampling.so3_grid(2000)).sort().values
    cdf = (t - torch.sin(t)) / math.pi
    ks = float((cdf - torch.arange(1, 2001, dtype=F64) / 2000).abs().max())
    assert ks < 0.04  # a pole-centred ball is a grid's worst test set: n^(-1/3) discrepancy


def test_halton_and_kronecker_sequences():
    h = sampling.halton(120, 3)
    assert h.shape == (120, 3) and bool(((h >= 0) & (h < 1)).all())
    torch.testing.assert_close(h[:4, 0], torch.tensor([0.5, 0.25, 0.75, 0.125], dtype=F64))  # radical inverse
    torch.testing.assert_close(sampling.halton(30, 3, start=20), h[20:50])
    # exact stratification: 120 points put 24 in each fifth of coordinate 2 and 15 in each eighth of coordinate 0
    assert torch.histc(h[:, 2], bins=5, min=0, max=1).tolist() == [24.0] * 5
    assert torch.histc(h[:119, 0], bins=8, min=0, max=1).max() <= 15
    k = sampling.kronecker(200, 6)
    assert k.shape == (200, 6) and bool(((k >= 0) & (k < 1)).all())
    torch.testing.assert_close(sampling.kronecker(30, 6, start=20), k[20:50])
    # every 1-D projection is equidistributed: each tenth of [0, 1) holds 20 +- 6 points
    counts = torch.stack([torch.histc(k[:, i], bins=10, min=0, max=1) for i in range(6)])
    assert bool(((counts - 20).abs() <= 6).all())
    with pytest.raises(ValueError, match=r"shift must have shape \(6,\)"):
        sampling.kronecker(3, 6, shift=torch.zeros(3))


# --- in-limit sampling -------------------------------------------------------------------------------------
def test_joint_samples_fill_tight_asymmetric_limits_uniformly():
    rest = axis_angle_to_quat(torch.tensor([[0, 0, 1.0], [1.0, 1, 0], [0, 1.0, 0], [1.0, 0, 0]], dtype=F64),
                              torch.tensor([0.4, -1.0, 2.0, 0.3], dtype=F64))  # fmt: skip
    lim = tight_limits()
    sk = tube(rest=rest, limits=lim)[0].skeleton
    n = 400
    for j in range(4):
        q = sampling.sample_joint_rotations(sk, j, n)
        assert q.shape == (n, 4)
        rel = quat_multiply(quat_conjugate(rest[j]), q)
        full = torch.tensor([0.0, 0, 0, 1], dtype=F64).repeat(n, 4, 1)
        full[:, j] = rel
        assert bool(sk.limits.contains(full)[:, j].all())
        swing, twist = swing_twist(rel, lim.twist_axis[j])
        c, lo, hi = float(lim.swing[j]), float(lim.twist_min[j]), float(lim.twist_max[j])
        # uniform w.r.t. the restricted Haar measure: swing CDF (1 - cos a)/(1 - cos c), twist uniform
        s = swing.sort().values
        ks_swing = ((1 - torch.cos(s)) / (1 - math.cos(c)) - torch.arange(1, n + 1, dtype=F64) / n).abs().max()
        tw = twist.sort().values
        ks_twist = ((tw - lo) / (hi - lo) - torch.arange(1, n + 1, dtype=F64) / n).abs().max()
        assert float(ks_swing) < 0.03 and float(ks_twist) < 0.03, (j, float(ks_swing), float(ks_twist))
        # prefix property and extremes
        torch.testing.assert_close(sampling.sample_joint_rotations(sk, j, 50), q[:50])
        e = sampling.sample_joint_rotations(sk, j, 16, include_extremes=True)
        assert _min_nn(e) > 1e-6  # distinct extremes, also for the full cone and the full twist of joint 2
        es, et = swing_twist(quat_multiply(quat_conjugate(rest[j]), e), lim.twist_axis[j])
        assert float(es.max()) == pytest.approx(c, abs=1e-9)
        if hi - lo < 2 * math.pi:
            assert float(et.min()) == pytest.approx(lo, abs=1e-9) and float(et.max()) == pytest.approx(hi, abs=1e-9)
        else:  # -pi and pi are the same twist
            assert float(et.abs().max()) == pytest.approx(math.pi, abs=1e-9)
    with pytest.raises(ValueError, match=r"joint must lie in \[0, 4\)"):
        sampling.sample_joint_rotations(sk, 4, 3)


def test_inverted_twist_limits_are_refused():
    lim = tight_limits()
    lim.twist_min[1], lim.twist_max[1] = 0.5, 0.1
    sk = tube(limits=lim)[0].skeleton
    with pytest.raises(ValueError, match="twist_min > twist_max for joints \\['j1'\\]"):
        sampling.sample_joint_rotations(sk, 0, 3)


def test_per_joint_samples_keep_others_at_rest_and_grow_linearly():
    rest = axis_angle_to_quat(torch.tensor([[0, 0, 1.0]] * 5, dtype=F64), torch.linspace(0.1, 0.5, 5, dtype=F64))
    sk = tube(J=5, rest=rest)[0].skeleton
    for J_sub, n in [(None, 6), ([1, 3], 4)]:
        poses, ids = sampling.per_joint_samples(sk, n, joints=J_sub)
        joints = list(range(5)) if J_sub is None else J_sub
        assert poses.shape == (len(joints) * n, 5, 4) and ids.tolist() == [j for j in joints for _ in range(n)]
        moved = (poses - sk.rest_rotations).abs().amax(-1) > 0  # (Q, J): which joints differ from rest
        assert torch.equal(moved, torch.nn.functional.one_hot(ids, 5).bool())
    assert (
        sampling.per_joint_samples(sk, 3)[0].shape[0] * 2
        == sampling.per_joint_samples(tube(J=10)[0].skeleton, 3)[0].shape[0]
    )


def test_random_poses_inside_limits_and_seeded():
    lim = tight_limits()
    sk = tube(limits=lim)[0].skeleton
    p = sampling.random_poses(sk, 300, seed=3)
    assert p.shape == (300, 4, 4)
    assert bool(sk.limits.contains(sk.relative_rotations(p)).all())
    assert torch.equal(p, sampling.random_poses(sk, 300, seed=3))
    assert not torch.allclose(p, sampling.random_poses(sk, 300, seed=4))
    # every joint varies over its whole range, not just near rest
    swing, _ = swing_twist(sk.relative_rotations(p), lim.twist_axis)
    assert bool((swing.max(0).values > 0.9 * lim.swing).all())


def test_stratified_poses_cover_each_joint_range_evenly():
    lim = tight_limits()
    sk = tube(limits=lim)[0].skeleton
    n = 125
    p = sampling.stratified_poses(sk, n, seed=7, joints=[0, 1, 3])
    assert p.shape == (n, 4, 4) and torch.equal(p, sampling.stratified_poses(sk, n, seed=7, joints=[0, 1, 3]))
    assert not torch.equal(p, sampling.stratified_poses(sk, n, seed=8, joints=[0, 1, 3]))
    torch.testing.assert_close(p[:, 2], sk.rest_rotations[2].expand(n, 4))  # not listed: at rest
    rel = sk.relative_rotations(p)
    assert bool(sk.limits.contains(rel)[:, [0, 1, 3]].all())
    _, twist = swing_twist(rel, lim.twist_axis)
    for j in (0, 1, 3):  # twist quantiles match the uniform ones far better than i.i.d. draws (KS ~ 0.08)
        lo, hi = float(lim.twist_min[j]), float(lim.twist_max[j])
        u = ((twist[:, j] - lo) / (hi - lo)).sort().values
        assert float((u - (torch.arange(n, dtype=F64) + 0.5) / n).abs().max()) < 0.02
    # joints are paired at random: no joint's twist order repeats another's
    assert not torch.equal(twist[:, 0].argsort(), twist[:, 1].argsort())


# --- measures ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_dependency_recovers_lbs_weights(dtype):
    rest = axis_angle_to_quat(torch.tensor([[0, 0, 1.0], [0, 1.0, 0], [1.0, 0, 0], [0, 0, 1.0]], dtype=dtype),
                              torch.tensor([0.3, -0.2, 0.4, 0.1], dtype=dtype))  # fmt: skip
    turn = axis_angle_to_quat(torch.tensor([1.0, 1, 0], dtype=dtype), torch.tensor(0.7, dtype=dtype))
    mesh = trs_to_matrix(torch.tensor([0.5, -1.0, 2.0], dtype=dtype), turn)
    d, w = tube(dtype=dtype, rest=rest, mesh_transform=mesh)
    poses, ids = sampling.per_joint_samples(d.skeleton, 12)
    disp, dep = sampling.displacement_dependency(d, poses, ids)
    assert disp.shape == dep.shape == (d.num_vertices, 4)
    assert float((dep - w).abs().max()) < (1e-9 if dtype == F64 else 1e-4)
    # the subtree dependency is the subtree-summed weight
    _, sub = sampling.displacement_dependency(d, poses, ids, per_joint=False)
    assert float((sub - w.flip(1).cumsum(1).flip(1)).abs().max()) < (1e-9 if dtype == F64 else 1e-4)
    # displacement: the root moves everything, the last joint only the vertices it carries
    assert bool((disp[:, 0] > 0.1).all())
    carried = w[:, 3] > 1e-6
    assert bool((disp[~carried, 3] < 1e-5).all()) and bool((disp[carried, 3] > 0).all())
    with pytest.raises(ValueError, match=r"joint_ids: expected shape \(48,\)"):
        sampling.displacement_dependency(d, poses, ids[:3])


def test_joint_interactions_counts_shared_vertices():
    dep = torch.tensor([[0.9, 0.1, 0.0], [0.5, 0.5, 0.0], [0.0, 0.6, 0.4], [0.0, 0.0, 1.0]])
    assert sampling.joint_interactions(dep, tau=0.2).tolist() == [[2, 1, 0], [1, 2, 1], [0, 1, 2]]
    nonrigid = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    assert sampling.joint_interactions(dep, tau=0.2, nonrigid=nonrigid)[1, 2] == 2


# --- selection -------------------------------------------------------------------------------------------------
def test_greedy_rules_on_a_line():
    x = torch.tensor([[0.0], [1.0], [2.0], [3.0], [10.0]])
    dist = torch.cdist(x, x)
    cur = dist[:, 0].clone()  # the point 0 is already chosen
    # farthest point: 10 first, then 3 (3 from 0, 7 from 10)
    assert _farthest_points(dist, cur, 2).tolist() == [4, 3]
    # max coverage: gain(c) = sum_p max(0, cur_p - d(p, c)) = 4, 6, 7, 10 for c = 1, 2, 3, 10
    assert _max_coverage(dist, cur, 1, exclude=torch.tensor([0])).tolist() == [4]
    cur2 = torch.minimum(cur, dist[:, 4])  # 10 chosen: gains are now 3, 4, 3 for c = 1, 2, 3
    assert _max_coverage(dist, cur2, 1, exclude=torch.tensor([0, 4])).tolist() == [2]
    assert sorted(_max_coverage(dist, cur, 4, exclude=torch.tensor([0])).tolist()) == [1, 2, 3, 4]


def test_greedy_ties_within_a_tolerance_go_to_the_lowest_index():
    assert sampling.measures.stable_argmax(torch.tensor([1.0, 3.0 - 1e-9, 3.0, 2.0], dtype=F64), 1e-6) == 1
    assert sampling.measures.stable_argmax(torch.tensor([1.0, 3.0 - 1e-9, 3.0, 2.0], dtype=F64)) == 2
    assert sampling.measures.stable_argmax(torch.tensor([1.0, 3.0, 3.0])) == 1
    # a symmetric line: -3 and 3 are equally far from 0 up to rounding; either order of the noise picks -3
    for eps in (1e-12, -1e-12):
        x = torch.tensor([[0.0], [-3.0], [3.0 + eps], [1.0]], dtype=F64)
        dist = torch.cdist(x, x)
        assert _farthest_points(dist, dist[:, 0].clone(), 1, tol=1e-9).tolist() == [1]
        # coverage of the demand {-3, 3}: candidates -3 and 3 gain 3 each, up to the noise
        assert _max_coverage(dist[1:3], dist[1:3, 0].clone(), 1, torch.tensor([0]), tol=1e-9).tolist() == [1]


@pytest.mark.parametrize("name", ["cylinder", "branched"])
def test_selection_is_independent_of_the_source_dtype_and_of_rounding(name):
    """Float64 measures and tolerance tie-breaks: the same poses from a float32 or float64 source, and from
    bind vertices perturbed by 1e-7 (relative); before, 54 of 240 cylinder poses differed (float32 vs 64)."""
    from torchrig import demos

    budget = 240 if name == "cylinder" else 120
    r64 = sampling.select_poses(demos.make_demo(name, torch.float64), budget, seed=0)
    r32 = sampling.select_poses(demos.make_demo(name, torch.float32), budget, seed=0)
    src = demos.make_demo(name, torch.float64)
    g = torch.Generator().manual_seed(1)
    src.bind_vertices.mul_(1 + 1e-7 * torch.randn(src.bind_vertices.shape, generator=g, dtype=F64))
    rp = sampling.select_poses(src, budget, seed=0)
    for other in (r32, rp):
        assert float((other.poses.double() - r64.poses).abs().max()) < 1e-6  # the same poses in the same order
        assert torch.equal(other.origin, r64.origin) and other.groups == r64.groups


def test_select_poses_budget_structure_and_seeds():
    d, w = tube()
    budget = 60
    r = sampling.select_poses(d, budget, seed=0, n_per_joint=8)
    assert r.kind == "two_step" and r.poses.shape == (budget, 4, 4) and r.vertices.shape == (budget, d.num_vertices, 3)
    torch.testing.assert_close(r.vertices, d.deform(r.poses))
    torch.testing.assert_close(r.poses[0], d.skeleton.rest_rotations)
    torch.testing.assert_close(r.dependency, w, atol=1e-9, rtol=0)
    # adjacent joints share blend zones; nothing else interacts; the last group is the all-joint bulk
    assert r.groups == [(0,), (1,), (2,), (3,), (0, 1), (1, 2), (2, 3), (0, 1, 2, 3)]
    # every pose lies inside the limits and varies exactly the joints of its group
    assert bool(d.skeleton.limits.contains(d.skeleton.relative_rotations(r.poses), tol=1e-6).all())
    moved = (r.poses - d.skeleton.rest_rotations).abs().amax(-1) > 1e-12
    for q in range(1, budget):
        assert set(torch.nonzero(moved[q])[:, 0].tolist()) <= set(r.groups[int(r.origin[q])])
    assert int(r.origin[0]) == -1
    # the base: the first n_base per-joint grid samples of every joint, right after the rest pose
    n_base = min(8, int(0.25 * (budget - 1)) // 4)
    pj, _ = sampling.per_joint_samples(d.skeleton, 8)
    base = torch.cat([pj[j * 8 : j * 8 + n_base] for j in range(4)])
    torch.testing.assert_close(r.poses[1 : 1 + 4 * n_base], base)
    # pair poses (farthest-point) and all-joint poses (max-coverage) are selected, and no pose twice
    assert int(((r.origin >= 4) & (r.origin < 7)).sum()) > 0 and int((r.origin == 7).sum()) > budget // 3
    flat = r.poses.reshape(budget, -1)
    assert _min_nn_rows(flat) > 1e-9
    # deterministic for a seed, different for another
    r2 = sampling.select_poses(d, budget, seed=0, n_per_joint=8)
    assert torch.equal(r.poses, r2.poses) and torch.equal(r.vertices, r2.vertices)
    assert not torch.equal(r.poses, sampling.select_poses(d, budget, seed=1, n_per_joint=8).poses)


def test_select_poses_reaches_the_extremes_of_bending_joints():
    d, _ = tube(limits=tight_limits())
    r = sampling.select_poses(d, 50, seed=0, n_per_joint=6)
    # every rotated joint is inside its limits (these limits exclude the rest pose of joints 1 and 3)
    inside = d.skeleton.limits.contains(d.skeleton.relative_rotations(r.poses), tol=1e-6)
    moved = (r.poses - d.skeleton.rest_rotations).abs().amax(-1) > 1e-12
    assert bool((inside | ~moved).all())
    swing, twist = swing_twist(d.skeleton.relative_rotations(r.poses), d.skeleton.limits.twist_axis)
    # joints 2 and 3 have the widest ranges and bend the tube the most: farthest-point selection takes
    # poses on their cone rims (random poses never land exactly there)
    for j in (2, 3):
        assert float(swing[:, j].max()) == pytest.approx(float(d.skeleton.limits.swing[j]), abs=1e-6)


@pytest.mark.parametrize("budget", [1, 3, 150])
def test_select_poses_exact_budget_at_the_edges(budget):
    d, _ = tube(J=3, rings=4, seg=5)
    r = sampling.select_poses(d, budget, seed=2, n_per_joint=4)
    assert r.poses.shape[0] == r.vertices.shape[0] == r.origin.shape[0] == budget
    torch.testing.assert_close(r.vertices, d.deform(r.poses))
    if budget > 1:  # no pose twice
        assert _min_nn_rows(r.poses.reshape(budget, -1)) > 1e-9


def test_select_poses_without_cache_redeforms_the_chosen_poses():
    d, _ = tube(J=3, rings=4, seg=5)
    a = sampling.select_poses(d, 30, seed=0, n_per_joint=4)
    b = sampling.select_poses(d, 30, seed=0, n_per_joint=4, cache_bytes=0, feature_vertices=20)
    assert b.poses.shape == (30, 3, 4)
    torch.testing.assert_close(b.vertices, d.deform(b.poses))
    torch.testing.assert_close(a.poses[:7], b.poses[:7])  # rest + 3 x 2 base poses: feature-independent


def test_random_sampling_and_baked_sources():
    d, _ = tube(J=3, rings=4, seg=5)
    r = sampling.random_sampling(d, 20, seed=5)
    assert r.kind == "random" and r.poses.shape == (20, 3, 4) and r.dependency is None and r.groups == []
    torch.testing.assert_close(r.vertices, d.deform(r.poses))
    assert torch.equal(r.poses, sampling.random_sampling(d, 20, seed=5).poses)
    stored = SkinnedMesh(skeleton=d.skeleton, bind_vertices=d.rest_vertices(), faces=d.faces)
    baked = BakedDeformer(stored, poses=r.poses, vertices=r.vertices, name="stored")
    for fn in (sampling.select_poses, sampling.random_sampling):
        with pytest.raises(NotEvaluableError, match="baked.*20 stored poses.*deformer.poses"):
            fn(baked, 10, seed=0)
    with pytest.raises(ValueError, match="budget must be an integer >= 1"):
        sampling.select_poses(d, 0)
    with pytest.raises(ValueError, match="0 <= base_share <= 1"):
        sampling.select_poses(d, 5, base_share=2.0)
