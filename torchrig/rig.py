"""The converted rig: LBS over skeleton joints and helper bones, with sparse weights.

Bones are the ``J`` skeleton joints followed by the ``H`` helpers (``B = J + H``); weight indices
address that order. The rig holds the source's :class:`~torchrig.skinned_mesh.SkinnedMesh` (skeleton,
bind mesh, faces, inverse binds, mesh transform; docs/design.md section 2) whole, and its own weights over
the ``J + H`` bones beside it. :meth:`ConvertedRig.state_dict` / :meth:`ConvertedRig.from_state_dict` give a
checkpointable plain dict.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from torchrig.errors import InputError
from torchrig.helper_bones import helper_globals, helper_inverse_bind, helper_local_transforms
from torchrig.rotations import quat_identity, trs_to_matrix
from torchrig.skeleton import JointLimits, Skeleton
from torchrig.skinned_mesh import MeshFields, SkinnedMesh
from torchrig.skinning import check_sparse_weights, lbs, skinning_transforms

__all__ = ["ConvertedRig"]

#: the checkpoint keys of the mesh's own fields (after the skeleton's), then those of the rig's, in order
_MESH_KEYS = ("bind_vertices", "faces", "inverse_bind", "mesh_transform")
_RIG_KEYS = (
    "weight_indices",
    "weight_values",
    "helper_parents",
    "helper_rest_translation",
    "helper_rest_rotation",
    "helper_rest_scale",
    "helper_names",
)


@dataclass(init=False)
class ConvertedRig(MeshFields):
    """A skeleton + helper-bone LBS rig: the source's skinned mesh, weights over ``J + H`` bones, helpers.

    Build it from a mesh, ``ConvertedRig(mesh, weight_indices, weight_values, helper_parents=...)``, or from
    the mesh's fields given apart by keyword (``skeleton=, bind_vertices=, faces=, inverse_bind=,
    mesh_transform=``, as :class:`~torchrig.skinned_mesh.SkinnedMesh` takes them), which builds the mesh;
    fields given with a mesh replace the mesh's (so ``dataclasses.replace(rig, bind_vertices=...)`` works).

    Attributes:
        mesh: the source's skinned mesh (``J`` joints, ``V`` vertices), held without skin weights; read-only
            shortcuts ``skeleton``, ``bind_vertices (V, 3)``, ``faces (F, 3)``, ``inverse_bind (J, 4, 4)``,
            ``mesh_transform (4, 4)``.
        weight_indices, weight_values: ``(V, K)`` sparse weights over the ``J + H`` bones; default (None):
            the mesh's own skin weights (an LBS rig of the source).
        helper_parents: ``(H,)`` long, parent joint of each helper.
        helper_rest_translation, helper_rest_rotation, helper_rest_scale: ``(H, 3)``, ``(H, 4)``,
            ``(H, 3)`` rest local TRS of each helper relative to its parent.
        helper_names: ``H`` names (default ``helper_<i>``).

    Raises:
        ValueError: a wrong shape or value (the message names the field), or no weights.
    """

    mesh: SkinnedMesh
    weight_indices: Tensor
    weight_values: Tensor
    helper_parents: Tensor
    helper_rest_translation: Tensor
    helper_rest_rotation: Tensor
    helper_rest_scale: Tensor
    helper_names: list[str]

    def __init__(
        self,
        mesh: SkinnedMesh | None = None,
        weight_indices: Tensor | None = None,
        weight_values: Tensor | None = None,
        helper_parents: Tensor | None = None,
        helper_rest_translation: Tensor | None = None,
        helper_rest_rotation: Tensor | None = None,
        helper_rest_scale: Tensor | None = None,
        helper_names: list[str] | None = None,
        **mesh_fields: Tensor | Skeleton,
    ) -> None:
        unknown = sorted(set(mesh_fields) - {"skeleton", *_MESH_KEYS})
        if unknown:
            raise TypeError(f"ConvertedRig: unexpected keyword arguments {unknown}")
        if mesh is None:
            mesh = SkinnedMesh(**mesh_fields)
        elif not isinstance(mesh, SkinnedMesh):
            raise InputError(f"ConvertedRig.mesh: expected a SkinnedMesh, got {type(mesh).__name__}")
        elif mesh_fields:  # e.g. dataclasses.replace(rig, bind_vertices=...): a copy of the mesh with those
            mesh = replace(mesh, **mesh_fields)
        if weight_indices is None and weight_values is None:
            weight_indices, weight_values = mesh.weight_indices, mesh.weight_values
        if weight_indices is None or weight_values is None:
            raise InputError("ConvertedRig: weight_indices and weight_values (V, K) are required (the mesh has none)")
        self.mesh = mesh.with_weights(None, None) if mesh.has_weights else mesh
        self.weight_indices, self.weight_values = weight_indices, weight_values
        dt = mesh.dtype
        self.helper_parents = torch.as_tensor(
            torch.zeros(0, dtype=torch.long) if helper_parents is None else helper_parents, dtype=torch.long
        )
        H = self.helper_parents.shape[0]
        rest = (helper_rest_translation, helper_rest_rotation, helper_rest_scale)
        defaults = (torch.zeros(H, 3, dtype=dt), quat_identity(H, dtype=dt), torch.ones(H, 3, dtype=dt))
        self.helper_rest_translation, self.helper_rest_rotation, self.helper_rest_scale = (
            d if x is None else x for x, d in zip(rest, defaults, strict=True)
        )
        self.helper_names = list(helper_names) if helper_names else [f"helper_{h}" for h in range(H)]
        for name, shape in [
            ("helper_rest_translation", (H, 3)),
            ("helper_rest_rotation", (H, 4)),
            ("helper_rest_scale", (H, 3)),
        ]:
            if tuple(getattr(self, name).shape) != shape:
                raise InputError(f"ConvertedRig.{name}: expected {shape}, got {tuple(getattr(self, name).shape)}")
        if len(self.helper_names) != H:
            raise InputError(f"ConvertedRig.helper_names: expected {H} names, got {len(self.helper_names)}")
        clash = set(self.helper_names) & set(self.skeleton.names)
        if clash:
            raise InputError(f"ConvertedRig.helper_names: names clash with joint names: {sorted(clash)}")
        J = self.skeleton.num_joints
        if H and (int(self.helper_parents.min()) < 0 or int(self.helper_parents.max()) >= J):
            raise InputError(f"ConvertedRig.helper_parents: must lie in [0, {J}), got {self.helper_parents.tolist()}")
        check_sparse_weights(self.bind_vertices, self.weight_indices, self.weight_values, J + H)

    @property
    def num_helpers(self) -> int:
        return int(self.helper_parents.shape[0])

    @property
    def num_bones(self) -> int:
        return self.skeleton.num_joints + self.num_helpers

    @property
    def max_influences(self) -> int:
        return int(self.weight_indices.shape[1])

    def helper_rest_local(self) -> Tensor:
        """Rest local TRS matrices of the helpers: ``(H, 4, 4)``."""
        return trs_to_matrix(self.helper_rest_translation, self.helper_rest_rotation, self.helper_rest_scale)

    def helper_inverse_bind(self) -> Tensor:
        """Inverse bind matrices of the helpers ``inv(R0_h) IBM_p(h)``: ``(H, 4, 4)``."""
        return helper_inverse_bind(self.inverse_bind, self.helper_parents, self.helper_rest_local())

    def rest_helper_pose(self, *batch: int) -> tuple[Tensor, Tensor, Tensor]:
        """Helper local TRS at rest, expanded to ``(*batch, H, 3 | 4 | 3)``."""
        return (
            self.helper_rest_translation.expand(*batch, -1, -1),
            self.helper_rest_rotation.expand(*batch, -1, -1),
            self.helper_rest_scale.expand(*batch, -1, -1),
        )

    def bone_transforms(
        self,
        rotations: Tensor,
        helper_translation: Tensor | None = None,
        helper_rotation: Tensor | None = None,
        helper_scale: Tensor | None = None,
    ) -> Tensor:
        """Skinning matrices of all bones ``(Q, J + H, 4, 4)``.

        Args:
            rotations: ``(Q, J, 4)`` local joint rotations.
            helper_translation, helper_rotation, helper_scale: ``(Q, H, 3)``, ``(Q, H, 4)``,
                ``(Q, H, 3)`` helper local TRS (default: rest).
        """
        Q = rotations.shape[0]
        g = self.skeleton.forward_kinematics(rotations)  # (Q, J, 4, 4)
        mesh_inv = torch.linalg.inv(self.mesh_transform)
        joints = skinning_transforms(g, self.inverse_bind, mesh_inv)
        if self.num_helpers == 0:
            return joints
        rt, rq, rs = self.rest_helper_pose(Q)
        t = rt if helper_translation is None else helper_translation
        q = rq if helper_rotation is None else helper_rotation
        s = rs if helper_scale is None else helper_scale
        hg = helper_globals(g, self.helper_parents, helper_local_transforms(t, q, s))
        helpers = skinning_transforms(hg, self.helper_inverse_bind(), mesh_inv)
        return torch.cat([joints, helpers], dim=-3)

    def deform(self, rotations: Tensor, *helper_trs: Tensor | None) -> Tensor:
        """Skinned vertices ``(Q, V, 3)`` of ``rotations (Q, J, 4)`` and the helpers' local TRS ``helper_trs``
        (translation ``(Q, H, 3)``, rotation ``(Q, H, 4)``, scale ``(Q, H, 3)``; default rest), as in
        :meth:`bone_transforms`."""
        m = self.bone_transforms(rotations, *helper_trs)
        return lbs(self.bind_vertices, m, self.weight_indices, self.weight_values)

    def state_dict(self) -> dict:
        """A plain dict of tensors, lists and strings (``torch.save``-able, no pickled classes)."""
        sk = self.skeleton
        return {
            "joint_names": list(sk.names),
            "parents": sk.parents.clone(),
            "rest_translations": sk.rest_translations.clone(),
            "rest_rotations": sk.rest_rotations.clone(),
            "rest_scales": sk.rest_scales.clone(),
            "root_transform": sk.root_transform.clone(),
            "limits": {k: getattr(sk.limits, k).clone() for k in ("twist_axis", "swing", "twist_min", "twist_max")},
            **{k: getattr(self.mesh, k).clone() for k in _MESH_KEYS},
            **{k: _copy(getattr(self, k)) for k in _RIG_KEYS},
        }

    @classmethod
    def from_state_dict(cls, d: dict) -> ConvertedRig:
        """Inverse of :meth:`state_dict`."""
        sk = Skeleton(
            names=list(d["joint_names"]),
            parents=d["parents"],
            rest_translations=d["rest_translations"],
            rest_rotations=d["rest_rotations"],
            rest_scales=d["rest_scales"],
            limits=JointLimits(**d["limits"]),
            root_transform=d["root_transform"],
        )
        return cls(SkinnedMesh(sk, **{k: d[k] for k in _MESH_KEYS}), **{k: d[k] for k in _RIG_KEYS})

    def to(self, *args, **kwargs) -> ConvertedRig:
        d = self.state_dict()
        out = {}
        for k, v in d.items():
            if isinstance(v, Tensor) and v.is_floating_point():
                v = v.to(*args, **kwargs)
            elif isinstance(v, dict):
                v = {kk: vv.to(*args, **kwargs) for kk, vv in v.items()}
            out[k] = v
        return ConvertedRig.from_state_dict(out)


def _copy(value: Tensor | list) -> Tensor | list:
    return list(value) if isinstance(value, list) else value.clone()
