"""Incremental helper insertion (Mukai 2018, section 4.3): where a new helper bone goes and how it starts.

After a round of the SSDS fit converges, the vertex with the largest error seeds a region (its
1-ring, grown ring by ring to a minimum size); per training pose, the closed-form similarity
(:func:`torchrig.fit.umeyama.similarity_transform`) mapping the region's bind vertices onto their
targets initialises the new helper's skinning matrix, which is converted to the helper's local
TRS relative to its parent joint.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrig.fit.umeyama import similarity_transform
from torchrig.rotations import matrix_to_trs, quat_identity

__all__ = ["grow_region", "region_parent", "helper_initialisation"]


def grow_region(
    seed: int,
    edges: Tensor,
    num_vertices: int,
    min_size: int,
    error: Tensor | None = None,
    error_ratio: float = 0.5,
    max_size: int | None = None,
) -> Tensor:
    """Vertex indices ``(N,)`` of ``seed``'s 1-ring, grown by whole rings around it.

    Rings are added while the region has fewer than ``min_size`` vertices, then, if per-vertex
    ``error (V,)`` is given, while the newest ring's mean error is at least ``error_ratio`` times
    the seed's (so the region covers the error blob whatever the mesh resolution). Growth also
    stops when the connected component is exhausted or the region would exceed ``max_size``
    (default: no limit).

    Args:
        seed: the seed vertex.
        edges: ``(E, 2)`` undirected mesh edges.
        num_vertices: ``V``.
    """
    if not 0 <= seed < num_vertices:
        raise ValueError(f"grow_region: seed {seed} not in [0, {num_vertices})")
    max_size = num_vertices if max_size is None else max(int(max_size), 1)
    inside = torch.zeros(num_vertices, dtype=torch.bool, device=edges.device)
    inside[seed] = True
    a, b = edges[:, 0], edges[:, 1]
    ring = 0
    while True:
        grow = inside.clone()
        grow[b[inside[a]]] = True
        grow[a[inside[b]]] = True
        new = grow & ~inside
        n_new = int(new.sum())
        if n_new == 0 or (ring >= 1 and int(grow.sum()) > max_size):
            break
        if ring >= 1 and int(inside.sum()) >= min_size:
            if error is None or float(error[new].mean()) < error_ratio * float(error[seed]):
                break
        inside = grow
        ring += 1
    return torch.nonzero(inside)[:, 0]


def region_parent(
    region: Tensor,
    num_joints: int,
    dependency: Tensor | None = None,
    weight_indices: Tensor | None = None,
    weight_values: Tensor | None = None,
    helper_parents: Tensor | None = None,
) -> int:
    """The joint the region depends on most: ``argmax_j sum_{i in region} dep_ij``.

    ``dep`` is the dependency matrix ``(V, J)`` when given, else the current sparse weights
    ``(V, K)`` over ``J + H`` bones with each helper's weight credited to its parent joint.
    """
    if dependency is not None:
        if dependency.dim() != 2 or dependency.shape[1] != num_joints:
            raise ValueError(f"region_parent: dependency must be (V, {num_joints}), got {tuple(dependency.shape)}")
        return int(dependency[region].sum(0).argmax())
    if weight_indices is None or weight_values is None:
        raise ValueError("region_parent: give a dependency matrix or the current weights")
    idx, w = weight_indices[region], weight_values[region]
    if helper_parents is not None and helper_parents.numel():
        hp = helper_parents.to(idx.device)
        idx = torch.where(idx >= num_joints, hp[(idx - num_joints).clamp(min=0, max=hp.numel() - 1)], idx)
    score = torch.zeros(num_joints, dtype=w.dtype, device=w.device).index_add_(0, idx.reshape(-1), w.reshape(-1))
    return int(score.argmax())


def helper_initialisation(
    region_vertices: Tensor,
    targets: Tensor,
    parent: int,
    joint_globals: Tensor,
    inverse_bind: Tensor,
    mesh_transform: Tensor,
    rigid: bool = False,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Rest translation and per-pose local TRS of a helper fitted to a region.

    Per pose ``q``, ``X_q = [s R | t]`` is the similarity (rigid if ``rigid``) with
    ``X_q v_i ~= y_qi`` over the region. The helper has rest TRS ``R0 = T(c_p)``, ``c_p`` the
    region's bind centroid in the parent's frame (``IBM_p c``), so ``IBM_h = inv(R0) IBM_p``;
    its skinning matrix ``inv(mesh) G_qp L_q IBM_h = X_q`` gives the local transform
    ``L_q = inv(G_qp) mesh X_q inv(IBM_p) R0``, split into TRS.

    Args:
        region_vertices: ``(N, 3)`` the region's bind vertices.
        targets: ``(Q, N, 3)`` their targets.
        parent: parent joint index.
        joint_globals: ``(Q, J, 4, 4)``.
        inverse_bind: ``(J, 4, 4)``.
        mesh_transform: ``(4, 4)`` global of the skinned mesh node.
        rigid: fit a rigid transform (scale 1).

    Returns:
        ``rest_translation (3,)``, ``t (Q, 3)``, ``q (Q, 4)``, ``s (Q, 3)``.
    """
    dt = region_vertices.dtype
    src = region_vertices.to(torch.float64)
    dst = targets.to(torch.float64)
    scale, R, t = similarity_transform(src[None], dst, with_scale=not rigid)
    Q = dst.shape[0]
    X = torch.eye(4, dtype=torch.float64, device=src.device).repeat(Q, 1, 1)
    X[:, :3, :3] = scale[:, None, None] * R
    X[:, :3, 3] = t
    ibm_p = inverse_bind[parent].to(torch.float64)
    centroid = torch.cat([src.mean(0), torch.ones(1, dtype=torch.float64, device=src.device)])
    c_p = (ibm_p @ centroid)[:3]
    R0 = torch.eye(4, dtype=torch.float64, device=src.device)
    R0[:3, 3] = c_p
    G = joint_globals[:, parent].to(torch.float64)
    L = torch.linalg.inv(G) @ mesh_transform.to(torch.float64) @ X @ torch.linalg.inv(ibm_p) @ R0
    lt, lq, ls = matrix_to_trs(L)
    if rigid:
        ls = torch.ones_like(ls)
    lq = torch.where(torch.isfinite(lq).all(-1, keepdim=True), lq, quat_identity(Q, dtype=lq.dtype, device=lq.device))
    return c_p.to(dt), lt.to(dt), lq.to(dt), ls.clamp(min=1e-6).to(dt)
