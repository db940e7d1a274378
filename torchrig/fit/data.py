"""The SSDS fit's fixed data: validated inputs and what is precomputed once per fit.

Everything here is derived deterministically from ``(source, poses, vertices, dependency, lock)``,
so a resumed fit rebuilds it instead of checkpointing it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer, NotEvaluableError
from torchrig.errors import InputError
from torchrig.fit.quadratic import bone_gram, homogeneous, target_matrix, vertex_bone_correlation
from torchrig.fit.weld import WeldMap, weld
from torchrig.rig import ConvertedRig
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import sparse_to_dense
from torchrig.weights import bone_segments, mesh_edges, proximity_weights

__all__ = ["FitData", "fit_meshes", "prepare_data", "initial_weights"]


@dataclass
class FitData:
    """Inputs and per-fit precomputations (``Q`` poses, ``V`` *welded* vertices, ``J`` joints).

    Attributes:
        mesh: the welded :class:`~torchrig.skinned_mesh.SkinnedMesh` the fit runs on (``V`` unique bind
            vertices, faces remapped, no weights; :func:`weld_mesh`), on the fit's device and dtype; read-only
            shortcuts: skeleton, v ``(V, 3)``, faces ``(F, 3)``, ibm ``(J, 4, 4)``, mesh_transform ``(4, 4)``
            and mesh_inv.
        rig_mesh: the same on the source's vertex list (``V0`` vertices, no weights), which the fitted
            rig keeps (shortcuts rig_v ``(V0, 3)``, rig_faces ``(F0, 3)``); weld maps one to the other.
        poses ``(Q, J, 4)``.
        The rest is None for a fitter restored from a checkpoint without data:
        Y ``(V, 3Q)`` float64 targets (:func:`~torchrig.fit.quadratic.target_matrix`), c ``(V,)``
        ``sum_q |y_qi|^2``, vh ``(V, 4)``, edges ``(E, 2)``, G ``(Q, J, 4, 4)`` joint globals,
        M ``(Q, J, 4, 4)`` joint skinning matrices, S_joints ``(J, J, 4, 4)`` and T_joints
        ``(V, J, 4)`` the joints' Gram and correlations, diag the bbox diagonal, norm ``Q V d^2``,
        dependency ``(V, J)``, lock ``(V,)``, source_weights ``((V, Ks), (V, Ks))``.
    """

    Q: int
    V: int
    J: int
    device: torch.device
    dtype: torch.dtype
    mesh: SkinnedMesh
    rig_mesh: SkinnedMesh
    poses: Tensor
    weld: WeldMap
    Y: Tensor | None = None
    c: Tensor | None = None
    vh: Tensor | None = None
    edges: Tensor | None = None
    G: Tensor | None = None
    M: Tensor | None = None
    S_joints: Tensor | None = None
    T_joints: Tensor | None = None
    diag: float = 1.0
    norm: float = 1.0
    dependency: Tensor | None = None
    lock: Tensor | None = None
    source_weights: tuple[Tensor, Tensor] | None = None

    # --- the welded mesh's fields, read-only
    @property
    def skeleton(self) -> Skeleton:
        return self.mesh.skeleton

    @property
    def v(self) -> Tensor:
        return self.mesh.bind_vertices

    @property
    def faces(self) -> Tensor:
        return self.mesh.faces

    @property
    def ibm(self) -> Tensor:
        return self.mesh.inverse_bind

    @property
    def mesh_transform(self) -> Tensor:
        return self.mesh.mesh_transform

    @property
    def mesh_inv(self) -> Tensor:
        return self.mesh.mesh_inverse

    @property
    def rig_v(self) -> Tensor:
        return self.rig_mesh.bind_vertices

    @property
    def rig_faces(self) -> Tensor:
        return self.rig_mesh.faces


def fit_meshes(
    source: SkinnedMesh | Deformer | ConvertedRig, wm: WeldMap, device: torch.device, dtype: torch.dtype
) -> tuple[SkinnedMesh, SkinnedMesh]:
    """The fit's two meshes of ``source``'s mesh: welded by ``wm``, and on the source's vertex list.

    Neither has weights. Both are rebuilt on ``device`` in ``dtype`` from ``source``'s skeleton, bind
    vertices, faces, inverse binds and mesh transform (so ``mesh_inverse`` is inverted in ``dtype``, not cast).
    """
    rig_mesh = SkinnedMesh(
        skeleton=source.skeleton.to(dtype=dtype, device=device),
        bind_vertices=source.bind_vertices.to(device, dtype),
        faces=source.faces.to(device),
        inverse_bind=source.inverse_bind.to(device, dtype),
        mesh_transform=source.mesh_transform.to(device, dtype),
    )
    welded = replace(rig_mesh, bind_vertices=wm.reduce(rig_mesh.bind_vertices), faces=wm.remap_faces(rig_mesh.faces))
    return welded, rig_mesh


def prepare_data(
    source: Deformer,
    poses: Tensor,
    vertices: Tensor,
    dependency: Tensor | None = None,
    lock: Tensor | None = None,
    *,
    device: torch.device,
    dtype: torch.dtype,
    welding: bool = True,
) -> FitData:
    """Validate the fit's inputs and precompute what every round shares (see :class:`FitData`).

    The source is never asked to deform training poses: ``M_qj`` come from
    ``source.skin_transforms`` and the error unit from ``source.bbox_diagonal()`` (a baked rig
    answers from its stored rest mesh; a rig that cannot deform at all falls back to the bind
    mesh's diagonal).

    With ``welding`` (default), coincident vertices whose targets agree are fitted as one
    (:func:`torchrig.fit.weld.weld`); ``dependency`` and ``lock`` are given per source vertex.
    """
    J, V = source.num_joints, source.num_vertices
    source.mesh.check_samples(poses, vertices, where="SSDSFitter.fit: ")
    Q = poses.shape[0]
    p = poses.to(device, dtype)
    v_full = source.bind_vertices.to(device, dtype)
    try:
        diag = float(source.bbox_diagonal())
    except (NotEvaluableError, NotImplementedError):  # a rig that cannot deform: the bind mesh
        diag = float(torch.linalg.norm(v_full.max(0).values - v_full.min(0).values))
    diag = max(diag, 1e-12)
    if dependency is not None:
        dependency = torch.as_tensor(dependency).to(device, dtype)
        if tuple(dependency.shape) != (V, J):
            raise InputError(f"SSDSFitter.fit: dependency must be ({V}, {J}), got {tuple(dependency.shape)}")
    if lock is not None:
        lock = torch.as_tensor(lock, dtype=torch.bool, device=device)
        if tuple(lock.shape) != (V,):
            raise InputError(f"SSDSFitter.fit: lock must be ({V},), got {tuple(lock.shape)}")
    if welding:
        wm = weld(source.bind_vertices, vertices, lock, diag, context=f"SSDSFitter.fit ({source.name or 'source'})")
        wm = WeldMap(wm.unique.to(device), wm.inverse.to(device), wm.kept_apart)
    else:
        wm = WeldMap.identity_map(V, device)
    U = wm.num_welded
    mesh, rig_mesh = fit_meshes(source.mesh, wm, device, dtype)
    d = FitData(Q=Q, V=U, J=J, device=device, dtype=dtype, mesh=mesh, rig_mesh=rig_mesh, poses=p, weld=wm)
    # (V, 3Q) float64, the GEMM layout, of the representatives only
    d.Y = target_matrix(wm.reduce(vertices.to(device=device), dim=1).to(dtype))
    d.c = (d.Y**2).sum(1)  # c_i = sum_q |y_qi|^2
    d.vh = homogeneous(d.v)
    d.edges = mesh_edges(d.faces, U)
    d.G = d.skeleton.forward_kinematics(p)
    with torch.no_grad():  # M_qj from the source itself (its convention), then to the fit's device/dtype
        d.M = source.skin_transforms(poses.to(source.bind_vertices)).to(device, dtype)
    d.S_joints = bone_gram(d.M)
    d.T_joints = vertex_bone_correlation(d.Y, d.M)
    d.diag = diag
    d.norm = Q * U * d.diag**2
    if source.weight_indices is not None:
        d.source_weights = (
            wm.reduce(source.weight_indices.to(device)),
            wm.reduce(source.weight_values.to(device, dtype)),
        )
    if dependency is not None:
        d.dependency = wm.reduce(dependency)
    if lock is not None:
        d.lock = wm.reduce(lock)
    return d


def initial_weights(d: FitData, mode: str = "auto") -> tuple[Tensor, Tensor]:
    """Initial dense weights ``(V, J)`` (rows summing to 1) and the prior ``(V, J)`` ranking candidates.

    ``mode``: ``"source"`` (the source's skin weights), ``"dependency"`` (the dependency matrix,
    rows without any dependency fall back to proximity), ``"proximity"`` (``~ 1 / d^4`` to the bone
    segments), or ``"auto"``: the first of these that is available. The prior adds ``1e-3`` x
    proximity, so candidates beyond the initial support are the nearest bones.
    """
    heads, tails = bone_segments(d.ibm, d.skeleton.parents)
    prox = proximity_weights(d.v, heads, tails)
    if mode == "auto":
        mode = "source" if d.source_weights else ("dependency" if d.dependency is not None else "proximity")
    if mode == "source":
        if d.source_weights is None:
            raise InputError("SSDSConfig.init_weights='source' but the source rig has no skin weights")
        w = sparse_to_dense(*d.source_weights, d.J)
    elif mode == "dependency":
        if d.dependency is None:
            raise InputError("SSDSConfig.init_weights='dependency' but no dependency matrix was given")
        w = d.dependency.clamp(min=0)
        w = torch.where(w.sum(1, keepdim=True) > 0, w, prox)
    elif mode == "proximity":
        w = prox
    else:
        raise InputError(f"init_weights must be 'auto', 'source', 'dependency' or 'proximity', got {mode!r}")
    w = w / w.sum(1, keepdim=True).clamp(min=1e-30)
    return w, w + 1e-3 * prox
