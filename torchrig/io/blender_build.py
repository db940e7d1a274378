"""Build a rig in Blender from arrays and save it as a ``.blend``: the test rigs and the benchmark's Blender cases.

:func:`build_blend` makes one armature (bones from heads, tails and parents) and one mesh object with an
Armature modifier (optionally *Preserve Volume*, Blender's dual-quaternion skinning), vertex groups from dense
weights, optionally a Corrective Smooth modifier (Blender's Delta Mush) and a shape key driven by one bone's
rotation (a pose-space corrective), and actions from per-frame bone rotations. It needs Blender's Python module
(the extra ``torchrig[blender]``) and replaces the process's open Blender file.

The benchmark's Blender rigs (:data:`BENCH_RIGS`, :func:`build_bench_rig`; ``scripts/build_blender_rigs.py`` is
their command line): for each procedural character of :mod:`torchrig.demo_characters` (biped, quadruped),
``<c>_dqs`` (the Armature modifier with *Preserve Volume*: Blender's dual-quaternion skinning, the same rig as the
demo ``<c>_dqs``) and ``<c>_pv_cs`` (Preserve Volume + a Corrective Smooth modifier, Blender's Delta Mush,
:data:`SMOOTH` iterations), the characters' clips as actions; ``cesiumman_pv_cs``: CesiumMan
(``tests/assets/CesiumMan.glb``) imported by Blender's glTF importer, with Preserve Volume and Corrective Smooth
(*Pin Boundaries* on: the imported mesh is split at its seams, and unpinned boundary vertices would not keep their
rest positions at the rest pose, up to 0.93 % of the diagonal).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import torchrig
from torchrig.demo_characters import Body, biped_body, quadruped_body
from torchrig.io import blender as _blender
from torchrig.io.blender import BlenderError, import_bpy, quiet
from torchrig.rotations import quat_conjugate, quat_multiply

__all__ = [
    "DrivenShapeKey",
    "build_blend",
    "import_to_blend",
    "build_character",
    "build_bench_rig",
    "BENCH_RIGS",
    "CESIUMMAN",
    "SMOOTH",
]

#: CesiumMan's glTF in the checkout (the benchmark's Blender import of a real character)
CESIUMMAN = Path(torchrig.__file__).resolve().parent.parent / "tests" / "assets" / "CesiumMan.glb"
#: Corrective Smooth iterations of the benchmark's ``*_pv_cs`` rigs
SMOOTH = 10
_BODIES = {"biped": biped_body, "quadruped": quadruped_body}
#: the benchmark's Blender rigs, by name (:func:`build_bench_rig`)
BENCH_RIGS = (*[f"{c}_{v}" for c in _BODIES for v in ("dqs", "pv_cs")], "cesiumman_pv_cs")


@dataclass
class DrivenShapeKey:
    """A shape key whose value is ``max(0, angle) * gain``, ``angle`` the bone's local Euler rotation about
    ``axis`` (``"X"``, ``"Y"`` or ``"Z"``, radians); ``offsets (V, 3)`` its displacement at value 1 (mesh space)."""

    bone: str
    offsets: np.ndarray
    axis: str = "X"
    gain: float = 1.0
    name: str = "corrective"


def build_blend(
    path: str | Path,
    *,
    vertices: np.ndarray,
    faces: Sequence[Sequence[int]],
    bone_names: Sequence[str],
    heads: np.ndarray,
    tails: np.ndarray,
    parents: Sequence[int],
    weights: np.ndarray,
    preserve_volume: bool = False,
    corrective_smooth: int | None = None,
    shape_key: DrivenShapeKey | None = None,
    actions: dict[str, np.ndarray] | None = None,
    action_axes: str = "bone",
    name: str = "rig",
    fps: int = 24,
) -> Path:
    """Build the rig and save it to ``path`` (a ``.blend``); returns the path.

    Args:
        vertices: ``(V, 3)`` mesh vertices (world = mesh object space); faces: polygons (triangles or quads).
        bone_names, heads ``(J, 3)``, tails ``(J, 3)``, parents ``(J,)`` (-1 for a root): the armature's bones
            (a child whose head is its parent's tail is connected).
        weights: ``(V, J)`` dense vertex-group weights (zeros are left out of the groups).
        preserve_volume: the Armature modifier's *Preserve Volume* (dual quaternions).
        corrective_smooth: iterations of a Corrective Smooth modifier after the Armature one (None: none).
        shape_key: a shape key driven by a bone's rotation (:class:`DrivenShapeKey`), before the modifiers.
        actions: action name -> ``(T, J, 4)`` rotations (xyzw), one keyframe per frame from frame 1.
        action_axes: ``"bone"``: the rotations are pose-bone rotations (relative to each bone's rest, in the bone's
            frame); ``"armature"``: local rotations of a skeleton whose rest rotations are the identity (the demo
            characters), about the armature's axes; each becomes ``conj(b) * q * b`` with ``b`` the bone's rest
            rotation in armature space.
        name: the armature object's name (the mesh object is ``<name>_mesh``); fps: the scene's frame rate.
    """
    bpy = import_bpy()
    path = Path(path)
    V, J = len(vertices), len(bone_names)
    if weights.shape != (V, J):
        raise BlenderError(f"build_blend: weights: expected shape ({V}, {J}), got {tuple(weights.shape)}")
    with _blender._LOCK:
        _blender._OPEN["key"] = None  # the process's Blender file is replaced
        with quiet():
            bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        scene.render.fps = fps
        me = bpy.data.meshes.new(f"{name}_mesh")
        me.from_pydata([tuple(map(float, v)) for v in vertices], [], [tuple(map(int, f)) for f in faces])
        me.update()
        obj = bpy.data.objects.new(f"{name}_mesh", me)
        scene.collection.objects.link(obj)
        arm = bpy.data.armatures.new(name)
        ao = bpy.data.objects.new(name, arm)
        scene.collection.objects.link(ao)
        bpy.context.view_layer.objects.active = ao
        bpy.ops.object.mode_set(mode="EDIT")
        edit = []
        for j, bone in enumerate(bone_names):
            b = arm.edit_bones.new(bone)
            b.head, b.tail = tuple(map(float, heads[j])), tuple(map(float, tails[j]))
            if parents[j] >= 0:
                b.parent = edit[parents[j]]
                b.use_connect = bool(np.allclose(heads[j], tails[parents[j]], atol=1e-6))
            edit.append(b)
        bpy.ops.object.mode_set(mode="OBJECT")
        for j, bone in enumerate(bone_names):
            g = obj.vertex_groups.new(name=bone)
            for i in np.nonzero(weights[:, j] > 0)[0]:
                g.add([int(i)], float(weights[i, j]), "REPLACE")
        if shape_key is not None:
            _add_driven_key(obj, ao, shape_key)
        mod = obj.modifiers.new("Armature", "ARMATURE")
        mod.object = ao
        mod.use_deform_preserve_volume = preserve_volume
        if corrective_smooth is not None:
            cs = obj.modifiers.new("CorrectiveSmooth", "CORRECTIVE_SMOOTH")
            cs.iterations = int(corrective_smooth)
            cs.rest_source = "ORCO"
        for clip, rotations in (actions or {}).items():
            _add_action(ao, clip, np.asarray(rotations, dtype=np.float64), list(bone_names), action_axes)
        path.parent.mkdir(parents=True, exist_ok=True)
        with quiet():
            bpy.ops.wm.save_as_mainfile(filepath=str(path.resolve()))
    return path


def _add_driven_key(obj, armature, key: DrivenShapeKey) -> None:
    obj.shape_key_add(name="Basis")
    sk = obj.shape_key_add(name=key.name)
    co = np.zeros(len(sk.data) * 3, dtype=np.float32)
    sk.data.foreach_get("co", co)
    sk.data.foreach_set("co", (co.reshape(-1, 3) + np.asarray(key.offsets, dtype=np.float32)).ravel())
    sk.slider_min, sk.slider_max = 0.0, 10.0
    fc = sk.driver_add("value")
    drv = fc.driver
    drv.type = "SCRIPTED"
    var = drv.variables.new()
    var.name, var.type = "angle", "TRANSFORMS"
    t = var.targets[0]
    t.id, t.bone_target = armature, key.bone
    t.transform_type, t.transform_space = f"ROT_{key.axis.upper()}", "LOCAL_SPACE"
    drv.expression = f"max(0.0, angle) * {float(key.gain)!r}"  # a simple expression: no Python needed


def _add_action(armature, clip: str, rotations: np.ndarray, bones: list[str], axes: str) -> None:
    if axes not in ("bone", "armature"):
        raise BlenderError(f"build_blend: action_axes: expected 'bone' or 'armature', got {axes!r}")
    if axes == "armature":
        b = torch.tensor(
            [list(armature.data.bones[n].matrix_local.to_quaternion()) for n in bones], dtype=torch.float64
        )
        b = b[:, [1, 2, 3, 0]]  # wxyz -> xyzw
        q = torch.as_tensor(rotations, dtype=torch.float64)
        rotations = quat_multiply(quat_conjugate(b), quat_multiply(q, b)).numpy()
    anim = armature.animation_data or armature.animation_data_create()
    for f in range(rotations.shape[0]):
        for j, bone in enumerate(bones):
            pb = armature.pose.bones[bone]
            pb.rotation_mode = "QUATERNION"
            x, y, z, w = rotations[f, j]
            pb.rotation_quaternion = (w, x, y, z)
            pb.keyframe_insert("rotation_quaternion", frame=f + 1)
    anim.action.name = clip
    anim.action.use_fake_user = True
    anim.action = None
    for pb in armature.pose.bones:
        pb.rotation_quaternion = (1.0, 0.0, 0.0, 0.0)


def import_to_blend(
    src: str | Path,
    dst: str | Path,
    *,
    preserve_volume: bool = False,
    corrective_smooth: int | None = None,
    pin_boundary: bool = False,
) -> Path:
    """Import ``src`` (``.glb`` / ``.gltf`` / ``.fbx``) with Blender's importer and save it as the ``.blend``
    ``dst``; every Armature modifier gets *Preserve Volume* when asked, and each mesh it deforms a Corrective
    Smooth modifier of ``corrective_smooth`` iterations (None: none), with *Pin Boundaries* when
    ``pin_boundary`` (a mesh split at its UV seams, as glTF meshes are, has open boundaries whose vertices the
    modifier otherwise moves even at the rest pose)."""
    bpy = import_bpy()
    src, dst = Path(src), Path(dst)
    with _blender._LOCK:
        _blender._open(bpy, src)
        _blender._OPEN["key"] = None  # the scene is edited and saved elsewhere
        for obj in bpy.context.scene.objects:
            arm_mods = [m for m in obj.modifiers if m.type == "ARMATURE"]
            for m in arm_mods:
                m.use_deform_preserve_volume = preserve_volume
            if arm_mods and corrective_smooth is not None:
                cs = obj.modifiers.new("CorrectiveSmooth", "CORRECTIVE_SMOOTH")
                cs.iterations = int(corrective_smooth)
                cs.rest_source = "ORCO"
                cs.use_pin_boundary = pin_boundary
        dst.parent.mkdir(parents=True, exist_ok=True)
        with quiet():
            bpy.ops.wm.save_as_mainfile(filepath=str(dst.resolve()))
    return dst


def build_character(body: Body, path: str | Path, corrective_smooth: int | None, name: str | None = None) -> Path:
    """A demo character as a ``.blend``: bones from its joints (head = joint, tail = bone end), its weights as
    vertex groups, Preserve Volume, optional Corrective Smooth, its clips as actions (armature axes); the
    armature object is ``name`` (default: the file's stem)."""
    path = Path(path)
    V, J = body.vertices.shape[0], len(body.names)
    dense = np.zeros((V, J))
    np.put_along_axis(dense, body.weight_indices, body.weight_values, axis=1)
    return build_blend(
        path,
        vertices=body.vertices,
        faces=body.faces,
        bone_names=body.names,
        heads=body.positions,
        tails=body.ends,
        parents=body.parents,
        weights=dense,
        preserve_volume=True,
        corrective_smooth=corrective_smooth,
        actions={k: v.numpy() for k, v in body.clips.items()},
        action_axes="armature",
        name=name or path.stem,
    )


def build_bench_rig(name: str, path: str | Path, cesiumman: str | Path = CESIUMMAN) -> Path:
    """Build the benchmark rig ``name`` (one of :data:`BENCH_RIGS`) into the ``.blend`` ``path``; returns it.

    The file is written under a temporary name in ``path``'s folder and renamed into place, so a reader never
    sees half a file. ``cesiumman``: the glTF the ``cesiumman_pv_cs`` rig imports.

    Raises:
        BlenderError: an unknown rig name, no Blender, or a file Blender cannot import.
    """
    if name not in BENCH_RIGS:
        raise BlenderError(f"unknown Blender benchmark rig {name!r}; valid: {', '.join(BENCH_RIGS)}")
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.partial.blend")
    try:
        if name == "cesiumman_pv_cs":
            import_to_blend(cesiumman, tmp, preserve_volume=True, corrective_smooth=SMOOTH, pin_boundary=True)
        else:
            character, variant = name.split("_", 1)
            build_character(_BODIES[character](), tmp, SMOOTH if variant == "pv_cs" else None, name=path.stem)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
        tmp.with_name(tmp.name + "1").unlink(missing_ok=True)  # Blender's backup copy, if it made one
    return path
