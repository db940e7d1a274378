"""The built-in biped and quadruped characters (torchrig.demo_characters) and their demo registrations."""

import math
import time

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from torchrig.deformers import DeltaMushDeformer, DQSDeformer
from torchrig.demo_characters import biped_body, character, quadruped_body
from torchrig.demos import DEMOS, make_demo
from torchrig.rotations import axis_angle_to_quat
from torchrig.sampling import random_poses
from torchrig.skinning import lbs

BUILDERS = {"biped": biped_body, "quadruped": quadruped_body}


@pytest.fixture(scope="module", params=list(BUILDERS))
def body(request):
    t0 = time.perf_counter()
    b = BUILDERS[request.param]()
    b.build_seconds = time.perf_counter() - t0
    b.kind = request.param
    return b


def test_skeleton_has_a_character_layout(body):
    names = body.names
    assert len(names) >= 20
    for part in ("pelvis", "spine_01", "spine_02", "head", "tail_01", "tail_02"):
        assert part in names, part
    assert any(n.startswith("neck") for n in names)
    limbs = ["lowerarm", "hand", "calf", "foot"] if body.kind == "biped" else ["forearm", "wrist", "shin", "hock"]
    for side in ("l", "r"):
        for limb in limbs:
            assert f"{limb}_{side}" in names
    sk = body.skeleton()
    assert sk.num_joints == len(names) and int(sk.parents[0]) == -1


def test_mesh_is_one_closed_welded_surface(body):
    v, f = body.vertices, body.faces
    assert 2000 <= len(v) <= 10000
    d = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    counts = np.unique(np.sort(d, 1), axis=0, return_counts=True)[1]
    assert (counts == 2).all()  # watertight, edge-manifold
    assert len(np.unique(d, axis=0)) == len(d)  # consistently oriented
    assert len(v) - len(counts) + len(f) == 2  # one genus-0 component
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    assert cKDTree(v).query(v, k=2)[0][:, 1].min() > 1e-4 * diag  # no duplicated positions
    assert (v[f[:, 0]] * np.cross(v[f[:, 1]], v[f[:, 2]])).sum() > 0  # outward faces
    assert body.build_seconds < 10.0


def test_weights_are_smooth_sparse_and_normalised(body):
    idx, val = body.weight_indices, body.weight_values
    assert idx.shape == val.shape and idx.shape[1] <= 4
    assert (val >= 0).all()
    np.testing.assert_allclose(val.sum(1), 1.0, atol=1e-12)
    n = (val > 0).sum(1)
    assert (n >= 3).sum() > 0.05 * len(n)  # 3-4 influences across the joints
    assert (n == 1).sum() > 0.1 * len(n)  # a single bone far from them
    assert set(np.unique(idx[val > 0])) == set(range(len(body.names)))  # every bone skins something


def test_deterministic(body):
    again = BUILDERS[body.kind]()
    np.testing.assert_array_equal(again.vertices, body.vertices)
    np.testing.assert_array_equal(again.faces, body.faces)
    np.testing.assert_array_equal(again.weight_values, body.weight_values)
    for k, clip in body.clips.items():
        torch.testing.assert_close(again.clips[k], clip, rtol=0, atol=0)


def test_limits_hold_for_sampling_and_clips(body):
    sk = body.skeleton()
    deg = {n: tuple(math.degrees(float(x[j])) for x in (sk.limits.swing, sk.limits.twist_min, sk.limits.twist_max))
           for j, n in enumerate(sk.names)}  # fmt: skip
    knee = "calf_l" if body.kind == "biped" else "shin_l"
    spine = deg["spine_02"]
    assert deg[knee][0] >= 110 and deg[knee][2] <= 15  # knees bend far and barely twist
    assert spine[0] <= 20  # the spine moves a little per bone
    hip = deg["thigh_l"]
    assert hip[0] >= 70 and hip[2] >= 29.9  # hips swing and twist a lot
    poses = random_poses(sk, 300, seed=3)
    assert sk.limits.contains(sk.relative_rotations(poses)).all()
    assert len(body.clips) == 2
    for name, clip in body.clips.items():
        assert clip.shape[1:] == (sk.num_joints, 4) and clip.shape[0] >= 20, name
        assert sk.limits.contains(sk.relative_rotations(clip)).all(), name
        assert float((clip[..., 3].abs() < 0.999).float().mean()) > 0.1, name  # the clip moves several joints


def _bend(body, joint: str, degrees: float) -> torch.Tensor:
    sk = body.skeleton()
    pose = sk.rest_pose(1).clone()
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    swing = torch.linalg.cross(sk.limits.twist_axis[sk.index(joint)], up)
    if float(swing.norm()) < 0.1:
        swing = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    pose[0, sk.index(joint)] = axis_angle_to_quat(swing / swing.norm(), torch.tensor(math.radians(degrees)).double())
    return pose


@pytest.mark.parametrize("deformer", ["dqs", "delta_mush"])
def test_sources_differ_from_lbs_near_the_joints(body, deformer):
    src = character(body, deformer, f"{body.kind}_{deformer}", dtype=torch.float64)
    assert isinstance(src, DQSDeformer if deformer == "dqs" else DeltaMushDeformer)
    assert set(src.animations) == set(body.clips)
    rest = src.rest_vertices()
    torch.testing.assert_close(rest, src.bind_vertices, atol=1e-9, rtol=0)  # bind pose = rest pose
    joint = "lowerarm_l" if body.kind == "biped" else "forearm_l"
    pose = _bend(body, joint, 100.0)
    out = src.deform(pose)[0]
    ref = lbs(src.bind_vertices, src.skin_transforms(pose), src.weight_indices, src.weight_values)[0]
    diff = (out - ref).norm(dim=-1)
    diag = src.bbox_diagonal()
    assert float(diff.max()) > 2e-3 * diag  # the source is not LBS
    centre = torch.as_tensor(body.positions[body.names.index(joint)])
    near = (src.bind_vertices - centre).norm(dim=-1) < 0.1
    far = (src.bind_vertices - centre).norm(dim=-1) > 0.4
    assert float(diff[near].max()) > 10 * float(diff[far].max()) + 1e-12  # ... and differs at the bent joint


def test_registered_as_demos():
    for name, cls in [("biped_dqs", DQSDeformer), ("biped_deltamush", DeltaMushDeformer),
                      ("quadruped_dqs", DQSDeformer), ("quadruped_deltamush", DeltaMushDeformer)]:  # fmt: skip
        assert name in DEMOS and DEMOS[name].__name__ == name
        assert type(make_demo(name, dtype=torch.float64)) is cls
    d = make_demo("quadruped_deltamush")
    assert isinstance(d, DeltaMushDeformer) and d.bind_vertices.dtype == torch.float32
    assert d.name == "quadruped_deltamush" and d.source_info == {"kind": "demo", "name": "quadruped_deltamush"}
    assert set(d.animations) == {"walk", "look"}
