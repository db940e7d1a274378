"""Tests of the built-in demo rigs (torchrig.demos)."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from torchrig import rotations as R
from torchrig.deformers import (
    Deformer,
    DeltaMushDeformer,
    DQSDeformer,
    LBSDeformer,
    MuscleDeformer,
    PSDDeformer,
    RigidHelperDeformer,
)
from torchrig.demos import DEMOS, make_demo
from torchrig.skeleton import Skeleton
from torchrig.skinning import check_sparse_weights

#: name -> (vertices, joints, deformer class) of the paper's five cases and the characters (counts "about")
SPEC = {
    "branched": (600, 6, LBSDeformer),
    "cylinder": (2000, 3, RigidHelperDeformer),
    "psd_arm": (600, 3, PSDDeformer),
    "muscle_leg": (500, 20, MuscleDeformer),
    "big_arm": (16000, 4, MuscleDeformer),
    "biped_dqs": (7400, 24, DQSDeformer),
    "biped_deltamush": (7400, 24, DeltaMushDeformer),
    "quadruped_dqs": (6400, 26, DQSDeformer),
    "quadruped_deltamush": (6400, 26, DeltaMushDeformer),
    "quadruped_small_dqs": (1700, 26, DQSDeformer),
    "quadruped_small_deltamush": (1700, 26, DeltaMushDeformer),
}

#: a flexed, in-limit pose per demo: (joint, axis in the joint's frame, degrees)
FLEX = {
    "cylinder": [("elbow", [0, 0, 1], 100)],
    "psd_arm": [("elbow", [0, 0, 1], 115), ("wrist", [1, 0, 0], 80)],
    "muscle_leg": [("hip", [1, 0, 0], -60), ("knee", [1, 0, 0], 100), ("ankle", [1, 0, 0], 20)],
    "big_arm": [("elbow", [0, 0, 1], 120)],
}


def random_limited_poses(skeleton: Skeleton, n: int, seed: int = 0) -> torch.Tensor:
    """``n`` random poses ``(n, J, 4)`` inside ``skeleton.limits``: swing uniform in angle and direction
    within the cone (about an axis perpendicular to the twist axis), twist uniform in its range."""
    g = torch.Generator().manual_seed(seed)
    lim, J, dt = skeleton.limits, skeleton.num_joints, skeleton.dtype
    axis = lim.twist_axis.expand(n, J, 3)
    d = torch.randn(n, J, 3, generator=g, dtype=torch.float64).to(dt)
    d = d - (d * axis).sum(-1, keepdim=True) * axis
    swing = R.axis_angle_to_quat(d, torch.rand(n, J, generator=g, dtype=torch.float64).to(dt) * lim.swing)
    u = torch.rand(n, J, generator=g, dtype=torch.float64).to(dt)
    twist = R.axis_angle_to_quat(axis, lim.twist_min + u * (lim.twist_max - lim.twist_min))
    return skeleton.from_relative(R.quat_multiply(swing, twist))


def _flexed(d: Deformer, name: str) -> torch.Tensor:
    pose = d.skeleton.rest_pose(1)
    for joint, axis, deg in FLEX[name]:
        j = d.skeleton.index(joint)
        q = R.axis_angle_to_quat(
            torch.tensor(axis, dtype=pose.dtype), torch.tensor(math.radians(deg), dtype=pose.dtype)
        )
        pose[0, j] = R.quat_multiply(pose[0, j], q)
    return pose


def _plain_lbs(d: Deformer) -> LBSDeformer:
    return LBSDeformer(d.mesh)  # the same skinned mesh, plain LBS


@pytest.fixture(scope="module")
def demos() -> dict[str, Deformer]:
    return {name: make_demo(name) for name in DEMOS}


def test_registry_and_unknown_names():
    assert sorted(DEMOS) == sorted(SPEC)
    with pytest.raises(ValueError, match=r"unknown demo 'arm'.*'big_arm'.*'branched'.*'cylinder'"):
        make_demo("arm")


@pytest.mark.parametrize("name", sorted(SPEC))
def test_counts_names_and_kind(demos, name):
    d = demos[name]
    verts, joints, cls = SPEC[name]
    assert type(d) is cls
    assert abs(d.num_vertices - verts) <= 0.15 * verts
    assert d.num_joints == joints
    assert d.name == name and d.source_info == {"kind": "demo", "name": name}
    assert d.bind_vertices.dtype == torch.float32 and d.evaluable
    if name == "psd_arm":
        assert len(d.correctives) == 5
    if name == "muscle_leg":
        assert len(d.muscles) == 11
        assert {"knee", "ankle", "toe1_1", "toe5_3"} <= set(d.skeleton.names)
    if name == "big_arm":
        assert len(d.muscles) == 1
    if name == "cylinder":
        assert d.helper_names == ["elbow_helper"] and d.extended_skeleton.num_joints == 4


@pytest.mark.parametrize("name", sorted(SPEC))
def test_mesh_is_closed_and_weights_are_valid(demos, name):
    d = demos[name]
    mesh = trimesh.Trimesh(d.bind_vertices.numpy(), d.faces.numpy(), process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    sets = [(d.weight_indices, d.weight_values, d.num_joints)]
    if isinstance(d, RigidHelperDeformer):
        sets.append((d.skin_indices, d.skin_values, d.num_joints + len(d.helpers)))
    for idx, val, bones in sets:
        check_sparse_weights(d.bind_vertices, idx, val, bones)
        assert idx.shape[1] <= 4
        assert bool((val >= 0).all())
        torch.testing.assert_close(val.sum(1), torch.ones(d.num_vertices), atol=1e-6, rtol=0)
    # smooth weights: every joint influences some vertex, and several vertices blend two or more joints
    used = torch.zeros(d.num_joints).index_add(0, d.weight_indices.flatten(), d.weight_values.flatten())
    assert bool((used > 0).all())
    assert int(((d.weight_values > 0.05).sum(1) >= 2).sum()) > 0.05 * d.num_vertices
    # limits: twist axes are unit, ranges non-empty, the rest pose inside
    lim = d.skeleton.limits
    torch.testing.assert_close(lim.twist_axis.norm(dim=-1), torch.ones(d.num_joints))
    assert bool((lim.swing > 0).all() and (lim.twist_max > lim.twist_min).all())


@pytest.mark.parametrize("name", sorted(SPEC))
def test_rest_pose_reproduces_the_rest_mesh(demos, name):
    d = demos[name]
    torch.testing.assert_close(d.rest_vertices(), d.bind_vertices, atol=1e-5, rtol=0)
    torch.testing.assert_close(_plain_lbs(d).rest_vertices(), d.bind_vertices, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", sorted(SPEC))
def test_random_in_limit_poses_deform_to_finite_meshes(demos, name):
    d = demos[name]
    poses = random_limited_poses(d.skeleton, 8, seed=1)
    assert bool(d.skeleton.limits.contains(d.skeleton.relative_rotations(poses)).all())
    out = d.deform(poses)
    assert out.shape == (8, d.num_vertices, 3) and bool(torch.isfinite(out).all())
    # the poses do move the mesh, but not absurdly far
    move = (out - d.bind_vertices).norm(dim=-1).amax(1)
    assert bool((move > 1e-3).all()) and bool((move < 2 * d.bbox_diagonal()).all())


@pytest.mark.parametrize("name", sorted(FLEX))
def test_non_lbs_demos_differ_from_plain_lbs_when_flexed_not_at_rest(demos, name):
    d = demos[name]
    lbs = _plain_lbs(d)
    pose = _flexed(d, name)
    assert bool(d.skeleton.limits.contains(d.skeleton.relative_rotations(pose)).all())
    diff = float((d.deform(pose) - lbs.deform(pose)).norm(dim=-1).max())
    assert diff > 0.01 * d.bbox_diagonal(), diff
    rest = d.skeleton.rest_pose(2)
    assert float((d.deform(rest) - lbs.deform(rest)).abs().max()) < 1e-5


def test_branched_is_plain_lbs_on_a_branching_skeleton(demos):
    d = demos["branched"]
    assert d.skeleton.children(1) == [2, 4]  # the trunk forks
    poses = random_limited_poses(d.skeleton, 4, seed=2)
    assert torch.equal(d.deform(poses), _plain_lbs(d).deform(poses))


def test_deterministic_and_float64():
    a, b = make_demo("psd_arm"), make_demo("psd_arm")
    assert torch.equal(a.bind_vertices, b.bind_vertices) and torch.equal(a.weight_values, b.weight_values)
    d64 = make_demo("cylinder", dtype=torch.float64)
    assert d64.bind_vertices.dtype == torch.float64 and d64.skeleton.dtype == torch.float64
    d32 = make_demo("cylinder")
    pose = random_limited_poses(d64.skeleton, 3, seed=3)
    torch.testing.assert_close(d32.deform(pose.float()).double(), d64.deform(pose), atol=1e-5, rtol=0)
    torch.testing.assert_close(d64.rest_vertices(), d64.bind_vertices, atol=1e-12, rtol=0)
