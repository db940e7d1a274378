"""Re-bind a glTF skinned mesh at its rest pose: the mesh torchrig converts is the one a viewer renders at rest.

glTF binds a mesh with inverse bind matrices: a viewer skins ``POSITION`` as
``v_i = sum_k w_ik inv(W_mesh) @ G_k @ IBM_k @ p_i`` (``G_k`` the joint globals, ``W_mesh`` the mesh node's
global). The *bind pose* (``inv(IBM_k)``) need not be the nodes' rest pose, and ``POSITION`` need not be in the
rest mesh's frame: DCC exports put the bind mesh in another frame (an armature's scale and rotation, a Z-up
bind space), or bind some joints in another pose than their rest. Re-binding at the rest pose expresses the same
rest mesh with the rest pose as the bind pose:

- bind vertices ``v_i = sum_k w_ik N_k @ p_i``, ``N_k = inv(W_mesh) @ G_k^rest @ IBM_k`` (the rest skinning
  matrices): the rest-pose mesh as a viewer renders it, in the mesh node's space;
- inverse binds ``IBM'_k = inv(G_k^rest) @ W_mesh``, so the rest skinning matrices become the identity and a
  pose's skinning matrix ``inv(W_mesh) @ G_k @ IBM'_k`` is the joint's motion from rest, whatever transform
  (a scaled, rotated parent node) sits above the skeleton and the mesh.

The re-bound skinning equals the asset's in every pose where each vertex's joints share one rest skinning
matrix ``N`` (a bind mesh in another frame, as every shared asset: SimpleSkin, RiggedSimple, CesiumMan). Where
joints are bound in another pose than their rest, one by one, it equals the asset at rest and, away from rest,
differs from the asset's own skinning by at most the *rest spread* ``s_i = sum_k w_ik |N_k p_i - v_i|`` (a
bound for every pose whose joint motions are rigid): :attr:`Rebind.spread_max`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Rebind", "rebind_at_rest", "REST_TOLERANCE"]

#: the bind pose counts as the rest pose when skinning the rest pose moves no vertex farther than this
#: fraction of the rest mesh's bbox diagonal (``torchrig inspect``'s "bind pose equals rest pose")
REST_TOLERANCE = 1e-5


@dataclass(frozen=True)
class Rebind:
    """The rest-pose binding of a skinned mesh, in float64.

    Attributes:
        bind_vertices: ``(V, 3)`` the rest-pose mesh (mesh node space): the bind vertices torchrig uses.
        inverse_bind: ``(J, 4, 4)`` inverse bind matrices of the rest pose, ``inv(G_rest) @ W_mesh``
            (last row exactly ``0 0 0 1``); the stored ones when ``rebound`` is False.
        rebound: whether the stored binding differs from the rest pose (some vertex moves by more than
            ``REST_TOLERANCE`` of the diagonal); if not, the stored vertices and matrices are kept as they are.
        bind_distance_max: largest distance between a stored bind vertex and its rest position (asset units).
        spread_max: largest rest spread (module docstring, asset units): 0 where the re-bound skinning equals
            the asset's in every pose.
        diagonal: the rest mesh's bounding-box diagonal.
    """

    bind_vertices: np.ndarray = field(repr=False)
    inverse_bind: np.ndarray = field(repr=False)
    rebound: bool
    bind_distance_max: float
    spread_max: float
    diagonal: float


def rebind_at_rest(
    positions: np.ndarray,
    weight_indices: np.ndarray,
    weight_values: np.ndarray,
    inverse_bind: np.ndarray,
    rest_globals: np.ndarray,
    mesh_global: np.ndarray,
) -> Rebind:
    """The rest-pose binding of a glTF skinned mesh (module docstring).

    Args:
        positions: ``(V, 3)`` stored bind vertices (``POSITION``, in the reference skin's bind space).
        weight_indices: ``(V, K)`` joint indices (skeleton order); weight_values: ``(V, K)`` weights summing to 1.
        inverse_bind: ``(J, 4, 4)`` the skin's inverse bind matrices (skeleton order).
        rest_globals: ``(J, 4, 4)`` the joints' rest globals (world: every node above the skeleton included).
        mesh_global: ``(4, 4)`` the (first) skinned mesh node's global transform.
    """
    p = np.asarray(positions, dtype=np.float64)
    ibm = np.asarray(inverse_bind, dtype=np.float64)
    g = np.asarray(rest_globals, dtype=np.float64)
    w_mesh = np.asarray(mesh_global, dtype=np.float64)
    n = np.linalg.inv(w_mesh) @ g @ ibm  # (J, 4, 4) rest skinning matrices
    ph = np.concatenate([p, np.ones((p.shape[0], 1))], axis=1)
    per_joint = np.einsum("vkab,vb->vka", n[weight_indices][..., :3, :], ph)  # (V, K, 3): N_k p_i
    rest = (weight_values[..., None] * per_joint).sum(1)  # (V, 3)
    diag = float(np.linalg.norm(rest.max(0) - rest.min(0))) if rest.size else 0.0
    spread = (weight_values * np.linalg.norm(per_joint - rest[:, None], axis=-1)).sum(1)
    bind_distance = float(np.linalg.norm(rest - p, axis=1).max(initial=0.0))
    spread_max = float(spread.max(initial=0.0))
    if bind_distance <= REST_TOLERANCE * max(diag, 1e-30):
        return Rebind(p, ibm, False, bind_distance, spread_max, diag)
    rebound = np.linalg.inv(g) @ w_mesh
    rebound[:, 3] = [0.0, 0.0, 0.0, 1.0]
    return Rebind(rest, rebound, True, bind_distance, spread_max, diag)
