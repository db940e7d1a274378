"""Dem Bones baseline: locked skeleton, helper insertion, sparse weights, conversion to a ConvertedRig."""

from __future__ import annotations

import math
import sys

import pytest
import torch

from torchrig.baselines.dembones import fit_dembones, import_dem_bones, to_converted_rig
from torchrig.deformers import LBSDeformer
from torchrig.rotations import axis_angle_to_quat, quat_multiply, random_quat, trs_to_matrix, umeyama
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import lbs

DT = torch.float64


def _rigid(axis, angle, t) -> torch.Tensor:
    q = axis_angle_to_quat(torch.tensor(axis, dtype=DT), torch.tensor(angle, dtype=DT))
    return trs_to_matrix(torch.tensor(t, dtype=DT), q)


def _tube(rings: int = 20, segments: int = 10, length: float = 2.0, radius: float = 0.25):
    """A tube along +x: ``(rings * segments, 3)`` vertices and its triangles."""
    x = torch.linspace(0, length, rings, dtype=DT)
    a = torch.arange(segments, dtype=DT) * (2 * math.pi / segments)
    xx, aa = torch.meshgrid(x, a, indexing="ij")
    v = torch.stack([xx, radius * torch.cos(aa), radius * torch.sin(aa)], -1).reshape(-1, 3)
    faces = []
    for r in range(rings - 1):
        for s in range(segments):
            i, j = r * segments + s, r * segments + (s + 1) % segments
            faces += [[i, j, i + segments], [j, j + segments, i + segments]]
    return v, torch.tensor(faces)


@pytest.fixture(scope="module")
def scene():
    """A 3-joint tube (200 vertices) with LBS and a pose-driven one-sided bulge at the middle joint, 30 poses.

    The bind pose differs from the rest pose (``inverse_bind`` carries an extra rigid transform) and the
    mesh node has a non-identity transform, so the converter's frame bookkeeping is exercised.
    """
    world, faces = _tube()
    sk = Skeleton(
        names=["root", "elbow", "wrist"],
        parents=[-1, 0, 1],
        rest_translations=torch.tensor([[0.0, 0, 0], [0.7, 0, 0], [0.7, 0, 0]], dtype=DT),
        rest_rotations=torch.tensor([[0.0, 0, 0, 1]] * 3, dtype=DT),
        root_transform=_rigid([0.0, 1, 0], 0.3, [0.1, -0.2, 0.05]),
    )
    bind_extra = _rigid([1.0, 0, 0], 0.4, [0.05, 0.1, -0.1])
    mesh = _rigid([0.0, 0, 1], -0.2, [0.3, 0.0, 0.2])
    inverse_bind = torch.linalg.inv(sk.rest_globals()) @ bind_extra
    x = world[:, 0]
    a = torch.sigmoid((x - 0.7) / 0.08)
    b = torch.sigmoid((x - 1.4) / 0.08)
    weights = torch.stack([1 - a, a * (1 - b), a * b], 1)
    indices = torch.arange(3).expand(world.shape[0], 3).contiguous()
    bind_extra_inv = torch.linalg.inv(bind_extra)

    def to_bind(p):
        return p @ bind_extra_inv[:3, :3].T + bind_extra_inv[:3, 3]

    bind = to_bind(world)
    deformer = LBSDeformer(
        SkinnedMesh(
            skeleton=sk,
            bind_vertices=bind,
            faces=faces,
            inverse_bind=inverse_bind,
            mesh_transform=mesh,
            weight_indices=indices,
            weight_values=weights,
        )
    )
    g = torch.Generator().manual_seed(0)
    Q = 30
    bend = (torch.rand(Q, generator=g, dtype=DT) * 2 - 1) * 1.2
    wrist = (torch.rand(Q, generator=g, dtype=DT) * 2 - 1) * 0.9
    twist = (torch.rand(Q, generator=g, dtype=DT) * 2 - 1) * 0.3
    z, y, xa = (torch.tensor(v, dtype=DT).expand(Q, 3) for v in ([0, 0, 1.0], [0, 1.0, 0], [1.0, 0, 0]))
    poses = sk.rest_pose(Q)
    poses[:, 0] = axis_angle_to_quat(xa, twist)
    poses[:, 1] = axis_angle_to_quat(z, bend)
    poses[:, 2] = quat_multiply(axis_angle_to_quat(y, wrist), axis_angle_to_quat(z, 0.5 * wrist))
    # bulge: the +y side of the tube around the elbow swells with the bend (in the rest frame)
    radial = torch.cat([torch.zeros_like(world[:, :1]), world[:, 1:]], 1) / 0.25
    profile = torch.exp(-(((x - 0.7) / 0.2) ** 2)) * radial[:, 1].clamp(min=0)
    M = deformer.skin_transforms(poses)
    targets = torch.stack(
        [
            lbs(to_bind(world + 0.15 * bend[q].abs() * profile[:, None] * radial), M[q], indices, weights)
            for q in range(Q)
        ]
    )
    return {
        "skeleton": sk,
        "bind": bind,
        "faces": faces,
        "inverse_bind": inverse_bind,
        "mesh": mesh,
        "poses": poses,
        "M": M,
        "targets": targets,
        "bbox": float(torch.linalg.norm(bind.max(0).values - bind.min(0).values)),
    }


@pytest.fixture(scope="module")
def fits(scene):
    pytest.importorskip("py_dem_bones")
    args = (scene["bind"], scene["faces"], scene["M"], scene["targets"])
    return {h: fit_dembones(*args, num_helpers=h, max_influences=4, iterations=10) for h in (0, 2)}


def test_locked_joint_transforms_are_bit_identical(scene, fits):
    for result in fits.values():
        assert result.joint_transforms.dtype == DT
        assert torch.equal(result.joint_transforms, scene["M"])


def test_helpers_lower_training_rmse(fits):
    r0, r2 = fits[0], fits[2]
    assert r0.num_helpers == 0 and r2.num_helpers == 2
    assert r2.helper_transforms.shape == (30, 2, 4, 4)
    assert len(r2.rmse_history) == 3 and r2.rmse_history[0] == pytest.approx(r0.train_rmse, rel=1e-6)
    assert r2.train_rmse < 0.8 * r0.train_rmse, r2.rmse_history
    assert r2.fit_seconds >= r2.solver_seconds > 0
    # the helpers are rigid: rotation part orthonormal with det +1
    rot = r2.helper_transforms[..., :3, :3]
    assert torch.allclose(rot @ rot.transpose(-1, -2), torch.eye(3, dtype=DT).expand_as(rot), atol=1e-9)
    assert torch.allclose(torch.linalg.det(rot), torch.ones(30, 2, dtype=DT), atol=1e-9)


def test_weights_convex_sparse_and_complete(fits):
    for result in fits.values():
        idx, val = result.weight_indices, result.weight_values
        assert idx.shape == val.shape == (200, 4)
        assert (val >= 0).all()
        assert torch.allclose(val.sum(1), torch.ones(200, dtype=DT), atol=1e-9)
        assert int(idx.max()) < result.num_joints + result.num_helpers
        # nothing was truncated to K: our sparse reconstruction matches Dem Bones' own error
        assert result.train_rmse == pytest.approx(result.native_rmse, rel=1e-6)
    # the helpers really carry weight
    r2 = fits[2]
    helper_mass = r2.weight_values[r2.weight_indices >= r2.num_joints].sum()
    assert helper_mass > 1.0


def _skinned(scene) -> SkinnedMesh:
    """The scene's skinned mesh (no weights: the converter does not read them)."""
    return SkinnedMesh(
        skeleton=scene["skeleton"],
        bind_vertices=scene["bind"],
        faces=scene["faces"],
        inverse_bind=scene["inverse_bind"],
        mesh_transform=scene["mesh"],
    )


def test_converter_reproduces_dembones_reconstruction(scene, fits):
    for result in fits.values():
        rig, t, q, s = to_converted_rig(result, _skinned(scene), scene["poses"])
        H = result.num_helpers
        assert t.shape == (30, H, 3) and q.shape == (30, H, 4) and s.shape == (30, H, 3)
        assert torch.equal(s, torch.ones_like(s))
        assert torch.allclose(q.norm(dim=-1), torch.ones(30, H, dtype=DT), atol=1e-12)
        assert rig.num_helpers == H and rig.max_influences == 4
        deformed = rig.deform(scene["poses"], t, q, s)
        err = float((deformed - result.reconstruction()).norm(dim=-1).max())
        assert err <= 1e-4 * scene["bbox"], err
        assert torch.allclose(rig.bone_transforms(scene["poses"], t, q, s)[:, :3], scene["M"], atol=1e-12)


def test_converter_any_parent_and_rest_frame(scene, fits):
    """Overriding the parents still reproduces the fit; at its rest TRS a helper skins like its parent."""
    result = fits[2]
    rig, t, q, s = to_converted_rig(
        result,
        _skinned(scene),
        scene["poses"],
        helper_parents=torch.tensor([2, 0]),
        helper_names=["bulge_a", "bulge_b"],
    )
    assert rig.helper_parents.tolist() == [2, 0] and rig.helper_names == ["bulge_a", "bulge_b"]
    err = float((rig.deform(scene["poses"], t, q, s) - result.reconstruction()).norm(dim=-1).max())
    assert err <= 1e-4 * scene["bbox"], err
    rest = rig.bone_transforms(scene["poses"][:3])  # helpers at rest TRS
    assert torch.allclose(rest[:, 3:], rest[:, rig.helper_parents], atol=1e-12)
    # each helper's bind frame sits at the weighted centroid of the vertices it influences
    dense = torch.zeros(200, 5, dtype=DT).scatter_add(1, result.weight_indices, result.weight_values)[:, 3:]
    centroid = (dense.T @ scene["bind"]) / dense.sum(0)[:, None]
    assert torch.allclose(torch.linalg.inv(rig.helper_inverse_bind())[:, :3, 3], centroid, atol=1e-10)


def test_converter_rejects_mismatched_poses(scene, fits):
    wrong = scene["poses"].flip(0)
    with pytest.raises(ValueError, match="joint transforms"):
        to_converted_rig(fits[2], _skinned(scene), wrong)


def test_float32_inputs_give_float32_outputs(scene):
    pytest.importorskip("py_dem_bones")
    f32 = {k: scene[k].float() for k in ("bind", "M", "targets")}
    result = fit_dembones(f32["bind"], scene["faces"], f32["M"], f32["targets"], num_helpers=1, iterations=3)
    assert result.helper_transforms.dtype == torch.float32 and result.weight_values.dtype == torch.float32
    assert torch.equal(result.joint_transforms, f32["M"])


def test_bad_inputs_are_refused(scene):
    pytest.importorskip("py_dem_bones")
    with pytest.raises(ValueError, match="vertices must have shape"):
        fit_dembones(scene["bind"], scene["faces"], scene["M"], scene["targets"][:, :10], num_helpers=1)
    with pytest.raises(ValueError, match="num_helpers"):
        fit_dembones(scene["bind"], scene["faces"], scene["M"], scene["targets"], num_helpers=-1)
    with pytest.raises(ValueError, match="faces"):
        fit_dembones(scene["bind"], scene["faces"] + 1000, scene["M"], scene["targets"], num_helpers=1)


def test_missing_package_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "py_dem_bones", None)  # makes `import py_dem_bones` fail
    with pytest.raises(ImportError, match=r"\[bench\]"):
        import_dem_bones()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_umeyama_recovers_rigid_and_similarity_transforms(dtype):
    """The seeding estimator (torchrig.rotations.umeyama): exact on noiseless data, batched, proper rotations."""
    g = torch.Generator().manual_seed(3)
    src = torch.randn(7, 3, generator=g, dtype=DT)
    t = torch.randn(5, 3, generator=g, dtype=DT)
    q = random_quat(5, generator=g, dtype=DT)
    scale = torch.tensor([0.5, 1.0, 1.5, 2.0, 3.0], dtype=DT)
    true = trs_to_matrix(t, q, scale[:, None].expand(5, 3))
    dst = src @ true[:, :3, :3].transpose(-1, -2) + true[:, None, :3, 3]  # (5, 7, 3)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    fit = umeyama(src.to(dtype), dst.to(dtype))
    assert fit.shape == (5, 4, 4) and fit.dtype == dtype
    assert torch.allclose(fit.double(), true, atol=tol)
    rigid = trs_to_matrix(t, q)
    fit = umeyama(
        src.to(dtype), (src @ rigid[:, :3, :3].transpose(-1, -2) + rigid[:, None, :3, 3]).to(dtype), with_scale=False
    )
    assert torch.allclose(fit.double(), rigid, atol=tol)
    # a mirrored target still gives a proper rotation (det +1), and weights select the points that count
    mirrored = src * torch.tensor([-1.0, 1, 1], dtype=DT)
    assert torch.allclose(
        torch.linalg.det(umeyama(src, mirrored, with_scale=False)[:3, :3]), torch.tensor(1.0, dtype=DT)
    )
    w = torch.tensor([1.0, 1, 1, 1, 0, 0, 0], dtype=DT)
    dst0 = dst[1].clone()
    dst0[4:] += 5.0  # outliers with zero weight
    assert torch.allclose(umeyama(src, dst0, weights=w), true[1], atol=1e-10)
