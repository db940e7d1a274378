"""LBS with procedural rigid helper bones: twist helpers and half-rotation helpers.

A helper bone is an extra joint whose local rotation is computed from the pose, never posed
directly. For a helper driven by joint ``c`` (parent ``p``), with ``r_c = conj(rest_c) q_c`` the
rotation of ``c`` relative to its rest and ``a`` the twist axis in ``c``'s local rest frame:

- ``"twist"``: ``q_h = rest_c * twist(r_c)^f``: a fraction ``f`` of the twist of ``c`` about ``a``
  (``r_c = swing * twist``, :func:`torchrig.rotations.swing_twist`);
- ``"half"``: ``q_h = slerp(rest_c, q_c, t) = rest_c * r_c^t``: at ``t = 0.5`` exactly half-way between
  the parent's frame (carrying ``c``'s rest rotation) and ``c``'s frame.

The helper is a child of ``p`` placed at ``c``'s rest offset (so its rotation axis passes through
joint ``c``). Optionally its origin slides with the bend: ``t_h = t_c + slide * (q_c a - rest_c a)``
(in ``p``'s frame; zero at rest, smooth everywhere), which makes the skin around the joint bulge
out (``slide < 0``: away from the inside of the bend) or in.

The public skeleton (what poses address) has the ``J`` real joints only; internally an extended
skeleton of ``B = J + H`` bones is posed and skinned.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer
from torchrig.errors import InputError
from torchrig.rotations import (
    axis_angle_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_rotate,
    quat_slerp,
    swing_twist,
    trs_to_matrix,
)
from torchrig.skeleton import Skeleton, forward_kinematics
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import check_sparse_weights, lbs, skinning_transforms, sparse_to_dense, top_k_weights

__all__ = ["HelperBone", "RigidHelperDeformer", "fold_helper_weights", "blend_helper_weights"]

HELPER_KINDS = ("twist", "half")


@dataclass(frozen=True)
class HelperBone:
    """A procedural rigid helper bone.

    Attributes:
        name: the helper's name (unique, not a joint name).
        kind: ``"twist"`` or ``"half"`` (see the module docstring).
        joint: the driving joint ``c`` (not a root); the helper is a child of ``c``'s parent.
        fraction: twist fraction ``f`` (``"twist"``) or slerp parameter ``t`` (``"half"``); default 0.5.
        axis: twist axis ``(3,)`` in ``c``'s local rest frame; default ``skeleton.limits.twist_axis[c]``
            (the bone direction).
        slide: how far the helper's origin moves per unit of ``q_c a - rest_c a``; default 0 (pure rotation).
    """

    name: str
    kind: str
    joint: str
    fraction: float = 0.5
    axis: Sequence[float] | None = None
    slide: float = 0.0


def fold_helper_weights(
    indices: Tensor,
    values: Tensor,
    helper_parents: Sequence[int],
    helper_joints: Sequence[int],
    fractions: Sequence[float],
    num_joints: int,
) -> tuple[Tensor, Tensor]:
    """The plain-LBS equivalent of helper weights: each helper's weight goes back to the real joints.

    A helper ``f`` of the way (in rotation) from its parent joint to its driving joint gives
    ``1 - f`` of its weight to the parent and ``f`` to the driving joint; this undoes
    :func:`blend_helper_weights` exactly for ``f = 0.5``.

    Args:
        indices, values: ``(V, K)`` weights over ``B = J + H`` bones (helper ``h`` is bone ``J + h``).
        helper_parents, helper_joints: ``H`` parent and driving joint indices.
        fractions: ``H`` fractions ``f``.
        num_joints: ``J``.

    Returns:
        ``(V, K)`` indices and values over the ``J`` joints (summing to one).
    """
    H = len(helper_parents)
    dense = sparse_to_dense(indices, values, num_joints + H)
    out = dense[:, :num_joints].clone()
    for h, (p, c, f) in enumerate(zip(helper_parents, helper_joints, fractions, strict=True)):
        out[:, p] += (1.0 - f) * dense[:, num_joints + h]
        out[:, c] += f * dense[:, num_joints + h]
    return top_k_weights(out, indices.shape[1])


def blend_helper_weights(
    indices: Tensor,
    values: Tensor,
    num_bones: int,
    blends: Sequence[tuple[int, int, int]],
    max_influences: int = 4,
) -> tuple[Tensor, Tensor]:
    """Give helpers a share of the weight where a vertex blends between a joint and its child.

    For each ``(parent, child, helper)`` bone triple, a vertex with weights ``w_p``, ``w_c`` (total
    ``T``, blend ``s = w_c / T``) gets the quadratic Bernstein split ``w_p' = T (1 - s)^2``,
    ``w_h = 2 T s (1 - s)``, ``w_c' = T s^2``: smooth, still summing to one, and the helper (which
    sits half-way in rotation) takes the middle of the blend, where LBS collapses most.

    Args:
        indices, values: ``(V, K)`` weights over ``num_bones`` bones.
        num_bones: ``B`` (helpers included).
        blends: ``(parent, child, helper)`` bone indices.
        max_influences: influences kept per vertex (the largest, renormalised).

    Returns:
        ``(V, max_influences)`` indices and values.
    """
    dense = sparse_to_dense(indices, values, num_bones)
    for p, c, h in blends:
        wp, wc = dense[:, p].clone(), dense[:, c].clone()
        total = wp + wc
        s = wc / total.clamp(min=1e-30)
        dense[:, p] = total * (1 - s) ** 2
        dense[:, c] = total * s**2
        dense[:, h] = dense[:, h] + 2 * total * s * (1 - s)
    return top_k_weights(dense, max_influences)


class RigidHelperDeformer(Deformer):
    """LBS on the skeleton plus procedural rigid helper bones (twist / half-rotation helpers).

    Args:
        mesh: the skinned mesh; its ``(V, K)`` weights are over the ``J`` real joints. Without weights:
            the skin weights with every helper's weight given back to its parent and driving joints
            (plain LBS "with the same weights", see :func:`fold_helper_weights`).
        helpers: the :class:`HelperBone` s, ``H`` of them (default none: plain LBS).
        skin_indices, skin_values: ``(V, K)`` skin weights over ``B = J + H`` bones (helper ``h`` is
            bone ``J + h``); default the mesh's weights (then the helpers move nothing).
        name: as :class:`Deformer`.
    """

    def __init__(
        self,
        mesh: SkinnedMesh,
        *,
        helpers: Sequence[HelperBone] = (),
        skin_indices: Tensor | None = None,
        skin_values: Tensor | None = None,
        name: str = "",
    ) -> None:
        super().__init__(mesh, name=name)
        skeleton = mesh.skeleton
        J, dtype = skeleton.num_joints, skeleton.dtype
        helpers = list(helpers)
        names = [h.name for h in helpers]
        if len(set(names)) != len(names) or set(names) & set(skeleton.names):
            raise InputError(f"helpers: names must be unique and differ from the joints', got {names}")
        joints, parents = [], []
        for h in helpers:
            if h.kind not in HELPER_KINDS:
                raise InputError(f"helper {h.name!r}: kind must be one of {HELPER_KINDS}, got {h.kind!r}")
            c = skeleton.index(h.joint)
            if int(skeleton.parents[c]) < 0:
                raise InputError(f"helper {h.name!r}: driving joint {h.joint!r} is a root (no parent)")
            joints.append(c)
            parents.append(int(skeleton.parents[c]))
        if (skin_indices is None) != (skin_values is None):
            raise InputError("skin_indices and skin_values must be given together")
        if skin_indices is None:
            if not mesh.has_weights:
                raise InputError("RigidHelperDeformer: skin weights are required (skin_* or the mesh's weight_*)")
            skin_indices, skin_values = mesh.weight_indices, mesh.weight_values
        skin_indices = torch.as_tensor(skin_indices, dtype=torch.long)
        skin_values = torch.as_tensor(skin_values, dtype=dtype)
        check_sparse_weights(mesh.bind_vertices, skin_indices, skin_values, J + len(helpers))
        if not mesh.has_weights:  # the plain-LBS equivalent over the J joints
            folded = fold_helper_weights(
                skin_indices,
                skin_values,
                helper_parents=parents,
                helper_joints=joints,
                fractions=[h.fraction for h in helpers],
                num_joints=J,
            )
            self.mesh = mesh.with_weights(*folded)
        self.helpers = helpers
        self.register_buffer("skin_indices", skin_indices)
        self.register_buffer("skin_values", skin_values)
        self.register_buffer("helper_joints", torch.tensor(joints, dtype=torch.long))
        self.register_buffer("helper_parents", torch.tensor(parents, dtype=torch.long))
        self.register_buffer("helper_fractions", torch.tensor([h.fraction for h in helpers], dtype=dtype))
        self.register_buffer("helper_slides", torch.tensor([h.slide for h in helpers], dtype=dtype))
        axes = [
            torch.as_tensor(h.axis, dtype=dtype) if h.axis is not None else skeleton.limits.twist_axis[c]
            for h, c in zip(helpers, joints, strict=True)
        ]
        axes_t = torch.stack(axes) if axes else torch.zeros(0, 3, dtype=dtype)
        self.register_buffer("helper_axes", axes_t / torch.linalg.norm(axes_t, dim=-1, keepdim=True))
        twist_ids = [i for i, h in enumerate(helpers) if h.kind == "twist"]
        half_ids = [i for i, h in enumerate(helpers) if h.kind == "half"]
        self.register_buffer("_twist_ids", torch.tensor(twist_ids, dtype=torch.long))
        self.register_buffer("_half_ids", torch.tensor(half_ids, dtype=torch.long))
        order = torch.cat([self._twist_ids, self._half_ids])
        self.register_buffer("_unsort", torch.argsort(order))
        # the extended skeleton: helpers appended, each a child of its driving joint's parent
        jt = self.helper_joints
        self.extended_skeleton = Skeleton(
            names=skeleton.names + names,
            parents=torch.cat([skeleton.parents, self.helper_parents]),
            rest_translations=torch.cat([skeleton.rest_translations, skeleton.rest_translations[jt]]),
            rest_rotations=torch.cat([skeleton.rest_rotations, skeleton.rest_rotations[jt]]),
            rest_scales=torch.cat([skeleton.rest_scales, skeleton.rest_scales[jt]]),
            root_transform=skeleton.root_transform,
        )
        # helper inverse binds: at rest a helper maps bind space like its parent joint,
        # IBM_h = inv(G_h^rest) @ G_p^rest @ IBM_p
        g = self._extended_globals(skeleton.rest_pose(1))[0]
        ibm_h = torch.linalg.inv(g[J:]) @ g[self.helper_parents] @ self.inverse_bind[self.helper_parents]
        self.register_buffer("extended_inverse_bind", torch.cat([self.inverse_bind, ibm_h]))

    def _apply(self, fn: Callable[[Tensor], Tensor], recurse: bool = True):  # type: ignore[override]
        super()._apply(fn, recurse)
        self.extended_skeleton = self.extended_skeleton.map(fn)
        return self

    @property
    def helper_names(self) -> list[str]:
        return [h.name for h in self.helpers]

    def helper_rotations(self, rotations: Tensor) -> Tensor:
        """Local rotations of the helpers ``(Q, H, 4)`` for joint rotations ``(Q, J, 4)``."""
        self.skeleton.check_pose(rotations)
        rest = self.skeleton.rest_rotations[self.helper_joints]  # (H, 4)
        qc = rotations[..., self.helper_joints, :]  # (..., H, 4)
        parts = []
        if len(self._twist_ids):
            ids = self._twist_ids
            rel = quat_multiply(quat_conjugate(rest[ids]), qc[..., ids, :])
            _, twist = swing_twist(rel, self.helper_axes[ids])
            part = axis_angle_to_quat(self.helper_axes[ids], self.helper_fractions[ids] * twist)
            parts.append(quat_multiply(rest[ids], part))
        if len(self._half_ids):
            ids = self._half_ids
            parts.append(quat_slerp(rest[ids], qc[..., ids, :], self.helper_fractions[ids]))
        if not parts:
            return qc
        return torch.cat(parts, dim=-2)[..., self._unsort, :]

    def _extended_globals(self, rotations: Tensor) -> Tensor:
        """Global transforms ``(Q, B, 4, 4)`` of joints and helpers for joint rotations ``(Q, J, 4)``."""
        ext = self.extended_skeleton
        J = self.num_joints
        rot = torch.cat([rotations, self.helper_rotations(rotations)], dim=-2)  # (Q, B, 4)
        trans = ext.rest_translations.expand(rot.shape[:-1] + (3,))
        if len(self.helpers):
            # sliding helpers: t_h = t_c + slide * (q_c a - rest_c a), in the parent's frame
            a = self.helper_axes
            qc = rotations[..., self.helper_joints, :]
            moved = quat_rotate(qc, a.expand(qc.shape[:-1] + (3,)))
            offset = self.helper_slides[:, None] * (moved - quat_rotate(ext.rest_rotations[J:], a))
            trans = torch.cat([trans[..., :J, :], trans[..., J:, :] + offset], dim=-2)
        local = trs_to_matrix(trans, rot, ext.rest_scales)
        return forward_kinematics(local, ext.parents, ext.root_transform, ext._levels)

    def extended_skin_transforms(self, rotations: Tensor) -> Tensor:
        """Skinning matrices ``(Q, B, 4, 4)`` of the ``J`` joints then the ``H`` helpers."""
        g = self._extended_globals(rotations)
        return skinning_transforms(g, self.extended_inverse_bind, self.mesh_inverse)

    def _deform(self, rotations: Tensor) -> Tensor:
        m = self.extended_skin_transforms(rotations)
        return lbs(self.bind_vertices, m, self.skin_indices, self.skin_values)
