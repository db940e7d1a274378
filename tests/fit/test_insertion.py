"""Helper insertion: whole-body candidate regions scored by a one-step helper fit (fit/insertion.py)."""

import pytest
import torch

from torchrig.fit.insertion import (
    InsertionScene,
    Ownership,
    RegionRule,
    blend_gain,
    choose_insertion,
    dilate,
    grow_region,
    mirror_map,
    mirror_pair,
)
from torchrig.fit.ssds import SSDSConfig, SSDSFitter
from torchrig.weights import mesh_edges

pytestmark = pytest.mark.numeric  # rerun under MKL_CBWR=COMPATIBLE by .ci/run


def test_blend_gain_is_the_best_blend_weight_in_closed_form():
    g = torch.Generator().manual_seed(0)
    p, h, y = (torch.randn(7, 5, 3, generator=g, dtype=torch.float64) for _ in range(3))
    y[:, 0] = h[:, 0]  # vertex 0: the new bone is exact (gain = all of its error, a = 1)
    gain = blend_gain(p, h, y)
    alphas = torch.linspace(0, 1, 2001, dtype=torch.float64)
    sse0 = ((y - p) ** 2).sum((0, 2))
    brute = torch.stack([sse0 - ((y - (1 - a) * p - a * h) ** 2).sum((0, 2)) for a in alphas]).amax(0)
    assert torch.all(gain >= brute - 1e-9) and torch.allclose(gain, brute, atol=1e-4 * float(sse0.max()))
    assert torch.isclose(gain[0], sse0[0])
    assert torch.all(gain >= 0)


def _strip(n):
    """A strip of ``2n`` vertices (two rows), triangulated: ``(2n, 3)`` vertices and faces."""
    x = torch.arange(n, dtype=torch.float64)
    v = torch.cat(
        [torch.stack([x, torch.zeros(n), torch.zeros(n)], 1), torch.stack([x, torch.ones(n), torch.zeros(n)], 1)]
    )
    f = [[i, i + 1, n + i] for i in range(n - 1)] + [[i + 1, n + i + 1, n + i] for i in range(n - 1)]
    return v, torch.tensor(f)


def test_choose_insertion_prefers_the_region_a_helper_can_fix_over_the_worst_vertex():
    n, Q = 40, 30
    v, faces = _strip(n)
    edges = mesh_edges(faces, 2 * n)
    left = v[:, 0] < n / 2  # depends on joint 0; the right half on joint 1
    dependency = torch.stack([left, ~left], 1).double()
    g = torch.Generator().manual_seed(1)
    targets = v.expand(Q, -1, -1).clone()
    a = left & (v[:, 0] < 5)  # joint 0's region: per-vertex noise, which no bone can follow
    targets[:, a] += 1.0 * torch.randn(Q, int(a.sum()), 3, generator=g, dtype=torch.float64)
    b = (~left) & (v[:, 0] > n - 8)  # joint 1's region: a per-pose rigid shift (one bone fixes it), smaller error
    targets[:, b] += 0.6 * torch.randn(Q, 1, 3, generator=g, dtype=torch.float64)
    current = v.expand(Q, -1, -1).clone()
    sse = ((targets - current) ** 2).sum((0, 2))
    assert int(sse.argmax()) in torch.nonzero(a)[:, 0].tolist()
    scene = InsertionScene(sse, edges, v, targets, current)
    args = (scene, Ownership(2, dependency), RegionRule(min_size=6, error_ratio=0.2, max_size=20))
    worst = choose_insertion(*args, num_candidates=1)
    assert worst["parent"] == 0 and bool(a[worst["seed"]])
    best = choose_insertion(*args, num_candidates=4)
    assert best["parent"] == 1 and bool(b[best["region"]].float().mean() > 0.5)
    parents = [c[1] for c in best["candidates"]]
    assert len(parents) == len(set(parents)) == 2  # one candidate per joint region
    fixed = best["region"][b[best["region"]]]  # the shifted vertices in the region: most of their error removed
    assert best["gain"] > 0.9 * float(sse[fixed].sum())
    # a region given from outside (a residual cluster) competes with the worst vertex's and wins here
    extra = choose_insertion(*args, num_candidates=1, extra=[torch.nonzero(b)[:, 0]])
    assert (
        extra["parent"] == 1 and torch.equal(extra["region"], torch.nonzero(b)[:, 0]) and len(extra["candidates"]) == 2
    )
    assert bool(b[extra["seed"]]) and extra["gain"] > 0.9 * float(sse[b].sum())


def test_ssds_with_candidate_regions_inserts_its_helpers(tmp_path):
    """Two branches of the Y get a per-pose rigid shift no joint follows: one helper goes to each, the error falls.

    (The plain LBS source alone leaves only rounding noise, where which vertex "wins" depends on the CPU.)
    """
    from torchrig.demos import make_demo
    from torchrig.sampling import random_poses

    src = make_demo("branched", dtype=torch.float64)
    poses = random_poses(src.skeleton, 60, seed=2)
    with torch.no_grad():
        y = src.deform(poses)
    dominant = src.weight_indices.gather(1, src.weight_values.argmax(1, keepdim=True))[:, 0]
    g = torch.Generator().manual_seed(0)
    shifted = (3, 5)  # right_mid, left_mid: the far half of each branch
    for j in shifted:
        y[:, dominant == j] += 0.05 * torch.randn(60, 1, 3, generator=g, dtype=torch.float64)
    cfg = SSDSConfig(
        max_helpers=2,
        max_rounds=8,
        max_rounds_per_helper=2,
        insertion_candidates=4,
        dtype="float64",
        helper_optimizer="lbfgs",
        helper_prior=0.0,
        helper_reach=2.0,
        helper_growth=0,
    )  # the helper step and fixed reach the candidate scoring was measured with
    fitter = SSDSFitter(cfg).fit(src, poses, y)
    assert sorted(fitter.rig_.helper_parents.tolist()) == list(shifted)  # one helper per shifted region
    first, last = fitter.history_[0]["rmse"], fitter.history_[-1]["rmse"]
    assert last < 0.2 * first  # measured: 0.050 -> 0.004 (the rest is the helpers' blend at each region's edge)


def test_helper_weights_are_credited_to_their_parent_joint():
    from torchrig.fit.insertion import _dominant_joint, region_parent

    # J = 3 joints, one helper (bone 3) under joint 2: vertex 0 is 0.4 joint 0 + 0.6 helper -> joint 2
    idx = torch.tensor([[0, 3], [1, 0], [3, 2]])
    w = torch.tensor([[0.4, 0.6], [0.6, 0.4], [0.5, 0.5]], dtype=torch.float64)
    hp = torch.tensor([2])
    owner = Ownership(3, None, idx, w, hp)
    assert _dominant_joint(owner, 3).tolist() == [2, 1, 2]
    # region {0, 1}: joint 0 gets 0.4 + 0.4, joint 1 0.6, joint 2 (via the helper) 0.6
    assert region_parent(torch.tensor([0, 1]), owner) == 0
    assert region_parent(torch.tensor([0, 2]), owner) == 2  # 0.4 vs 0 vs 0.6 + 0.5 + 0.5


def test_dilate_grows_each_column_by_whole_rings():
    n = 12
    v, faces = _strip(n)
    V = 2 * n
    edges = mesh_edges(faces, V)
    mask = torch.zeros(V, 3, dtype=torch.bool)
    mask[0, 0] = True  # a corner
    mask[n + 5, 1] = True  # the middle of the other row; column 2 stays empty
    assert torch.equal(dilate(mask, edges, 0), mask)
    adj = torch.zeros(V, V, dtype=torch.bool)
    adj[edges[:, 0], edges[:, 1]] = adj[edges[:, 1], edges[:, 0]] = True
    adj |= torch.eye(V, dtype=torch.bool)
    for rings in (1, 2, 5):
        want = mask.clone()
        for _ in range(rings):
            want = (adj.double() @ want.double()) > 0
        got = dilate(mask, edges, rings)
        assert torch.equal(got, want)
        assert not got[:, 2].any()
        # one seed's rings are grow_region's rings (no size or error rule at min_size = V)
        assert torch.equal(
            torch.nonzero(got[:, 0])[:, 0], grow_region(0, edges, V, RegionRule(V, max_size=int(got[:, 0].sum())))
        )


def test_mirror_map_pairs_the_two_sides_of_a_symmetric_mesh_and_refuses_an_asymmetric_one():
    g = torch.Generator().manual_seed(0)
    half = torch.rand(50, 3, generator=g, dtype=torch.float64) + torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64)
    v = torch.cat([half, half * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)])  # mirrored across x = 0
    m = mirror_map(v)
    assert m is not None and torch.equal(m[:50], torch.arange(50, 100)) and torch.equal(m[m], torch.arange(100))
    assert mirror_map(torch.rand(100, 3, generator=g, dtype=torch.float64) ** 3) is None


def test_choose_insertion_tries_each_candidates_mirror_image():
    n, Q = 40, 10
    v, faces = _strip(n)
    edges = mesh_edges(faces, 2 * n)
    left = v[:, 0] < n / 2
    dependency = torch.stack([left, ~left], 1).double()
    targets = v.expand(Q, -1, -1).clone()
    g = torch.Generator().manual_seed(0)
    targets[:, v[:, 0] < 4] += torch.randn(Q, 1, 3, generator=g, dtype=torch.float64)  # one end moves
    current = v.expand(Q, -1, -1).clone()
    sse = ((targets - current) ** 2).sum((0, 2))
    mirror = torch.cat([torch.arange(n - 1, -1, -1), torch.arange(2 * n - 1, n - 1, -1)])  # x -> n - 1 - x
    scene = InsertionScene(sse, edges, v, targets, current)
    args = (scene, Ownership(2, dependency), RegionRule(min_size=6, error_ratio=0.2, max_size=20))
    seeds = [c[0] for c in choose_insertion(*args, num_candidates=2, mirror=mirror)["candidates"]]
    assert int(mirror[seeds[0]]) in seeds  # the error-free other end is tried as the first one's counterpart
    assert [c[0] for c in choose_insertion(*args, num_candidates=2)["candidates"]] == seeds[:1] + seeds[2:3]


def test_mirror_pair_is_the_mirror_image_region_under_the_counterpart_joint_once():
    n = 40
    v, _ = _strip(n)
    x = v[:, 0]
    side = torch.where(x < 18, 1, torch.where(x > 21, 2, 0))  # left joint 1, right joint 2, the middle on joint 0
    owner = Ownership(3, torch.nn.functional.one_hot(side, 3).double())
    mirror = torch.cat([torch.arange(n - 1, -1, -1), torch.arange(2 * n - 1, n - 1, -1)])  # x -> n - 1 - x
    lock = torch.zeros(2 * n, dtype=torch.bool)
    sse = torch.rand(2 * n, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    left = torch.nonzero(x < 5)[:, 0]
    seed, region, parent = mirror_pair(left, mirror, lock, sse, owner, torch.tensor([1]))
    assert parent == 2 and torch.equal(region, torch.sort(mirror[left]).values)
    assert seed in region.tolist() and sse[seed] == sse[region].max()
    assert mirror_pair(left, mirror, lock, sse, owner, torch.tensor([2, 1])) is None  # joint 2 has its helper
    assert mirror_pair(left, mirror, lock, sse, owner, torch.tensor([1]), exclude=[2]) is None  # rejected there
    middle = torch.nonzero((x >= 18) & (x <= 21))[:, 0]
    assert mirror_pair(middle, mirror, lock, sse, owner, torch.tensor([0])) is None  # on the plane of symmetry
    lock[mirror[left][:3]] = True  # locked vertices keep their weights: no helper weight there
    _, region, parent = mirror_pair(left, mirror, lock, sse, owner, torch.tensor([1]))
    assert parent == 2 and region.numel() == left.numel() - 3 and not bool(lock[region].any())


def test_heldback_score_sees_that_a_controller_cannot_follow_per_pose_noise():
    from dataclasses import replace

    from torchrig.demos import make_demo
    from torchrig.fit.heldback import candidate_heldback_gain, heldback_predictions, heldback_split
    from torchrig.fit.insertion import region_parent
    from torchrig.fit.umeyama import similarity_transform
    from torchrig.sampling import random_poses
    from torchrig.skinning import lbs

    src = make_demo("psd_arm", dtype=torch.float64)
    poses = random_poses(src.skeleton, 80, seed=3)
    with torch.no_grad():
        y = src.deform(poses)
    fitter = SSDSFitter(SSDSConfig(max_helpers=0, dtype="float64", max_rounds=3)).fit(src, poses, y)
    d, hb = fitter._d, fitter._helpers
    idx, w = fitter._current_weights()
    held = heldback_split(d.Q)
    current = heldback_predictions(d, hb, idx, w, held)
    err = fitter._vertex_sse
    region = grow_region(int(err.argmax()), d.edges, d.V, RegionRule(20, 0.2, d.V // 4), err)
    parent = region_parent(region, Ownership(d.J, None, idx, w, hb.parents))
    real = candidate_heldback_gain(d, region, parent, held, current)
    assert real > 0  # the correctives follow the pose
    # the same region shaken by a random per-pose shift: a per-pose fit follows it, a controller cannot
    g = torch.Generator().manual_seed(0)
    Y = d.Y.reshape(d.V, d.Q, 3).clone()
    Y[region] += 0.05 * d.diag * torch.randn(1, d.Q, 3, generator=g, dtype=torch.float64)
    noisy = replace(d, Y=Y.reshape(d.V, 3 * d.Q))
    noise = float(((Y[region] - d.Y.reshape(d.V, d.Q, 3)[region]) ** 2).sum())
    shaken = candidate_heldback_gain(noisy, region, parent, held, current)
    assert shaken < real + 0.1 * noise * float(held.float().mean())
    dst = Y[region].transpose(0, 1)  # (Q, N, 3)
    scale, R, t = similarity_transform(d.v[region][None], dst)
    h = ((scale[:, None, None] * R) @ d.v[region].T + t[..., None]).transpose(1, 2)
    one_step = float(blend_gain(lbs(d.v, d.M, idx, w)[:, region], h, dst).sum())
    assert one_step > 0.5 * noise  # the training-pose score counts the noise as a gain
