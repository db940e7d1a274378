"""Helper bones: non-rigid (scale + rotation + translation) bones local to a parent joint.

A helper ``h`` is a child of skeleton joint ``p(h)`` with a rest local TRS ``R0_h`` (translation
``t0``, rotation ``q0``, scale ``s0``). In pose ``q`` its local transform is
``L_qh = T(t_qh) R(q_qh) S(s_qh)`` and its global ``G_qh = G_{q,p(h)} L_qh``. Its inverse bind
matrix is ``IBM_h = inv(R0_h) IBM_{p(h)}``, so a helper at its rest TRS skins exactly like its
parent joint, and the glTF skinning formula ``inv(mesh) G_qh IBM_h`` holds for helpers as for joints.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrig.rotations import trs_to_matrix

__all__ = ["helper_inverse_bind", "helper_globals", "helper_local_transforms"]


def helper_local_transforms(translation: Tensor, rotation: Tensor, scale: Tensor) -> Tensor:
    """Local ``T @ R @ S`` of helpers: ``(..., H, 3)``, ``(..., H, 4)``, ``(..., H, 3)`` -> ``(..., H, 4, 4)``."""
    return trs_to_matrix(translation, rotation, scale)


def helper_inverse_bind(joint_inverse_bind: Tensor, parents: Tensor, rest_local: Tensor) -> Tensor:
    """``IBM_h = inv(R0_h) @ IBM_{p(h)}``: ``(H, 4, 4)`` from ``(J, 4, 4)``, ``(H,)``, ``(H, 4, 4)``."""
    if rest_local.shape != (parents.shape[0], 4, 4):
        raise ValueError(
            f"helper_inverse_bind: rest_local must have shape ({parents.shape[0]}, 4, 4), got {tuple(rest_local.shape)}"
        )
    return torch.linalg.inv(rest_local) @ joint_inverse_bind[parents]


def helper_globals(joint_globals: Tensor, parents: Tensor, local: Tensor) -> Tensor:
    """``G_qh = G_{q,p(h)} @ L_qh``: ``(..., H, 4, 4)`` from ``(..., J, 4, 4)``, ``(H,)``, ``(..., H, 4, 4)``."""
    if local.shape[-3] != parents.shape[0]:
        raise ValueError(f"helper_globals: {parents.shape[0]} parents but local has shape {tuple(local.shape)}")
    return joint_globals[..., parents, :, :] @ local
