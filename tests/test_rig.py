"""ConvertedRig: the plain-dict checkpoint round trip (state_dict / from_state_dict / to)."""

from __future__ import annotations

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
