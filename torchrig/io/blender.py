"""Read a rig from Blender (``.blend``, or ``.fbx`` / ``.glb`` / ``.gltf`` through Blender's importers) and
evaluate it: the source rig is Blender itself, every modifier and driver as the file sets them.

Needs Blender's Python module (``pip install 'torchrig[blender]'``: ``bpy==5.0.1``, Python 3.11, no display).
bpy is imported when a file is opened, never at module import.

**What is read** (:func:`read_blender`):

- *Objects*: the armature ``armature`` names (default: the only armature object of the scene; several without
  a choice are refused) and the mesh objects ``mesh`` names (one name or a list; default: every mesh object of
  the scene with an Armature modifier on that armature, in name order). Their vertices are concatenated in
  that order, each mesh object's vertices in Blender's order, into the first mesh object's space; each keeps
  its range (:class:`~torchrig.contract.MeshPart`).
- *Skeleton*: every bone of the armature in Blender's bone order (depth first from each root: parents before
  children). Names are the bone names.
- *Convention*: a pose is the local rotation of each joint relative to its parent, as a glTF node rotation
  (docs/design.md section 2). A bone's rest TRS is its rest matrix relative to its parent's,
  ``inv(parent.matrix_local) @ bone.matrix_local`` (armature space, bone frame: +Y along the bone; a root's is
  relative to the armature object, whose ``matrix_world`` is the skeleton's ``root_transform``). A pose
  bone's local rotation ``q_basis`` (``matrix_basis``, relative to its rest) is the torchrig rotation
  ``q = q_rest * q_basis``; evaluating a torchrig pose writes ``q_basis = conj(q_rest) * q`` (xyzw here,
  wxyz in Blender), with pose location 0 and scale 1.
- *Binding*: ``mesh_transform`` = the first mesh object's ``matrix_world``; inverse bind matrix
  ``IBM_j = inv(armature.matrix_world @ bone_j.matrix_local) @ mesh_transform``, which is what Blender's
  Armature modifier does: a bone's rest frame is its bind frame.
- *Weights*: vertex groups named after deforming bones (``use_deform``), normalised per vertex as the
  Armature modifier does; a vertex in none of them gets the root joint (a warning counts them). They are the
  fit's starting weights and the weights of torchrig's own LBS/DQS on the asset.
- *Faces*: each mesh's ``loop_triangles`` (its polygons triangulated), in polygon order.
- *Clips*: every action that animates the armature's pose bones, sampled at each frame of its frame range
  (scene fps) by Blender itself (any rotation mode, constraints left out); a pose bone's rotation read from
  ``matrix_basis``. Bone location and scale channels are dropped with a warning when they move.

**Evaluation** (:class:`BlenderScene`): the pose of each bone is written, the depsgraph updated, and every
mesh object's evaluated mesh read with ``foreach_get``, poses looped inside the one Blender session. The
armature's own animation (action, NLA) is switched off while evaluating so it does not overwrite the pose;
drivers, shape keys and every modifier stay. A modifier stack that changes a mesh's vertex count is refused.

Files are opened with Python auto-run off (``use_scripts=False``): the file's registered scripts never run
(a warning says so when it has some); driver expressions run in Blender's own restricted namespace.
Blender holds one open file per process; a :class:`BlenderScene` reopens its file when another was opened
since, and evaluations are serialised by a lock. Anything that cannot be a source raises
:class:`BlenderError` naming the file and the problem, never a Blender traceback.
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from torchrig.contract import MeshPart
from torchrig.errors import TorchrigError
from torchrig.io._blender_data import animates_bones, matrix, orthonormal, qconj, qmul, quat_of, vertex_weights

__all__ = ["BlenderError", "BlenderScene", "BlenderRig", "read_blender", "import_bpy", "SUFFIXES"]

log = logging.getLogger("torchrig")

#: file suffixes Blender opens (``.blend``) or imports
SUFFIXES = (".blend", ".fbx", ".glb", ".gltf")
_LOCK = threading.RLock()
_OPEN: dict[str, Any] = {"key": None}  # which file the process's Blender holds now


class BlenderError(TorchrigError, ValueError):
    """A Blender file that cannot be a source rig (or no Blender): the message names the file and the problem."""


@contextmanager
def quiet() -> Iterator[None]:
    """Blender's own console output (file loading, importer chatter, its start-up notes) kept off the console:
    file descriptors 1 and 2 go to a temporary file for the block (errors are reported as :class:`BlenderError`)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with tempfile.TemporaryFile() as sink:
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)


def import_bpy():
    """Blender's Python module, or a :class:`BlenderError` saying how to install it."""
    try:
        with quiet():
            import bpy  # lazy: bpy, an optional extra (torchrig[blender]) that takes a second to start
    except ImportError as e:
        raise BlenderError(
            f"source.kind=blender needs Blender's Python module, which is not importable here ({e}); "
            "install it with: pip install 'torchrig[blender]' (bpy==5.0.1, Python 3.11)"
        ) from None
    return bpy


def _open(bpy, path: Path) -> None:
    """Make ``path`` Blender's open file (a .blend opened, another format imported into an empty scene)."""
    key = (str(path.resolve()), path.stat().st_mtime_ns)
    if _OPEN["key"] == key:
        return
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise BlenderError(f"{path}: expected a {', '.join(SUFFIXES)} file, got suffix {suffix!r}")
    _OPEN["key"] = None
    try:
        with quiet():
            if suffix == ".blend":  # never the file's own scripts (docs/security.md)
                bpy.ops.wm.open_mainfile(filepath=str(path), load_ui=False, use_scripts=False)
            else:
                bpy.ops.wm.read_factory_settings(use_empty=True)
                importer = bpy.ops.import_scene.fbx if suffix == ".fbx" else bpy.ops.import_scene.gltf
                importer(filepath=str(path))
    except (RuntimeError, TypeError, ValueError) as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise BlenderError(f"{path}: Blender cannot read this file ({first})") from None
    _OPEN["key"] = key
    if bpy.app.autoexec_fail:
        warnings.warn(
            f"{path}: the file's Python scripts were not run (torchrig opens files with auto-run off); a rig that "
            "needs them (a registered rig script, a driver function it defines) evaluates without them",
            stacklevel=4,
        )


@dataclass
class BlenderRig:
    """What :func:`read_blender` reads (float64 numpy arrays; shapes as in :class:`~torchrig.skinned_mesh.SkinnedMesh`).

    Attributes:
        path: the file; armature: the armature object's name; objects: the mesh objects' names, in order.
        names, parents ``(J,)``, rest_translations ``(J, 3)``, rest_rotations ``(J, 4)`` xyzw, root_transform
        ``(4, 4)``: the skeleton (bones). bind_vertices ``(V, 3)``, faces ``(F, 3)``, inverse_bind ``(J, 4, 4)``,
        mesh_transform ``(4, 4)``, weight_indices / weight_values ``(V, K)``: the binding.
        animations: clip name -> ``(T, J, 4)`` local rotations; clip_times: clip name -> ``(T,)`` seconds.
        meshes: each mesh object's range (:class:`~torchrig.contract.MeshPart`).
    """

    path: Path
    armature: str
    objects: list[str]
    names: list[str]
    parents: list[int]
    rest_translations: np.ndarray
    rest_rotations: np.ndarray
    root_transform: np.ndarray
    bind_vertices: np.ndarray
    faces: np.ndarray
    inverse_bind: np.ndarray
    mesh_transform: np.ndarray
    weight_indices: np.ndarray
    weight_values: np.ndarray
    animations: dict[str, np.ndarray] = field(default_factory=dict)
    clip_times: dict[str, np.ndarray] = field(default_factory=dict)
    meshes: list[MeshPart] = field(default_factory=list)


class BlenderScene:
    """A rig in Blender's open file: the armature and mesh objects by name, posed and evaluated on demand.

    Args:
        path: the file (``.blend``, ``.fbx``, ``.glb``, ``.gltf``).
        armature: the armature object's name (None: the only one).
        mesh: mesh object name(s) (None: every mesh deformed by the armature).

    Raises:
        BlenderError: no Blender, an unreadable file, no armature, several without a choice, an unknown name,
            no mesh, or a modifier stack that changes a mesh's vertex count.
    """

    def __init__(self, path: str | Path, armature: str | None = None, mesh: str | list[str] | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise BlenderError(f"source.path: file not found: {self.path}")
        import_bpy()  # a clear error now when bpy is missing
        with _LOCK:
            _open(self.bpy, self.path)
            self.armature, self.objects = self._select(armature, mesh)
            self.bones = [b.name for b in self._topological_bones()]
            self.vertex_counts = [len(self.bpy.data.objects[n].data.vertices) for n in self.objects]
            self._check_bones()

    # --- selection ----------------------------------------------------------------------------------
    def _select(self, armature: str | None, mesh: str | list[str] | None) -> tuple[str, list[str]]:
        objs = list(self.bpy.context.scene.objects)
        arms = sorted(o.name for o in objs if o.type == "ARMATURE")
        if armature is not None:
            if armature not in arms:
                raise BlenderError(f"{self.path}: source.armature: no armature object {armature!r}; armatures: {arms}")
        elif not arms:
            raise BlenderError(f"{self.path}: no armature object in the scene: a source rig needs a skeleton")
        elif len(arms) > 1:
            raise BlenderError(f"{self.path}: several armature objects {arms}: choose one with source.armature=NAME")
        else:
            armature = arms[0]
        meshes = sorted(o.name for o in objs if o.type == "MESH")
        if mesh is None:
            chosen = [n for n in meshes if self._deformed_by(self.bpy.data.objects[n], armature)]
            if not chosen:
                raise BlenderError(
                    f"{self.path}: no mesh object has an Armature modifier on {armature!r}; meshes: {meshes}"
                )
        else:
            chosen = [mesh] if isinstance(mesh, str) else list(mesh)
            unknown = [n for n in chosen if n not in meshes]
            if unknown:
                raise BlenderError(f"{self.path}: source.mesh: no mesh object {unknown}; mesh objects: {meshes}")
            if len(set(chosen)) != len(chosen):
                raise BlenderError(f"{self.path}: source.mesh names an object twice: {chosen}")
        return armature, chosen

    @staticmethod
    def _deformed_by(obj, armature: str) -> bool:
        return any(m.type == "ARMATURE" and m.object is not None and m.object.name == armature for m in obj.modifiers)

    @property
    def bpy(self):
        """Blender's module (not kept on the object, which stays picklable: names and counts only)."""
        return import_bpy()

    def _arm(self):
        return self.bpy.data.objects[self.armature]

    def _topological_bones(self) -> list:
        out, seen = [], set()
        pending = list(self._arm().data.bones)
        while pending:
            rest = []
            for b in pending:
                if b.parent is None or b.parent.name in seen:
                    out.append(b)
                    seen.add(b.name)
                else:
                    rest.append(b)
            pending = rest
        return out

    def _check_bones(self) -> None:
        arm = self._arm()
        for b in arm.data.bones:
            if b.parent is not None and not b.use_inherit_rotation:
                raise BlenderError(
                    f"{self.path}: bone {b.name!r} of {self.armature!r} has Inherit Rotation off: a pose is local "
                    "rotations relative to the parent, so every bone must inherit its parent's rotation"
                )
        constrained = [pb.name for pb in arm.pose.bones if len(pb.constraints)]
        if constrained:
            warnings.warn(
                f"{self.path}: bones {constrained} have constraints: torchrig sets local rotations, Blender applies "
                "the constraints on top (the fit sees their effect only through the mesh)",
                stacklevel=3,
            )

    def ensure_open(self) -> None:
        """Reopen the file when another one was opened in this process since (caller holds the lock)."""
        _open(self.bpy, self.path)

    # --- the rig's data -----------------------------------------------------------------------------
    def read(self, fps: float | None = None) -> BlenderRig:
        """The skeleton, binding, weights, faces and clips (module docstring)."""
        with _LOCK:
            self.ensure_open()
            return self._read(fps)

    def _read(self, fps: float | None) -> BlenderRig:
        bpy, arm = self.bpy, self._arm()
        bones = [arm.data.bones[n] for n in self.bones]
        index = {n: j for j, n in enumerate(self.bones)}
        parents = [-1 if b.parent is None else index[b.parent.name] for b in bones]
        local = [matrix(b.matrix_local) for b in bones]  # armature space
        rel = [loc if p < 0 else np.linalg.inv(local[p]) @ loc for loc, p in zip(local, parents, strict=True)]
        rest_t = np.stack([r[:3, 3] for r in rel])
        rest_q = np.stack([quat_of(orthonormal(r[:3, :3])) for r in rel])
        arm_world = matrix(arm.matrix_world)
        first = bpy.data.objects[self.objects[0]]
        mesh_world = matrix(first.matrix_world)
        to_first = np.linalg.inv(mesh_world)
        ibm = np.stack([np.linalg.inv(arm_world @ loc) @ mesh_world for loc in local])
        deforming = {b.name for b in bones if b.use_deform}

        pos, fcs, wjs, wvs, parts = [], [], [], [], []
        v0 = f0 = 0
        for name in self.objects:
            obj = bpy.data.objects[name]
            me = obj.data
            V = len(me.vertices)
            co = np.zeros(V * 3, dtype=np.float32)
            me.vertices.foreach_get("co", co)
            m = to_first @ matrix(obj.matrix_world)
            co = co.reshape(V, 3).astype(np.float64) @ m[:3, :3].T + m[:3, 3]
            me.calc_loop_triangles()
            tri = np.zeros(len(me.loop_triangles) * 3, dtype=np.int32)
            me.loop_triangles.foreach_get("vertices", tri)
            tri = tri.reshape(-1, 3).astype(np.int64)
            groups = {g.index: index[g.name] for g in obj.vertex_groups if g.name in deforming}
            wj, wv = vertex_weights(me, groups, self.path, name)
            parts.append(MeshPart(name, me.name, v0, V, f0, tri.shape[0], [(V, tri.shape[0])],
                                  matrix(obj.matrix_world).tolist(), -1))  # fmt: skip
            pos.append(co)
            fcs.append(tri + v0)
            wjs.append(wj)
            wvs.append(wv)
            v0, f0 = v0 + V, f0 + tri.shape[0]
        K = max(w.shape[1] for w in wjs)
        wj = np.concatenate([np.pad(w, ((0, 0), (0, K - w.shape[1]))) for w in wjs])
        wv = np.concatenate([np.pad(w, ((0, 0), (0, K - w.shape[1]))) for w in wvs])
        animations, times = self._clips(rest_q, fps)
        return BlenderRig(
            path=self.path, armature=self.armature, objects=list(self.objects), names=list(self.bones),
            parents=parents, rest_translations=rest_t, rest_rotations=rest_q, root_transform=arm_world,
            bind_vertices=np.concatenate(pos), faces=np.concatenate(fcs), inverse_bind=ibm, mesh_transform=mesh_world,
            weight_indices=wj, weight_values=wv, animations=animations, clip_times=times, meshes=parts,
        )  # fmt: skip

    def _clips(self, rest_q: np.ndarray, fps: float | None) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        bpy, arm, scene = self.bpy, self._arm(), self.bpy.context.scene
        names = set(self.bones)
        actions = [a for a in bpy.data.actions if animates_bones(a, names)]
        if not actions:
            return {}, {}
        rate = float(fps) if fps else scene.render.fps / scene.render.fps_base
        anim = arm.animation_data or arm.animation_data_create()
        saved = (anim.action, scene.frame_current)
        clips, times = {}, {}
        moved: set[str] = set()
        try:
            for action in actions:
                anim.action = action
                _assign_slot(anim, action)
                f0, f1 = (int(round(x)) for x in action.frame_range)
                frames = list(range(f0, max(f0, f1) + 1))
                basis = np.zeros((len(frames), len(self.bones), 4, 4))
                for t, frame in enumerate(frames):
                    scene.frame_set(frame)
                    ev = arm.evaluated_get(bpy.context.evaluated_depsgraph_get())
                    basis[t] = [matrix(ev.pose.bones[n].matrix_basis) for n in self.bones]
                scale = np.linalg.norm(basis[..., :3, :3], axis=-2)  # (T, J, 3) column norms
                off = (np.abs(basis[..., :3, 3]).max(-1) > 1e-6) | (np.abs(scale - 1).max(-1) > 1e-5)
                moved.update(self.bones[j] for j in np.nonzero(off.any(0))[0])
                out = qmul(rest_q[None], quat_of(basis[..., :3, :3] / scale[..., None, :]))
                clips[action.name] = out
                times[action.name] = (np.array(frames, dtype=np.float64) - f0) / rate
        finally:
            anim.action, frame = saved
            scene.frame_set(frame)
        if moved:
            warnings.warn(
                f"{self.path}: the clips move bones {sorted(moved)} by location or scale; only their rotations are "
                "kept (a pose is local rotations)",
                stacklevel=4,
            )
        return clips, times

    # --- evaluation ---------------------------------------------------------------------------------
    def evaluate(self, rotations: np.ndarray, rest_rotations: np.ndarray) -> np.ndarray:
        """Blender's deformed vertices ``(Q, V, 3)`` (float32, the first mesh object's space) for torchrig
        rotations ``(Q, J, 4)`` xyzw (local, rest included; ``rest_rotations (J, 4)``)."""
        basis = qmul(qconj(rest_rotations)[None], np.asarray(rotations, dtype=np.float64))
        basis = basis / np.linalg.norm(basis, axis=-1, keepdims=True)
        with _LOCK:
            self.ensure_open()
            return self._evaluate(basis)

    def _evaluate(self, basis: np.ndarray) -> np.ndarray:
        bpy, arm = self.bpy, self._arm()
        objs = [bpy.data.objects[n] for n in self.objects]
        first_inv = np.linalg.inv(matrix(objs[0].matrix_world))  # the rig's space: the first mesh object's, at rest
        pbs = [arm.pose.bones[n] for n in self.bones]
        anim = arm.animation_data
        saved = (anim.action, anim.use_nla) if anim is not None else None
        saved_pose = [(pb.rotation_mode, tuple(pb.rotation_quaternion), tuple(pb.location), tuple(pb.scale))
                      for pb in pbs]  # fmt: skip
        pose_position = arm.data.pose_position
        Q, V = basis.shape[0], sum(self.vertex_counts)
        out = np.zeros((Q, V, 3), dtype=np.float32)
        try:
            if anim is not None:
                anim.action, anim.use_nla = None, False
            arm.data.pose_position = "POSE"
            for pb in pbs:
                pb.rotation_mode, pb.location, pb.scale = "QUATERNION", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
            depsgraph = bpy.context.evaluated_depsgraph_get()
            for q in range(Q):
                for pb, (x, y, z, w) in zip(pbs, basis[q], strict=True):
                    pb.rotation_quaternion = (w, x, y, z)
                depsgraph.update()
                v0 = 0
                for obj, n in zip(objs, self.vertex_counts, strict=True):
                    ev = obj.evaluated_get(depsgraph)
                    m = first_inv @ matrix(ev.matrix_world)  # the evaluated object's: a mesh may hang from a bone
                    me = ev.to_mesh()
                    try:
                        if len(me.vertices) != n:
                            raise BlenderError(self._count_message(obj, n, len(me.vertices)))
                        buf = np.zeros(n * 3, dtype=np.float32)
                        me.vertices.foreach_get("co", buf)
                    finally:
                        ev.to_mesh_clear()
                    v = buf.reshape(n, 3)
                    out[q, v0 : v0 + n] = v @ m[:3, :3].T.astype(np.float32) + m[:3, 3].astype(np.float32)
                    v0 += n
        finally:
            for pb, (mode, rot, loc, scale) in zip(pbs, saved_pose, strict=True):
                pb.rotation_quaternion, pb.location, pb.scale, pb.rotation_mode = rot, loc, scale, mode
            if saved is not None:
                anim.action, anim.use_nla = saved
            arm.data.pose_position = pose_position
        return out

    def _count_message(self, obj, expected: int, got: int) -> str:
        mods = [f"{m.name} ({m.type})" for m in obj.modifiers]
        return (
            f"{self.path}: mesh object {obj.name!r}: its modifiers {mods} change the vertex count (expected the "
            f"mesh's {expected} vertices, Blender evaluates {got}); a source rig must keep the vertices: remove or "
            "apply the modifier that adds or removes vertices (Subdivision, Remesh, Decimate, Mirror, ...)"
        )

    def check_vertex_counts(self) -> None:
        """Evaluate the rest pose once: a modifier that changes a mesh's vertex count is refused here."""
        rest = np.tile(np.array([0.0, 0.0, 0.0, 1.0]), (1, len(self.bones), 1))
        with _LOCK:
            self.ensure_open()
            self._evaluate(rest)


def _assign_slot(anim, action) -> None:
    """Blender 4.4+ actions hold slots, one per animated object: when assigning ``action`` picked none (its slot
    was made for an object of another name), take its first object slot, so the clip moves this armature."""
    if getattr(anim, "action_slot", True) is not None:
        return  # a slot was assigned, or the API has no slots
    slots = [s for s in getattr(action, "slots", []) if getattr(s, "target_id_type", "OBJECT") == "OBJECT"]
    if slots:
        anim.action_slot = slots[0]


def read_blender(
    path: str | Path, armature: str | None = None, mesh: str | list[str] | None = None, fps: float | None = None
) -> tuple[BlenderScene, BlenderRig]:
    """Open ``path`` in Blender and read its rig: ``(scene to evaluate, what was read)`` (module docstring).

    Raises:
        BlenderError: see :class:`BlenderScene`; also a modifier that changes the vertex count (found by
            evaluating the rest pose once).
    """
    scene = BlenderScene(path, armature=armature, mesh=mesh)
    rig = scene.read(fps)
    scene.check_vertex_counts()
    return scene, rig
