"""Blender as a live source rig: ``deform(rotations)`` poses the armature and reads Blender's evaluated mesh.

The file, the object selection and the pose convention are those of :mod:`torchrig.io.blender` (a pose is the
local rotation of each joint relative to its parent, rest included, as a glTF node rotation; the rest TRS comes
from the bones' rest matrices). Every modifier and driver the file sets (Armature with Preserve Volume,
Corrective Smooth, driven shape keys, Lattice, Mesh Deform, Geometry Nodes, ...) is evaluated by Blender for
each pose; poses are looped inside one Blender session and read with ``foreach_get``. Blender computes in
float32; the vertices are returned in the deformer's dtype.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer
from torchrig.io.blender import BlenderError, BlenderRig, BlenderScene, read_blender
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh, SkinnedMeshError

__all__ = ["BlenderDeformer", "load_blender", "skinned_mesh_of"]


class BlenderDeformer(Deformer):
    """The rig in a Blender file, evaluated by Blender: ``BlenderDeformer(mesh, scene=..., name="")``.

    Args:
        mesh: the skinned mesh read from the file (:func:`skinned_mesh_of`): skeleton, bind vertices, faces,
            inverse bind matrices, the vertex groups' weights.
        scene: the :class:`~torchrig.io.blender.BlenderScene` that poses the armature and evaluates the meshes.
        name: what this rig is.
    """

    def __init__(self, mesh: SkinnedMesh, *, scene: BlenderScene, name: str = "") -> None:
        super().__init__(mesh, name=name)
        self.scene = scene

    def _deform(self, rotations: Tensor) -> Tensor:
        rest = self.skeleton.rest_rotations.detach().cpu().double().numpy()
        out = self.scene.evaluate(rotations.detach().cpu().double().numpy(), rest)
        return torch.from_numpy(out).to(dtype=rotations.dtype, device=rotations.device)


def skinned_mesh_of(rig: BlenderRig, dtype: torch.dtype = torch.float32) -> SkinnedMesh:
    """The :class:`~torchrig.skinned_mesh.SkinnedMesh` of what :func:`~torchrig.io.blender.read_blender` read."""

    def t(x) -> Tensor:
        return torch.as_tensor(x, dtype=dtype)

    skeleton = Skeleton(
        names=list(rig.names),
        parents=torch.tensor(rig.parents, dtype=torch.long),
        rest_translations=t(rig.rest_translations),
        rest_rotations=t(rig.rest_rotations),
        root_transform=t(rig.root_transform),
    )
    try:
        return SkinnedMesh(
            skeleton=skeleton,
            bind_vertices=t(rig.bind_vertices),
            faces=torch.as_tensor(rig.faces, dtype=torch.long),
            inverse_bind=t(rig.inverse_bind),
            mesh_transform=t(rig.mesh_transform),
            weight_indices=torch.as_tensor(rig.weight_indices, dtype=torch.long),
            weight_values=t(rig.weight_values),
        )
    except SkinnedMeshError as e:
        raise BlenderError(f"{rig.path}: {e}") from None


def load_blender(
    path: str | Path,
    *,
    armature: str | None = None,
    mesh: str | list[str] | None = None,
    fps: float | None = None,
    dtype: torch.dtype = torch.float32,
) -> BlenderDeformer:
    """Open a Blender file and build its live source rig, with the file's actions as ``animations``.

    Args:
        path: ``.blend`` (or ``.fbx`` / ``.glb`` / ``.gltf``, through Blender's importers).
        armature: the armature object (default: the only one); mesh: mesh object name(s) (default: every mesh
            with an Armature modifier on it); fps: clip sampling rate (default: the scene's, one pose a frame).
        dtype: floating dtype of the rig.

    Returns:
        A :class:`BlenderDeformer` deforming ``(Q, J, 4)`` rotations to ``(Q, V, 3)`` vertices in the first mesh
        object's space; ``meshes`` holds each mesh object's range, ``source_info`` what was converted.

    Raises:
        BlenderError: no Blender, an unreadable file, no armature, several without a choice, a modifier that
            changes the vertex count (:mod:`torchrig.io.blender`).
    """
    scene, rig = read_blender(path, armature=armature, mesh=mesh, fps=fps)
    name = Path(path).stem
    d = BlenderDeformer(skinned_mesh_of(rig, dtype), scene=scene, name=name)
    d.animations = {k: torch.as_tensor(v, dtype=dtype) for k, v in rig.animations.items()}
    d.clip_times = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in rig.clip_times.items()}
    d.meshes = list(rig.meshes)
    d.source_info = {"kind": "blender", "path": str(path), "armature": rig.armature, "objects": list(rig.objects)}
    return d
