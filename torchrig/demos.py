"""The built-in demo rigs: the five source rigs of Mukai (2018) and three characters, generated in code (no files).

===============================  =====================================================  ========  ======
name                             rig                                                    vertices  joints
===============================  =====================================================  ========  ======
``branched``                     a Y-shaped tube on a branched skeleton, plain LBS           614       6
``cylinder``                     a cylinder with one sliding half-rotation helper at the    2050       3
                                 elbow (:class:`RigidHelperDeformer`): the elbow bulges
``psd_arm``                      an arm with five pose-space correctives (PSD)               602       3
``muscle_leg``                   a leg, foot and five toes with 11 virtual muscles           508      20
``big_arm``                      an exaggerated arm with one big muscle (the biceps)       16002       4
``biped_dqs``                    a T-posed biped with a short tail, DQS                     7398      24
``biped_deltamush``              the same biped, Delta Mush (10 steps of 0.5)               7398      24
``quadruped_dqs``                a dog-like quadruped with a tail, DQS                      6356      26
``quadruped_deltamush``          the same quadruped, Delta Mush                             6356      26
``quadruped_small_dqs``          the quadruped meshed coarser (grid 0.06 m), DQS            1728      26
``quadruped_small_deltamush``    the coarse quadruped, Delta Mush                           1728      26
===============================  =====================================================  ========  ======

The six character rigs (:mod:`torchrig.demo_characters`) are one closed, welded, genus-0 surface
each (marching tetrahedra on a smooth union of capsules and ellipsoids) with two animation clips.

Every mesh is closed and watertight (the leg is a union of closed capsules: leg, foot, toes);
weights are smooth (distance-to-bone softmax), at most 4 per vertex, summing to one; every joint
has a range of motion (``Skeleton.limits``: swing cone + twist about the bone, e.g. an elbow swings
up to 150 degrees with 10 degrees of twist). Deterministic: the same call gives the same rig. All
rigs are built in float64 and converted to ``dtype``. Units are metres, bind pose = rest pose.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from torchrig.deformers.base import Deformer
from torchrig.deformers.muscles import Muscle, MuscleDeformer
from torchrig.deformers.psd import Corrective, PSDDeformer
from torchrig.deformers.rigid_helpers import HelperBone, RigidHelperDeformer, blend_helper_weights
from torchrig.deformers.skinned import LBSDeformer
from torchrig.demo_characters import Body, biped_body, character, quadruped_body
from torchrig.demo_meshes import merge, segment_weights, tube, y_tube
from torchrig.errors import InputError
from torchrig.rotations import axis_angle_to_quat
from torchrig.skeleton import JointLimits, Skeleton
from torchrig.skinned_mesh import SkinnedMesh

__all__ = ["DEMOS", "make_demo"]

F64 = torch.float64
#: limits per joint: (swing cone half-angle, twist min, twist max), degrees
Limits = dict[str, tuple[float, float, float]]


def _skeleton(names: list[str], parents: list[int], positions: np.ndarray, limits: Limits) -> Skeleton:
    """A skeleton with identity rest rotations at world ``positions (J, 3)`` and the given limits."""
    pos = torch.as_tensor(positions, dtype=F64)
    par = torch.tensor(parents)
    t = pos - torch.where(par[:, None] >= 0, pos[par.clamp(min=0)], torch.zeros_like(pos))
    sk = Skeleton(names, parents, t, torch.tensor([[0.0, 0.0, 0.0, 1.0]] * len(names), dtype=F64))
    deg = torch.tensor([limits[n] for n in names], dtype=F64) * (math.pi / 180)
    sk.limits = JointLimits(sk.limits.twist_axis, deg[:, 0], deg[:, 1], deg[:, 2])
    return sk


def _line(a, b, n: int) -> np.ndarray:
    return np.linspace(np.asarray(a, float), np.asarray(b, float), n)


def _mesh(sk: Skeleton, v: np.ndarray, f: np.ndarray, idx: np.ndarray, val: np.ndarray) -> SkinnedMesh:
    """The demo's skinned mesh: vertices ``(V, 3)``, faces ``(F, 3)``, weights ``(V, K)``; bind = rest."""
    return SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f, weight_indices=idx, weight_values=val)


def _finish(deformer: Deformer, name: str, dtype: torch.dtype) -> Deformer:
    deformer.name = name
    deformer.source_info = {"kind": "demo", "name": name}
    return deformer.to(dtype)


# --------------------------------------------------------------------------------------------- branched
def branched(dtype: torch.dtype = torch.float32) -> Deformer:
    """A Y-shaped closed tube (614 vertices) on a branched 6-joint skeleton, plain LBS."""
    length = 1.0
    v, f, starts = y_tube(trunk_length=1.0, radius=0.2, branch_length=length, branch_radius=0.15)
    a = math.radians(35.0)
    dirs = np.array([[math.sin(a), math.cos(a), 0.0], [-math.sin(a), math.cos(a), 0.0]])
    mids, tips = starts + 0.5 * length * dirs, starts + length * dirs
    names = ["root", "trunk", "right_base", "right_mid", "left_base", "left_mid"]
    pos = np.stack([[0, 0, 0], [0, 0.5, 0], starts[0], mids[0], starts[1], mids[1]]).astype(float)
    seg_end = np.stack([[0, 0.5, 0], [0, 1.0, 0], mids[0], tips[0], mids[1], tips[1]]).astype(float)
    limits = {
        "root": (30, -30, 30),
        "trunk": (50, -30, 30),
        "right_base": (60, -30, 30),
        "right_mid": (90, -20, 20),
        "left_base": (60, -30, 30),
        "left_mid": (90, -20, 20),
    }
    sk = _skeleton(names, [-1, 0, 1, 2, 1, 4], pos, limits)
    idx, val = segment_weights(v, pos, seg_end, sigma=0.03)
    return _finish(LBSDeformer(_mesh(sk, v, f, idx, val)), "branched", dtype)


# --------------------------------------------------------------------------------------------- cylinder
def cylinder(dtype: torch.dtype = torch.float32) -> Deformer:
    """A closed cylinder (2050 vertices, radius 0.25, length 3) on 3 joints with one rigid helper.

    The helper sits at the elbow at half the elbow's rotation (slerp 0.5) and slides away from the
    inside of the bend (``slide = -0.1``), so the elbow keeps its volume and bulges out at the back.
    """
    v, f = tube(_line([0, 0, 0], [3, 0, 0], 58), 0.25, sections=32, caps=3)
    pos = np.array([[0.0, 0, 0], [1.5, 0, 0], [2.5, 0, 0]])
    limits = {"root": (45, -30, 30), "elbow": (120, -15, 15), "wrist": (60, -60, 60)}
    sk = _skeleton(["root", "elbow", "wrist"], [-1, 0, 1], pos, limits)
    idx, val = segment_weights(v, pos, np.array([[1.5, 0, 0], [2.5, 0, 0], [3.0, 0, 0]]), sigma=0.04)
    si, sv = blend_helper_weights(torch.from_numpy(idx), torch.from_numpy(val), 4, [(0, 1, 3)])  # helper: bone 3
    helper = HelperBone("elbow_helper", "half", "elbow", fraction=0.5, slide=-0.1)
    mesh = SkinnedMesh(skeleton=sk, bind_vertices=v, faces=f)
    d = RigidHelperDeformer(mesh, helpers=[helper], skin_indices=si, skin_values=sv)
    return _finish(d, "cylinder", dtype)


# ---------------------------------------------------------------------------------------------- psd_arm
def _bump(x: np.ndarray, centre: float, width: float) -> np.ndarray:
    return np.exp(-0.5 * ((x - centre) / width) ** 2)


def psd_arm(dtype: torch.dtype = torch.float32) -> Deformer:
    """An arm (602 vertices) on shoulder / elbow / wrist with five pose-space correctives.

    Correctives (sculpted procedurally, in the driving joint's frame): elbow flexed 90 and 140
    degrees (restore the elbow's volume, bulge the biceps), shoulder raised and moved forward
    (deltoid bunching), wrist twisted 90 degrees (counter-twist of the forearm against the candy
    wrapper).
    """
    x = np.linspace(0.0, 2.0, 26)
    radius = 0.16 - 0.05 * x / 2.0 + 0.02 * _bump(x, 0.5, 0.2)
    v, f = tube(np.stack([x, 0 * x, 0 * x], 1), radius, sections=20, caps=2)
    pos = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.8, 0, 0]])
    limits = {"shoulder": (100, -60, 60), "elbow": (150, -10, 10), "wrist": (70, -90, 90)}
    sk = _skeleton(["shoulder", "elbow", "wrist"], [-1, 0, 1], pos, limits)
    idx, val = segment_weights(v, pos, np.array([[1.0, 0, 0], [1.8, 0, 0], [2.2, 0, 0]]), sigma=0.03)
    radial = v.copy()
    radial[:, 0] = 0.0
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)  # unit, away from the x axis
    up, front = np.clip(radial[:, 1], 0, None), np.clip(radial[:, 2], 0, None)
    px = v[:, 0]

    def shape(d: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(d))

    elbow = _bump(px, 1.0, 0.12)[:, None]
    biceps = (_bump(px, 0.6, 0.18) * up**2)[:, None] * np.array([0.0, 1.0, 0.0])
    wrist = np.clip((px - 1.2) / 0.6, 0, 1) ** 2  # the counter-twist grows towards the wrist
    twist = np.stack([np.zeros_like(px), -v[:, 2], v[:, 1]], 1) * math.radians(30.0) * wrist[:, None]
    z, y, xa = (torch.tensor(a, dtype=F64) for a in ([0.0, 0, 1], [0.0, 1, 0], [1.0, 0, 0]))

    def key(axis: torch.Tensor, degrees: float) -> torch.Tensor:
        return axis_angle_to_quat(axis, torch.tensor(math.radians(degrees), dtype=F64))[None]

    deltoid = 0.04 * _bump(px, 0.15, 0.12)  # deltoid bunching near the shoulder
    correctives = [
        Corrective(["elbow"], key(z, 90.0), shape(0.04 * elbow * radial + 0.02 * biceps), name="elbow_flex_90"),
        Corrective(["elbow"], key(z, 140.0), shape(0.07 * elbow * radial + 0.04 * biceps), name="elbow_flex_140"),
        Corrective(["shoulder"], key(z, 80.0), shape((deltoid * up)[:, None] * radial), name="shoulder_raise"),
        Corrective(["shoulder"], key(y, -80.0), shape((deltoid * front)[:, None] * radial), name="shoulder_forward"),
        Corrective(["wrist"], key(xa, 90.0), shape(twist), name="wrist_twist"),
    ]
    d = PSDDeformer(_mesh(sk, v, f, idx, val), correctives=correctives)
    return _finish(d, "psd_arm", dtype)


# ------------------------------------------------------------------------------------------- muscle_leg
_TOES = [  # name, x offset (medial is -x), radius, joint z positions, tip z
    ("toe1", -0.03, 0.012, [0.155, 0.185], 0.215),
    ("toe2", -0.012, 0.009, [0.155, 0.175, 0.19], 0.205),
    ("toe3", 0.004, 0.0085, [0.152, 0.17, 0.184], 0.198),
    ("toe4", 0.019, 0.008, [0.148, 0.164, 0.177], 0.19),
    ("toe5", 0.033, 0.0075, [0.142, 0.157, 0.169], 0.181),
]


def muscle_leg(dtype: torch.dtype = torch.float32) -> Deformer:
    """A leg with foot and five toes (508 vertices, 20 joints) driven by LBS plus 11 virtual muscles."""
    names = ["pelvis", "hip", "knee", "ankle", "midfoot", "ball"]
    pos = [[0, 1.0, 0], [0, 0.92, 0], [0, 0.5, 0.01], [0, 0.08, 0], [0, 0.04, 0.08], [0, 0.025, 0.14]]
    parents = [-1, 0, 1, 2, 3, 4]
    seg_end = [[0, 0.92, 0], [0, 0.5, 0.01], [0, 0.08, 0], [0, 0.04, 0.08], [0, 0.025, 0.14], [0, 0.02, 0.15]]
    limits: Limits = {
        "pelvis": (20, -20, 20),
        "hip": (90, -40, 40),
        "knee": (130, -10, 10),
        "ankle": (40, -20, 20),
        "midfoot": (15, -10, 10),
        "ball": (30, -5, 5),
    }
    pos = [np.array(p, float) for p in pos]
    seg_end = [np.array(p, float) for p in seg_end]
    toe_bones: list[list[int]] = []
    for toe, dx, _, zs, tip in _TOES:
        bones = []
        for k, z in enumerate(zs):
            names.append(f"{toe}_{k + 1}")
            parents.append(5 if k == 0 else len(names) - 2)
            pos.append(np.array([dx, 0.02, z]))
            seg_end.append(np.array([dx, 0.02, zs[k + 1] if k + 1 < len(zs) else tip]))
            limits[names[-1]] = (40 if k == 0 else 50, -5, 5)
            bones.append(len(names) - 1)
        toe_bones.append(bones)
    pos_a, end_a = np.stack(pos), np.stack(seg_end)
    sk = _skeleton(names, parents, pos_a, limits)
    J = len(names)
    # closed components: the leg, the foot, five toes; each vertex may use only its component's bones
    y = np.linspace(1.06, 0.065, 18)
    leg_r = 0.05 + 0.03 * _bump(y, 0.85, 0.15) + 0.012 * _bump(y, 0.33, 0.1) - 0.012 * (y < 0.2) * (0.2 - y) / 0.2
    parts = [(tube(np.stack([0 * y, y, 0.01 * _bump(y, 0.5, 0.2)], 1), leg_r, sections=12, caps=2), [0, 1, 2, 3])]
    foot = tube(_line([0, 0.035, -0.03], [0, 0.025, 0.145], 7), 0.033, sections=10, caps=2)
    parts.append((foot, [3, 4, 5]))
    for (_, dx, r, zs, tip), bones in zip(_TOES, toe_bones, strict=True):
        parts.append((tube(_line([dx, 0.02, zs[0] - 0.01], [dx, 0.02, tip], 2), r, sections=6, caps=1), [5] + bones))
    v, f = merge([p for p, _ in parts])
    allowed = np.zeros((len(v), J), dtype=bool)
    start = 0
    for (pv, _), bones in parts:
        allowed[start : start + len(pv), bones] = True
        start += len(pv)
    idx, val = segment_weights(v, pos_a, end_a, sigma=0.006, allowed=allowed)
    # muscles: (name, origin joint, origin (world), insertion joint, insertion (world), radius, falloff)
    spec = [
        ("gluteus", "pelvis", [0, 1.02, -0.06], "hip", [0.01, 0.84, -0.05], 0.03, 0.08),
        ("iliopsoas", "pelvis", [0, 1.0, 0.05], "hip", [0, 0.86, 0.03], 0.025, 0.07),
        ("rectus_femoris", "pelvis", [0, 0.98, 0.05], "knee", [0, 0.46, 0.05], 0.025, 0.07),
        ("vastus_lateralis", "hip", [0.04, 0.86, 0.02], "knee", [0.02, 0.47, 0.04], 0.025, 0.07),
        ("biceps_femoris", "pelvis", [0.02, 0.97, -0.05], "knee", [0.03, 0.45, -0.03], 0.022, 0.07),
        ("semitendinosus", "pelvis", [-0.02, 0.97, -0.05], "knee", [-0.03, 0.45, -0.025], 0.02, 0.07),
        ("adductor", "pelvis", [-0.04, 0.96, 0.0], "hip", [-0.03, 0.65, 0.0], 0.025, 0.07),
        ("gastrocnemius", "hip", [0, 0.54, -0.04], "ankle", [0, 0.06, -0.045], 0.025, 0.06),
        ("soleus", "knee", [0, 0.4, -0.03], "ankle", [0, 0.07, -0.04], 0.02, 0.055),
        ("tibialis_anterior", "knee", [0.015, 0.42, 0.035], "midfoot", [0, 0.05, 0.07], 0.015, 0.045),
        ("flexor_digitorum", "ankle", [0, 0.015, -0.02], "ball", [0, 0.01, 0.13], 0.012, 0.035),
    ]
    muscles = [
        Muscle(
            origin_joint=a,
            origin=list(np.asarray(o, float) - pos_a[sk.index(a)]),
            insertion_joint=b,
            insertion=list(np.asarray(i, float) - pos_a[sk.index(b)]),
            radius=r,
            falloff=fo,
            gain=2.5,
            name=n,
        )
        for n, a, o, b, i, r, fo in spec
    ]
    d = MuscleDeformer(_mesh(sk, v, f, idx, val), muscles=muscles)
    return _finish(d, "muscle_leg", dtype)


# ---------------------------------------------------------------------------------------------- big_arm
def big_arm(dtype: torch.dtype = torch.float32) -> Deformer:
    """An exaggerated arm (16002 vertices, 4 joints) with one big biceps (gain 4: a ~3 cm bulge)."""
    x = np.linspace(0.0, 0.85, 244)
    radius = 0.055 + 0.03 * _bump(x, 0.3, 0.08) - 0.012 * _bump(x, 0.45, 0.04) - 0.018 * np.clip((x - 0.5) / 0.25, 0, 1)
    v, f = tube(np.stack([x, 0 * x, 0 * x], 1), radius, sections=64, caps=3)
    pos = np.array([[0.0, 0, 0], [0.15, 0, 0], [0.45, 0, 0], [0.72, 0, 0]])
    limits = {"clavicle": (20, -10, 10), "shoulder": (100, -60, 60), "elbow": (145, -10, 10), "wrist": (70, -80, 80)}
    sk = _skeleton(["clavicle", "shoulder", "elbow", "wrist"], [-1, 0, 1, 2], pos, limits)
    ends = np.array([[0.15, 0, 0], [0.45, 0, 0], [0.72, 0, 0], [0.85, 0, 0]])
    idx, val = segment_weights(v, pos, ends, sigma=0.008)
    biceps = Muscle(
        origin_joint="shoulder",
        origin=[0.06, 0.06, 0.0],
        insertion_joint="elbow",
        insertion=[0.05, 0.035, 0.0],
        radius=0.04,
        falloff=0.15,
        gain=4.0,
        name="biceps",
    )
    d = MuscleDeformer(_mesh(sk, v, f, idx, val), muscles=[biceps])
    return _finish(d, "big_arm", dtype)


def _character(body_fn: Callable, deformer: str, name: str) -> Callable[..., Deformer]:
    def build(dtype: torch.dtype = torch.float32) -> Deformer:
        return character(body_fn(), deformer, name, dtype)

    build.__name__ = name
    build.__doc__ = f"The {name.split('_')[0]} character (torchrig.demo_characters) as a {deformer} source rig."
    return build


def _quadruped_small() -> Body:
    return quadruped_body(h=0.06)  # a game-sized mesh: 1,728 vertices, the same 26 joints


def _characters() -> dict[str, Callable[..., Deformer]]:
    bodies = (("biped", biped_body), ("quadruped", quadruped_body), ("quadruped_small", _quadruped_small))
    return {
        f"{kind}_{suffix}": _character(fn, deformer, f"{kind}_{suffix}")
        for kind, fn in bodies
        for suffix, deformer in (("dqs", "dqs"), ("deltamush", "delta_mush"))
    }


#: demo name -> builder ``(dtype=torch.float32) -> Deformer``
DEMOS: dict[str, Callable[..., Deformer]] = {
    "branched": branched,
    "cylinder": cylinder,
    "psd_arm": psd_arm,
    "muscle_leg": muscle_leg,
    "big_arm": big_arm,
    **_characters(),
}


def make_demo(name: str, dtype: torch.dtype = torch.float32) -> Deformer:
    """Build the demo rig ``name`` (one of :data:`DEMOS`) in ``dtype``."""
    if name not in DEMOS:
        raise InputError(f"unknown demo {name!r}; valid names are {sorted(DEMOS)}")
    return DEMOS[name](dtype=dtype)
