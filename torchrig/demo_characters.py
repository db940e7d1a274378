"""Character-like demo rigs: a biped (24 joints) and a quadruped (26 joints), built in code (no files).

=================  ======================================================  ========  ======
builder            body                                                    vertices  joints
=================  ======================================================  ========  ======
``biped``          pelvis, 3-bone spine, neck, head, 2-bone tail, clavicle   7398      24
                   / upper arm / forearm / hand, thigh / calf / foot / ball
``quadruped``      pelvis, 3-bone spine, 2-bone neck, head, 3-bone tail,     6356      26
                   4 legs of 4 bones (upper, lower, wrist/hock, toes)
=================  ======================================================  ========  ======

The skin is one closed, welded 2-manifold (genus 0): the zero set of a smooth union of tapered
capsules and ellipsoids along the bones, meshed by :func:`torchrig.demo_sdf.marching_tetrahedra`.
Weights are the distance-to-bone softmax of :func:`torchrig.demo_meshes.segment_weights` (3-4
influences across the joints, one far from them, at most 4, summing to one). Joint limits are per
joint (swing cone + twist, degrees): knees and elbows bend far with little twist, the spine moves
a little per bone, shoulders and hips a lot. Two animation clips per character (a walk cycle and a
second motion) are stored in ``Deformer.animations``; every clip pose lies inside the limits.

:func:`character` wraps a body as a DQS (:class:`DQSDeformer`) or Delta Mush
(:class:`DeltaMushDeformer`) source rig. Units are metres, +y up, +z forward, bind pose = rest pose
(T-pose for the biped). Deterministic; built in float64, converted to ``dtype``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial

import numpy as np
import torch

from torchrig.deformers.base import Deformer
from torchrig.deformers.delta_mush import DeltaMushDeformer
from torchrig.deformers.skinned import DQSDeformer
from torchrig.demo_meshes import segment_weights
from torchrig.demo_sdf import marching_tetrahedra, sdf_capsule, sdf_ellipsoid, smooth_union
from torchrig.errors import InputError
from torchrig.rotations import axis_angle_to_quat, quat_multiply
from torchrig.skeleton import JointLimits, Skeleton
from torchrig.skinned_mesh import SkinnedMesh

__all__ = ["Body", "biped_body", "quadruped_body", "character", "CHARACTER_DEFORMERS"]

F64 = torch.float64
#: deformer kind -> class
CHARACTER_DEFORMERS = {"dqs": DQSDeformer, "delta_mush": DeltaMushDeformer}


@dataclass
class Body:
    """A character's rest data (numpy, float64).

    Attributes:
        names, parents: ``J`` joints in topological order.
        positions: ``(J, 3)`` world joint positions at rest (identity rest rotations).
        ends: ``(J, 3)`` where each joint's bone segment ends (its first child, or a tip for leaves).
        limits: joint -> ``(swing cone half-angle, twist min, twist max)`` in degrees.
        vertices, faces: the closed skin ``(V, 3)``, ``(F, 3)``.
        weight_indices, weight_values: ``(V, K)`` skin weights (``K <= 4``).
        clips: clip name -> ``(T, J, 4)`` local rotations (xyzw).
    """

    names: list[str]
    parents: list[int]
    positions: np.ndarray
    ends: np.ndarray
    limits: dict[str, tuple[float, float, float]]
    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.int64))
    weight_indices: np.ndarray | None = None
    weight_values: np.ndarray | None = None
    clips: dict[str, torch.Tensor] = field(default_factory=dict)

    def skeleton(self) -> Skeleton:
        """The :class:`Skeleton` with identity rest rotations and the body's limits."""
        pos = torch.as_tensor(self.positions, dtype=F64)
        par = torch.tensor(self.parents)
        t = pos - torch.where(par[:, None] >= 0, pos[par.clamp(min=0)], torch.zeros_like(pos))
        sk = Skeleton(list(self.names), self.parents, t, torch.tensor([[0.0, 0, 0, 1]] * len(self.names), dtype=F64))
        deg = torch.tensor([self.limits[n] for n in self.names], dtype=F64) * (math.pi / 180)
        sk.limits = JointLimits(sk.limits.twist_axis, deg[:, 0], deg[:, 1], deg[:, 2])
        return sk


class _Builder:
    """Collects joints (name, parent, position, bone end, limits) and body primitives."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.parents: list[int] = []
        self.pos: list[np.ndarray] = []
        self.ends: list[np.ndarray | None] = []
        self.limits: dict[str, tuple[float, float, float]] = {}
        self.prims: list[tuple] = []
        self.weight_starts: dict[str, np.ndarray] = {}

    def joint(self, name: str, parent: str | None, pos, limits: tuple[float, float, float]) -> None:
        p = -1 if parent is None else self.names.index(parent)
        self.names.append(name)
        self.parents.append(p)
        self.pos.append(np.asarray(pos, float))
        self.ends.append(None)
        self.limits[name] = limits
        if p >= 0 and self.ends[p] is None:  # the first child ends the parent's bone
            self.ends[p] = self.pos[-1]

    def tip(self, name: str, end) -> None:
        self.ends[self.names.index(name)] = np.asarray(end, float)

    def chain(self, parent: str | None, joints: list[tuple[str, list, tuple[float, float, float]]], tip=None) -> None:
        """``joints`` ``(name, position, limits)`` each the child of the one before (the first of ``parent``),
        the last bone ending at ``tip``."""
        for name, pos, limits in joints:
            self.joint(name, parent, pos, limits)
            parent = name
        if tip is not None:
            self.tip(parent, tip)

    def weight_start(self, name: str, start) -> None:
        """Start the bone's skinning segment at ``start`` instead of the joint (e.g. the pelvis down to the crotch)."""
        self.weight_starts[name] = np.asarray(start, float)

    def capsule(self, a, b, ra: float, rb: float) -> None:
        self.prims.append(("capsule", np.asarray(a, float), np.asarray(b, float), ra, rb))

    def ellipsoid(self, centre, radii) -> None:
        self.prims.append(("ellipsoid", np.asarray(centre, float), np.asarray(radii, float)))

    def field(self, p: np.ndarray, blend: float) -> np.ndarray:
        fields = [sdf_capsule(p, *a) if kind == "capsule" else sdf_ellipsoid(p, *a) for kind, *a in self.prims]
        return smooth_union(fields, blend)

    def body(self, h: float, blend: float, sigma: float) -> Body:
        """Mesh the union at grid spacing ``h``, weights with softmax width ``sigma``."""
        pts = np.stack([pt for _, *a in self.prims for pt in a[:2] if np.ndim(pt) == 1 and len(pt) == 3])
        lo, hi = pts.min(0) - 0.2, pts.max(0) + 0.2
        axes = [np.arange(lo[i], hi[i] + h, h) for i in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
        values = self.field(grid.reshape(-1, 3), blend).reshape(grid.shape[:3])
        v, f = marching_tetrahedra(values, grid[0, 0, 0], h)
        pos = np.stack(self.pos)
        ends = np.stack([e if e is not None else p for e, p in zip(self.ends, self.pos, strict=True)])
        starts = np.stack([self.weight_starts.get(n, p) for n, p in zip(self.names, self.pos, strict=True)])
        idx, val = segment_weights(v, starts, ends, sigma=sigma, cutoff=5e-3)
        return Body(list(self.names), list(self.parents), pos, ends, dict(self.limits), v, f, idx, val)


def _mirror(x: float, side: str) -> float:
    return x if side == "l" else -x


# ------------------------------------------------------------------------------------------------ biped
def biped_body() -> Body:
    """The biped's rest data: 24 joints, a ~1.8 m tall T-posed body with a short tail (see the module table)."""
    b = _Builder()
    b.chain(
        None,
        [
            ("pelvis", [0, 0.95, 0], (20, -20, 20)),
            ("spine_01", [0, 1.07, 0], (15, -10, 10)),
            ("spine_02", [0, 1.19, 0], (15, -10, 10)),
            ("spine_03", [0, 1.31, 0], (15, -10, 10)),
            ("neck", [0, 1.5, 0], (30, -30, 30)),
            ("head", [0, 1.6, 0.01], (40, -50, 50)),
        ],
        tip=[0, 1.8, 0.02],
    )
    b.chain(
        "pelvis",
        [
            ("tail_01", [0, 0.92, -0.12], (30, -10, 10)),
            ("tail_02", [0, 0.82, -0.3], (40, -10, 10)),
        ],
        tip=[0, 0.74, -0.46],
    )
    b.weight_start("pelvis", [0, 0.83, 0])  # the crotch follows the pelvis, not both thighs
    for s in ("l", "r"):
        x = partial(_mirror, side=s)
        b.chain(
            "spine_03",
            [
                (f"clavicle_{s}", [x(0.03), 1.44, 0.0], (15, -5, 5)),
                (f"upperarm_{s}", [x(0.18), 1.44, -0.01], (90, -60, 60)),
                (f"lowerarm_{s}", [x(0.46), 1.44, -0.02], (140, -30, 30)),
                (f"hand_{s}", [x(0.72), 1.44, 0.0], (70, -40, 40)),
            ],
            tip=[x(0.88), 1.44, 0.0],
        )
        b.chain(
            "pelvis",
            [
                (f"thigh_{s}", [x(0.1), 0.92, 0.0], (100, -40, 40)),
                (f"calf_{s}", [x(0.1), 0.5, 0.02], (130, -10, 10)),
                (f"foot_{s}", [x(0.1), 0.09, -0.01], (40, -15, 15)),
                (f"ball_{s}", [x(0.1), 0.03, 0.13], (35, -5, 5)),
            ],
            tip=[x(0.1), 0.03, 0.21],
        )
        # limbs: shoulder, upper arm, forearm, hand; thigh, calf, foot, toes
        b.capsule([x(0.05), 1.43, 0], [x(0.2), 1.44, -0.01], 0.06, 0.055)
        b.capsule([x(0.18), 1.44, -0.01], [x(0.46), 1.44, -0.02], 0.05, 0.04)
        b.capsule([x(0.46), 1.44, -0.02], [x(0.71), 1.44, 0.0], 0.04, 0.03)
        b.ellipsoid([x(0.79), 1.44, 0.0], [0.08, 0.03, 0.05])
        b.capsule([x(0.1), 0.9, 0.0], [x(0.1), 0.5, 0.02], 0.085, 0.055)
        b.capsule([x(0.1), 0.5, 0.02], [x(0.1), 0.1, -0.01], 0.055, 0.035)
        b.ellipsoid([x(0.1), 0.05, 0.06], [0.045, 0.04, 0.12])
        b.capsule([x(0.1), 0.03, 0.12], [x(0.1), 0.03, 0.2], 0.03, 0.025)
    b.ellipsoid([0, 0.97, -0.01], [0.17, 0.12, 0.12])  # hips
    b.ellipsoid([0, 1.16, 0.0], [0.14, 0.14, 0.1])  # belly
    b.ellipsoid([0, 1.34, 0.0], [0.17, 0.14, 0.11])  # chest
    b.capsule([0, 1.42, 0], [0, 1.58, 0.01], 0.05, 0.045)  # neck
    b.ellipsoid([0, 1.7, 0.02], [0.085, 0.11, 0.1])  # head
    b.capsule([0, 0.95, -0.08], [0, 0.74, -0.46], 0.05, 0.015)  # tail
    body = b.body(h=0.033, blend=0.04, sigma=0.012)
    body.clips = _biped_clips(body)
    return body


# -------------------------------------------------------------------------------------------- quadruped
def quadruped_body(h: float = 0.032) -> Body:
    """The quadruped's rest data: 26 joints, a dog-sized body (~0.6 m at the shoulder, 1.4 m nose to tail),
    meshed at grid spacing ``h`` metres (6,356 vertices at the default 0.032, 1,728 at 0.06)."""
    b = _Builder()
    b.chain(
        None,
        [
            ("pelvis", [0, 0.62, -0.3], (20, -15, 15)),
            ("spine_01", [0, 0.63, -0.15], (15, -10, 10)),
            ("spine_02", [0, 0.64, 0.0], (15, -10, 10)),
            ("chest", [0, 0.64, 0.15], (15, -10, 10)),
            ("neck_01", [0, 0.68, 0.3], (35, -20, 20)),
            ("neck_02", [0, 0.78, 0.38], (35, -20, 20)),
            ("head", [0, 0.86, 0.44], (45, -35, 35)),
        ],
        tip=[0, 0.8, 0.68],
    )
    b.chain(
        "pelvis",
        [
            ("tail_01", [0, 0.64, -0.42], (40, -15, 15)),
            ("tail_02", [0, 0.6, -0.56], (45, -15, 15)),
            ("tail_03", [0, 0.54, -0.69], (50, -15, 15)),
        ],
        tip=[0, 0.47, -0.8],
    )
    b.weight_start("pelvis", [0, 0.53, -0.3])  # between the hind legs: the pelvis
    b.weight_start("chest", [0, 0.52, 0.15])  # between the front legs: the chest
    for s in ("l", "r"):
        x = partial(_mirror, side=s)
        b.chain(
            "chest",
            [
                (f"upperarm_{s}", [x(0.1), 0.56, 0.2], (70, -30, 30)),
                (f"forearm_{s}", [x(0.1), 0.34, 0.16], (120, -10, 10)),
                (f"wrist_{s}", [x(0.1), 0.08, 0.19], (70, -15, 15)),
                (f"paw_{s}", [x(0.1), 0.03, 0.24], (40, -5, 5)),
            ],
            tip=[x(0.1), 0.03, 0.3],
        )
        b.chain(
            "pelvis",
            [
                (f"thigh_{s}", [x(0.1), 0.58, -0.33], (75, -30, 30)),
                (f"shin_{s}", [x(0.1), 0.35, -0.25], (120, -10, 10)),
                (f"hock_{s}", [x(0.1), 0.15, -0.36], (70, -10, 10)),
                (f"toes_{s}", [x(0.1), 0.03, -0.32], (40, -5, 5)),
            ],
            tip=[x(0.1), 0.03, -0.25],
        )
        b.capsule([x(0.08), 0.6, 0.18], [x(0.1), 0.34, 0.16], 0.07, 0.04)
        b.capsule([x(0.1), 0.34, 0.16], [x(0.1), 0.08, 0.19], 0.04, 0.028)
        b.capsule([x(0.1), 0.08, 0.19], [x(0.1), 0.035, 0.25], 0.028, 0.03)
        b.ellipsoid([x(0.1), 0.03, 0.27], [0.04, 0.03, 0.05])
        b.capsule([x(0.08), 0.6, -0.33], [x(0.1), 0.35, -0.25], 0.085, 0.045)
        b.capsule([x(0.1), 0.35, -0.25], [x(0.1), 0.15, -0.36], 0.045, 0.03)
        b.capsule([x(0.1), 0.15, -0.36], [x(0.1), 0.035, -0.31], 0.028, 0.03)
        b.ellipsoid([x(0.1), 0.03, -0.28], [0.04, 0.03, 0.05])
    b.ellipsoid([0, 0.62, -0.22], [0.14, 0.14, 0.2])  # hindquarters
    b.ellipsoid([0, 0.62, 0.1], [0.15, 0.17, 0.22])  # ribcage
    b.capsule([0, 0.66, 0.26], [0, 0.82, 0.42], 0.08, 0.065)  # neck
    b.ellipsoid([0, 0.86, 0.47], [0.08, 0.08, 0.1])  # skull
    b.capsule([0, 0.84, 0.52], [0, 0.8, 0.66], 0.05, 0.035)  # snout
    for sx in (1.0, -1.0):  # ears
        b.capsule([sx * 0.05, 0.92, 0.44], [sx * 0.07, 1.0, 0.42], 0.025, 0.01)
    b.capsule([0, 0.64, -0.38], [0, 0.47, -0.8], 0.045, 0.015)  # tail
    body = b.body(h=h, blend=0.04, sigma=0.01)
    body.clips = _quadruped_clips(body)
    return body


# ---------------------------------------------------------------------------------------------- clips
def _pose(body: Body, T: int, angles: dict[str, tuple[tuple[float, float, float], np.ndarray]]) -> torch.Tensor:
    """``(T, J, 4)`` local rotations: per joint a product of axis-angle keys ``(axis, degrees (T,))``."""
    J = len(body.names)
    q = torch.zeros(T, J, 4, dtype=F64)
    q[..., 3] = 1.0
    for name, keys in angles.items():
        j = body.names.index(name)
        for axis, deg in keys:
            a = torch.tensor(axis, dtype=F64).expand(T, 3)
            r = axis_angle_to_quat(a, torch.as_tensor(np.radians(deg), dtype=F64))
            q[:, j] = quat_multiply(q[:, j], r)
    return q


X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)


def _biped_clips(body: Body) -> dict[str, torch.Tensor]:
    T = 32
    ph = 2 * np.pi * np.arange(T) / T
    walk: dict = {"pelvis": [(Y, 6 * np.sin(ph))], "spine_02": [(Y, -5 * np.sin(ph))],
                  "tail_01": [(Y, 15 * np.sin(ph))], "tail_02": [(Y, 20 * np.sin(ph - 0.6))]}  # fmt: skip
    for s, sign, off in (("l", 1.0, 0.0), ("r", -1.0, np.pi)):
        p = ph + off
        walk[f"thigh_{s}"] = [(X, -28 * np.sin(p))]
        walk[f"calf_{s}"] = [(X, 30 + 30 * np.sin(p + 1.2))]
        walk[f"foot_{s}"] = [(X, -12 * np.sin(p + 0.5))]
        walk[f"upperarm_{s}"] = [(Z, -sign * 70 + 0 * p), (Y, 22 * np.sin(p))]
        walk[f"lowerarm_{s}"] = [(Y, -sign * (25 + 15 * np.sin(p)))]
    reach: dict = {"spine_01": [(Y, 8 * np.sin(ph))], "spine_03": [(X, 10 * np.sin(ph))],
                   "neck": [(Y, 25 * np.sin(ph))], "head": [(X, 20 * np.sin(2 * ph))],
                   "clavicle_r": [(Z, -12 * (1 - np.cos(ph)) / 2)], "upperarm_r": [(Z, -80 * np.sin(ph))],
                   "lowerarm_r": [(Y, 130 * (1 - np.cos(ph)) / 2)], "hand_r": [(Z, 50 * np.sin(ph))],
                   "thigh_l": [(X, -60 * (1 - np.cos(ph)) / 2)],
                   "calf_l": [(X, 110 * (1 - np.cos(ph)) / 2)]}  # fmt: skip
    return {"walk": _pose(body, T, walk), "reach": _pose(body, T, reach)}


def _quadruped_clips(body: Body) -> dict[str, torch.Tensor]:
    T = 32
    ph = 2 * np.pi * np.arange(T) / T
    walk: dict = {"spine_02": [(Y, 5 * np.sin(ph))], "neck_01": [(X, 8 * np.sin(2 * ph))],
                  "tail_01": [(Y, 25 * np.sin(ph))], "tail_02": [(Y, 25 * np.sin(ph - 0.7))],
                  "tail_03": [(Y, 25 * np.sin(ph - 1.4))]}  # fmt: skip
    for s, off in (("l", 0.0), ("r", np.pi)):
        walk[f"upperarm_{s}"] = [(X, -30 * np.sin(ph + off))]
        walk[f"forearm_{s}"] = [(X, -25 - 25 * np.sin(ph + off + 1.0))]
        walk[f"wrist_{s}"] = [(X, 30 + 30 * np.sin(ph + off + 1.6))]
        walk[f"thigh_{s}"] = [(X, -30 * np.sin(ph + off + np.pi / 2))]
        walk[f"shin_{s}"] = [(X, 25 + 25 * np.sin(ph + off + np.pi / 2 + 1.0))]
        walk[f"hock_{s}"] = [(X, -30 - 25 * np.sin(ph + off + np.pi / 2 + 1.6))]
    look: dict = {"neck_01": [(Y, 18 * np.sin(ph))], "neck_02": [(X, -25 * np.sin(2 * ph))],
                  "head": [(Z, 30 * np.sin(ph)), (X, 20 * np.sin(ph))], "chest": [(Y, 10 * np.sin(ph))],
                  "spine_01": [(Z, 10 * np.sin(ph))], "tail_01": [(X, -30 * (1 - np.cos(ph)) / 2)],
                  "upperarm_l": [(X, -60 * (1 - np.cos(ph)) / 2)], "forearm_l": [(X, -100 * (1 - np.cos(ph)) / 2)],
                  "thigh_r": [(Z, -40 * np.sin(ph))]}  # fmt: skip
    return {"walk": _pose(body, T, walk), "look": _pose(body, T, look)}


# ------------------------------------------------------------------------------------------- source rig
def character(body: Body, deformer: str, name: str, dtype: torch.dtype = torch.float32) -> Deformer:
    """``body`` as a source rig of ``deformer`` kind (``dqs`` or ``delta_mush``), with its clips, in ``dtype``."""
    if deformer not in CHARACTER_DEFORMERS:
        raise InputError(f"character: unknown deformer {deformer!r}; valid: {sorted(CHARACTER_DEFORMERS)}")
    mesh = SkinnedMesh(
        skeleton=body.skeleton(),
        bind_vertices=torch.from_numpy(body.vertices),
        faces=torch.from_numpy(body.faces),
        weight_indices=torch.from_numpy(body.weight_indices),
        weight_values=torch.from_numpy(body.weight_values),
    )
    d = CHARACTER_DEFORMERS[deformer](mesh, name=name)
    d.animations = {k: v.clone() for k, v in body.clips.items()}
    d.name = name
    d.source_info = {"kind": "demo", "name": name}
    return d.to(dtype)
