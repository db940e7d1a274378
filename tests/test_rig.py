"""ConvertedRig: the plain-dict checkpoint round trip (state_dict / from_state_dict / to)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from torchrig import rotations as R
from torchrig.demos import make_demo
from torchrig.rig import ConvertedRig
from torchrig.skinned_mesh import MESH_FIELDS

#: the checkpoint's keys, in order: the skeleton's, then every other field of the rig under its own name
KEYS = (
    "joint_names parents rest_translations rest_rotations rest_scales root_transform limits "
    "bind_vertices faces inverse_bind mesh_transform weight_indices weight_values "
    "helper_parents helper_rest_translation helper_rest_rotation helper_rest_scale helper_names"
).split()


def _rig() -> ConvertedRig:
    d = make_demo("branched", torch.float64)
    return ConvertedRig(
        **{k: getattr(d.mesh, k) for k in MESH_FIELDS},
        helper_parents=torch.tensor([1, 3]),
        helper_rest_translation=torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]], dtype=torch.float64),
    )


def test_state_dict_round_trip_is_a_plain_copy():
    rig = _rig()
    sd = rig.state_dict()
    assert list(sd) == KEYS
    assert sd["helper_names"] == ["helper_0", "helper_1"] and isinstance(sd["helper_names"], list)
    sd["bind_vertices"][0, 0] += 1.0  # a copy, not a view of the rig's tensors
    assert not torch.equal(sd["bind_vertices"], rig.bind_vertices)
    back = ConvertedRig.from_state_dict(rig.state_dict())
    pose = R.random_quat(3, rig.skeleton.num_joints, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    t = torch.randn(3, 2, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 0.1
    assert torch.equal(back.deform(pose, t), rig.deform(pose, t))
    r32 = rig.to(torch.float32)
    assert r32.bind_vertices.dtype == torch.float32 and r32.weight_indices.dtype == torch.long
    torch.testing.assert_close(r32.deform(pose.float(), t.float()).double(), rig.deform(pose, t), atol=1e-5, rtol=0)


def test_the_rig_holds_the_source_mesh_whole(tmp_path):
    """ConvertedRig(mesh, weights) and ConvertedRig(skeleton=..., ...) are one rig; the mesh is kept without its
    own skin weights (the rig's weights cover J + H bones); the checkpoint loads with weights_only=True."""
    d = make_demo("branched", torch.float64)
    H = 2
    helpers = {"helper_parents": torch.tensor([1, 3]), "helper_rest_translation": 0.1 * torch.ones(H, 3).double()}
    J = d.mesh.num_joints
    idx = d.mesh.weight_indices.clone()
    idx[:, -1] = J + torch.arange(idx.shape[0]) % H  # some weight on the helpers
    w = d.mesh.weight_values
    by_mesh = ConvertedRig(d.mesh, idx, w, **helpers)
    by_fields = ConvertedRig(**{k: getattr(d.mesh, k) for k in MESH_FIELDS[:5]}, weight_indices=idx,
                             weight_values=w, **helpers)  # fmt: skip
    assert by_mesh.mesh.skeleton is d.mesh.skeleton and not by_mesh.mesh.has_weights
    assert by_mesh.bind_vertices is d.mesh.bind_vertices and by_mesh.inverse_bind is d.mesh.inverse_bind
    pose = R.random_quat(3, J, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.equal(by_mesh.deform(pose), by_fields.deform(pose))
    lbs_only = ConvertedRig(d.mesh)  # the mesh's own skin weights, no helpers
    assert lbs_only.num_helpers == 0 and torch.equal(lbs_only.weight_indices, d.mesh.weight_indices)
    torch.testing.assert_close(lbs_only.deform(pose), d.deform(pose), atol=1e-12, rtol=0)
    torch.save(by_mesh.state_dict(), tmp_path / "rig.pt")
    back = ConvertedRig.from_state_dict(torch.load(tmp_path / "rig.pt", weights_only=True))
    assert list(back.state_dict()) == KEYS and torch.equal(back.deform(pose), by_mesh.deform(pose))
    rows = replace(by_mesh, bind_vertices=by_mesh.bind_vertices[:5], faces=by_mesh.faces[:0],
                   weight_indices=idx[:5], weight_values=w[:5])  # fmt: skip
    assert rows.mesh.skeleton is d.mesh.skeleton and torch.equal(rows.deform(pose), by_mesh.deform(pose)[:, :5])
    with pytest.raises(ValueError, match="weight_indices and weight_values"):
        ConvertedRig(d.mesh.with_weights(None, None))
    with pytest.raises(TypeError, match="unexpected keyword"):
        ConvertedRig(d.mesh, idx, w, bind_vertice=d.mesh.bind_vertices)
