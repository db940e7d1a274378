#!/usr/bin/env python
"""Bake samples of your own rig (in another tool) into torchrig's ``.npz`` format: poses in, vertices out.

    python scripts/bake_example.py --out baked/          # writes baked/arm.npz and baked/arm_clips.npz
    torchrig convert baked/arm.npz evaluate.poses=baked/arm_clips.npz

A rig that lives in a DCC tool (Maya, Blender, Houdini, a game engine ...) enters torchrig as baked
samples: for many poses of the skeleton, the vertex positions the rig gives. This script shows the whole
loop with a stand-in for that tool, :func:`external_deform` (numpy only, no torchrig: LBS plus a muscle
bulge that LBS cannot reproduce), on a three-joint arm:

1. describe the skeleton and the rest mesh (joint names, parents, local rest TRS; vertices, triangles);
2. choose the poses: here torchrig's sampler, uniform in each joint's range of motion
   (:func:`torchrig.sampling.stratified_poses`); any poses of the rig will do -- each a local rotation
   per joint, quaternion xyzw, exactly what an animation writes to the joint's node;
3. evaluate the rig at every pose (in your tool: set the joint rotations, read the deformed mesh back);
4. write ``poses (Q, J, 4)``, ``vertices (Q, V, 3)`` and the rest data with ``numpy.savez``
   (format: :mod:`torchrig.io.npz`); :func:`torchrig.io.npz.load_baked` validates the file;
5. bake the animation clips you care about the same way into a second file of named sets
   (``poses_<name>``, ``vertices_<name>``; :mod:`torchrig.report.posesets`): the conversion evaluates
   them (``evaluate.poses=FILE``) as ``poses:<name>`` in ``metrics.json``, plotted per frame in the report.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

from torchrig.io.npz import load_baked
from torchrig.report.posesets import load_pose_sets, save_pose_sets
from torchrig.sampling import stratified_poses
from torchrig.skeleton import JointLimits, Skeleton

# --- 1. the rig's skeleton and rest mesh -------------------------------------------------------------
JOINT_NAMES = ["shoulder", "elbow", "wrist"]
PARENTS = [-1, 0, 1]
BONE = 1.0  # upper arm and forearm length, along +x
REST_TRANSLATIONS = np.array([[0.0, 0.0, 0.0], [BONE, 0.0, 0.0], [BONE, 0.0, 0.0]])
REST_ROTATIONS = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))  # xyzw


def arm_mesh(rings: int = 24, sides: int = 12, radius: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    """A closed tube along x from 0 to 2 (vertices ``(V, 3)``, triangles ``(F, 3)``)."""
    x = np.linspace(0.0, 2 * BONE, rings)
    a = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    v = np.stack([np.repeat(x, sides), radius * np.tile(np.cos(a), rings), radius * np.tile(np.sin(a), rings)], axis=1)
    f = []
    for r in range(rings - 1):
        for s in range(sides):
            i, j = r * sides + s, r * sides + (s + 1) % sides
            f += [[i, j, i + sides], [j, j + sides, i + sides]]
    caps = np.array([[0.0, 0.0, 0.0], [2 * BONE, 0.0, 0.0]])
    c0, c1 = len(v), len(v) + 1
    for s in range(sides):
        f.append([c0, (s + 1) % sides, s])
        last = (rings - 1) * sides
        f.append([c1, last + s, last + (s + 1) % sides])
    return np.concatenate([v, caps]), np.array(f, dtype=np.int64)


# --- 3. the stand-in for your tool's rig: numpy only ---------------------------------------------------
def _quat_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def external_deform(rotations: np.ndarray, rest_vertices: np.ndarray) -> np.ndarray:
    """The "external" rig: vertices ``(Q, V, 3)`` for local joint rotations ``(Q, J, 4)`` (xyzw).

    Linear blend skinning with weights blended across the elbow, plus a biceps bulge that grows with
    the elbow's bend angle (what a muscle system would do; LBS alone cannot).
    """
    R = _quat_matrix(rotations)  # (Q, J, 3, 3)
    Q = rotations.shape[0]
    G = np.zeros((Q, 3, 4, 4))
    for j, p in enumerate(PARENTS):  # forward kinematics, G_j = G_parent @ [R_j | t_j]
        L = np.zeros((Q, 4, 4))
        L[:, :3, :3], L[:, :3, 3], L[:, 3, 3] = R[:, j], REST_TRANSLATIONS[j], 1.0
        G[:, j] = L if p < 0 else G[:, p] @ L
    bind = np.stack([np.eye(4)] * 3)  # the rest globals of the chain (identity rest rotations)
    for j in range(len(PARENTS)):
        bind[j, :3, 3] = REST_TRANSLATIONS[: j + 1].sum(0)
    M = G @ np.linalg.inv(bind)  # skinning matrices (Q, J, 4, 4)
    x = rest_vertices[:, 0]
    w_elbow = np.clip((x - 0.8 * BONE) / (0.4 * BONE), 0.0, 1.0)
    W = np.stack([1 - w_elbow, w_elbow, np.zeros_like(x)], axis=1)  # (V, J)
    # biceps: push the top side (+y) of the upper arm outwards in proportion to the elbow bend
    bend = 2 * np.arccos(np.clip(np.abs(rotations[:, 1, 3]), 0.0, 1.0))  # (Q,) elbow angle
    profile = np.clip(np.sin(math.pi * x / BONE), 0.0, None) * np.clip(rest_vertices[:, 1] / 0.15, 0.0, None)
    local = rest_vertices[None].repeat(Q, 0)
    local[..., 1] += 0.08 * bend[:, None] * profile[None]
    h = np.concatenate([local, np.ones((Q, len(x), 1))], axis=-1)
    out = np.einsum("vj,qjab,qvb->qva", W, M, h)
    return out[..., :3]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="baked", help="output folder (default baked/)")
    parser.add_argument("--poses", type=int, default=400, help="number of baked training poses (400)")
    parser.add_argument("--frames", type=int, default=48, help="frames of the baked clip (48)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rest_vertices, faces = arm_mesh()

    # 2. poses: uniform in each joint's range of motion (swing cone + twist, radians, about the bone)
    sk = Skeleton(JOINT_NAMES, PARENTS, torch.tensor(REST_TRANSLATIONS), torch.tensor(REST_ROTATIONS))
    deg = math.pi / 180
    sk.limits = JointLimits(
        sk.limits.twist_axis,
        swing=torch.tensor([60.0, 100.0, 30.0], dtype=torch.float64) * deg,
        twist_min=torch.tensor([-45.0, -10.0, -60.0], dtype=torch.float64) * deg,
        twist_max=torch.tensor([45.0, 10.0, 60.0], dtype=torch.float64) * deg,
    )
    poses = stratified_poses(sk, args.poses, seed=0).numpy()

    # 3. + 4. evaluate the rig at every pose and write the file
    vertices = external_deform(poses, rest_vertices)
    baked = out / "arm.npz"
    np.savez_compressed(
        baked,
        rest_vertices=rest_vertices,
        faces=faces,
        joint_names=np.array(JOINT_NAMES),
        parents=np.array(PARENTS),
        rest_translations=REST_TRANSLATIONS,
        rest_rotations=REST_ROTATIONS,
        poses=poses,
        vertices=vertices,
    )
    src = load_baked(baked)  # validates shapes, quaternions, hierarchy; raises NpzError naming the key

    # 5. a clip: the elbow bends from 0 to 90 degrees about z and back, the shoulder raises a little
    t = np.linspace(0.0, 1.0, args.frames)
    elbow = 0.5 * math.pi * np.sin(math.pi * t)
    shoulder = 0.25 * math.pi * np.sin(math.pi * t)
    clip = np.tile(REST_ROTATIONS, (args.frames, 1, 1))
    clip[:, 0] = np.stack([np.zeros_like(t), np.zeros_like(t), np.sin(shoulder / 2), np.cos(shoulder / 2)], -1)
    clip[:, 1] = np.stack([np.zeros_like(t), np.zeros_like(t), np.sin(elbow / 2), np.cos(elbow / 2)], -1)
    clips = out / "arm_clips.npz"
    save_pose_sets(clips, {"bend": (clip, external_deform(clip, rest_vertices))})
    load_pose_sets(clips, src)  # validates

    print(f"baked {len(poses)} poses of {src.num_vertices} vertices, {src.num_joints} joints: {baked}")
    print(f"baked clip 'bend' ({args.frames} frames): {clips}")
    print(f"convert with:  torchrig convert {baked} evaluate.poses={clips}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
