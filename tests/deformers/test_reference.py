"""DQS and Delta Mush against independent numpy reimplementations (issue 9).

The references below use only numpy and the *fields* of the deformer's mesh (skeleton TRS, parents,
root transform, bind matrices, mesh transform, faces, sparse weights): their own forward kinematics,
glTF skin matrices ``M_j = inv(mesh global) @ G_j @ IBM_j`` (docs/design.md section 3), matrix to
quaternion (Shepperd), dual-quaternion blend and Kavan's normalised transform, and the Delta Mush of
``torchrig/deformers/delta_mush.py``'s docstring (Mancewicz et al. 2014). No torchrig kernel or
rotation function is called on the reference side.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from torchrig.deformers import DQSDeformer
from torchrig.io import load_gltf
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

ASSETS = Path(__file__).parents[1] / "assets"
TOL = 1e-5


# --------------------------------------------------------------------------- numpy reference: rigid maths
def np_quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation of unit quaternions ``(..., 4)`` xyzw."""
    x, y, z, w = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def np_matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion xyzw of one rotation matrix ``(3, 3)`` (Shepperd's method)."""
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def np_qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions ``(..., 4)`` xyzw."""
    av, aw, bv, bw = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + np.cross(av, bv)
    w = aw * bw - (av * bv).sum(-1, keepdims=True)
    return np.concatenate([v, w], -1)


def np_skin_matrices(deformer, rotations: np.ndarray) -> np.ndarray:
    """``(Q, J, 4, 4)`` glTF skin matrices ``inv(mesh) @ G_j @ IBM_j``, own FK from the skeleton's fields."""
    sk = deformer.skeleton
    parents = sk.parents.numpy()
    t, s = sk.rest_translations.double().numpy(), sk.rest_scales.double().numpy()
    root = sk.root_transform.double().numpy()
    ibm = deformer.inverse_bind.double().numpy()
    mesh_inv = np.linalg.inv(deformer.mesh_transform.double().numpy())
    Q, J = rotations.shape[:2]
    out = np.zeros((Q, J, 4, 4))
    for q in range(Q):
        g = np.zeros((J, 4, 4))
        for j in range(J):
            local = np.eye(4)
            local[:3, :3] = np_quat_to_matrix(rotations[q, j]) * s[j][None, :]  # T R S
            local[:3, 3] = t[j]
            g[j] = (root if parents[j] < 0 else g[parents[j]]) @ local
            out[q, j] = mesh_inv @ g[j] @ ibm[j]
    return out


def np_lbs(vertices: np.ndarray, m: np.ndarray, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``(Q, V, 3)``: ``sum_k w_ik M_idx_ik [v_i; 1]``."""
    vh = np.concatenate([vertices, np.ones((len(vertices), 1))], 1)
    out = np.zeros((m.shape[0], len(vertices), 3))
    for k in range(idx.shape[1]):
        out += w[None, :, k, None] * np.einsum("qvab,vb->qva", m[:, idx[:, k], :3, :], vh)
    return out


def np_dqs(vertices: np.ndarray, m: np.ndarray, idx: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, int]:
    """Kavan et al. 2008 DQS: ``(Q, V, 3)`` and how many (pose, vertex, influence) signs were flipped.

    Per bone: real ``q`` (rotation of the rigid ``M_j``), dual ``0.5 (t, 0) q``. Per vertex: each
    influence's dual quaternion is negated when its real part has a negative dot with the real part of
    the vertex's first influence (slot 0, torchrig's documented choice), blended, divided by
    ``|real|``, then ``v' = R(c0) v + 2 vec(ce conj(c0))``.
    """
    Q, J = m.shape[:2]
    real = np.array([[np_matrix_to_quat(m[q, j, :3, :3]) for j in range(J)] for q in range(Q)])  # (Q, J, 4)
    tq = np.concatenate([m[..., :3, 3], np.zeros((Q, J, 1))], -1)
    dual = 0.5 * np_qmul(tq, real)
    out = np.zeros((Q, len(vertices), 3))
    flips = 0
    for q in range(Q):
        for i, v in enumerate(vertices):
            r0 = real[q, idx[i, 0]]
            b0, be = np.zeros(4), np.zeros(4)
            for k in range(idx.shape[1]):
                rk, dk = real[q, idx[i, k]], dual[q, idx[i, k]]
                sign = -1.0 if rk @ r0 < 0 else 1.0
                flips += int(sign < 0 and w[i, k] > 0)
                b0 += sign * w[i, k] * rk
                be += sign * w[i, k] * dk
            c0, ce = b0 / np.linalg.norm(b0), be / np.linalg.norm(b0)
            conj = c0 * np.array([-1.0, -1.0, -1.0, 1.0])
            t = 2.0 * np_qmul(ce, conj)[:3]
            out[q, i] = np_quat_to_matrix(c0) @ v + t
    return out, flips


def random_quats(rng: np.random.Generator, *shape: int) -> np.ndarray:
    q = rng.normal(size=(*shape, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def random_rigid(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np_quat_to_matrix(random_quats(rng))
    m[:3, 3] = rng.normal(size=3) * scale
    return m


def _pose_batch(deformer, rng: np.random.Generator, n_random: int) -> np.ndarray:
    """Rest pose, a few animation frames (if any) and ``n_random`` random (large) rotations: ``(Q, J, 4)``."""
    poses = [deformer.skeleton.rest_pose(1).double().numpy()]
    for clip in deformer.animations.values():
        poses.append(clip[:: max(1, len(clip) // 4)].double().numpy())
    poses.append(random_quats(rng, n_random, deformer.num_joints))
    return np.concatenate(poses)


# --------------------------------------------------------------------------- DQS
def _check_dqs(deformer, rotations: np.ndarray) -> int:
    idx = deformer.weight_indices.numpy()
    w = deformer.weight_values.double().numpy()
    m = np_skin_matrices(deformer, rotations)
    ref, flips = np_dqs(deformer.bind_vertices.double().numpy(), m, idx, w)
    got = deformer(torch.from_numpy(rotations).to(deformer.bind_vertices)).double().numpy()
    err = np.abs(got - ref).max()
    assert err < TOL, f"DQS vs numpy reference: max abs error {err:.3g} >= {TOL}"
    # and DQS is not LBS here (the comparison would be vacuous on rigidly bound vertices only)
    assert np.abs(np_lbs(deformer.bind_vertices.double().numpy(), m, idx, w) - ref).max() > 1e-3
    return flips


@pytest.mark.parametrize("asset", ["RiggedSimple.glb", "SimpleSkin.gltf"])
def test_dqs_gltf_matches_numpy_reference(asset: str) -> None:
    d = load_gltf(ASSETS / asset, deformer="dqs", dtype=torch.float64)
    assert isinstance(d, DQSDeformer)
    multi = int(((d.weight_values > 0).sum(1) >= 2).sum())
    assert multi >= 4, f"{asset}: expected vertices with >= 2 influences, got {multi}"
    flips = _check_dqs(d, _pose_batch(d, np.random.default_rng(0), 6))
    assert flips > 0, "no antipodal influence in the poses: the hemisphere handling is not exercised"


def _synthetic_mesh(rng: np.random.Generator, V: int = 40, J: int = 6, K: int = 4) -> SkinnedMesh:
    """A branched 6-joint skeleton, rigid random bind/mesh/root transforms, 4 non-zero influences per vertex."""
    parents = [-1, 0, 1, 1, 3, 0]
    sk = Skeleton(
        names=[f"j{j}" for j in range(J)],
        parents=parents,
        rest_translations=rng.normal(size=(J, 3)),
        rest_rotations=random_quats(rng, J),
        root_transform=random_rigid(rng),
    )
    ibm = np.stack([np.linalg.inv(random_rigid(rng, 2.0)) for _ in range(J)])  # bind pose != rest pose
    idx = np.stack([rng.permutation(J)[:K] for _ in range(V)])
    w = rng.uniform(0.1, 1.0, size=(V, K))
    w /= w.sum(1, keepdims=True)
    faces = np.stack([np.arange(V - 2), np.arange(1, V - 1), np.arange(2, V)], 1)
    return SkinnedMesh(
        skeleton=sk,
        bind_vertices=rng.normal(size=(V, 3)),
        faces=faces,
        inverse_bind=ibm,
        mesh_transform=random_rigid(rng, 3.0),
        weight_indices=idx,
        weight_values=w,
    )


def test_dqs_four_influences_matches_numpy_reference() -> None:
    rng = np.random.default_rng(1)
    d = DQSDeformer(_synthetic_mesh(rng))
    assert bool(((d.weight_values > 0).sum(1) == 4).all())
    flips = _check_dqs(d, _pose_batch(d, rng, 5))
    assert flips > 0, "no antipodal influence in the poses: the hemisphere handling is not exercised"


# --------------------------------------------------------------------------- Delta Mush
def np_neighbours(faces: np.ndarray, V: int) -> list[list[int]]:
    """Sorted distinct neighbours of each vertex in the mesh graph (edges of the faces)."""
    nb: list[set[int]] = [set() for _ in range(V)]
    for a, b, c in faces.tolist():
        for i, j in ((a, b), (b, c), (c, a)):
            if i != j:
                nb[i].add(j)
                nb[j].add(i)
    return [sorted(s) for s in nb]


def np_smooth(x: np.ndarray, nb: list[list[int]], iterations: int, step: float) -> np.ndarray:
    """``iterations`` simultaneous umbrella steps ``x_i <- x_i + step (mean_{j in N(i)} x_j - x_i)``."""
    for _ in range(iterations):
        new = x.copy()
        for i, n in enumerate(nb):
            if n:
                new[..., i, :] = x[..., i, :] + step * (x[..., n, :].mean(-2) - x[..., i, :])
        x = new
    return x


def np_normals(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of ``(V, 3)``: sum of the incident faces' ``(b - a) x (c - a)``."""
    n = np.zeros_like(x)
    for a, b, c in faces.tolist():
        fn = np.cross(x[b] - x[a], x[c] - x[a])
        n[a] += fn
        n[b] += fn
        n[c] += fn
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def np_tangent_neighbour(s0: np.ndarray, n0: np.ndarray, nb: list[list[int]], rule: str) -> np.ndarray:
    """Per vertex, the neighbour whose rest edge ``e`` (on the smoothed rest mesh) defines the tangent.

    ``rule="angle"``: the edge most orthogonal to the normal, smallest ``|cos(e, n)|`` (the docstring's
    words); ``rule="projection"``: the longest projection ``|e - (e.n) n|`` onto the tangent plane
    (``|e| sin``: what the code's score computes). Lowest neighbour index on ties.
    """
    out = np.arange(len(nb))
    for i, n in enumerate(nb):
        if n:
            e = s0[n] - s0[i]
            along = e @ n0[i]
            if rule == "angle":
                out[i] = n[int(np.argmin(np.abs(along) / np.linalg.norm(e, axis=-1)))]
            else:
                out[i] = n[int(np.argmax(np.linalg.norm(e - along[:, None] * n0[i], axis=-1)))]
    return out


def np_frames(x: np.ndarray, faces: np.ndarray, neighbour: np.ndarray) -> np.ndarray:
    """``(V, 3, 3)`` frames, columns ``t`` (neighbour edge projected on the tangent plane), ``n x t``, ``n``."""
    n = np_normals(x, faces)
    e = x[neighbour] - x
    t = e - (e * n).sum(-1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    return np.stack([t, np.cross(n, t), n], -1)


def np_weld(bind: np.ndarray) -> np.ndarray:
    """``(V,)`` ids of equal bind positions, numbered by first occurrence (split copies share one id)."""
    ids, seen = np.empty(len(bind), dtype=np.int64), {}
    for i, p in enumerate(map(tuple, bind.tolist())):
        ids[i] = seen.setdefault(p, len(seen))
    return ids


def np_delta_mush(deformer, rotations: np.ndarray, iterations: int, step: float, rule: str) -> np.ndarray:
    """Mancewicz et al. 2014 as documented: ``v_i = S_i + F_i(S) F_i(S0)^T (R_i - S0_i)``, ``(Q, V, 3)``, on the
    mesh graph with split copies (equal bind positions) as one vertex, their positions averaged."""
    idx = deformer.weight_indices.numpy()
    w = deformer.weight_values.double().numpy()
    bind = deformer.bind_vertices.double().numpy()
    ids = np_weld(bind)
    U = int(ids.max()) + 1
    faces = ids[deformer.faces.numpy()]
    nb = np_neighbours(faces, U)

    def weld(x: np.ndarray) -> np.ndarray:  # (V, 3) -> (U, 3): the mean of each vertex's copies
        out = np.zeros((U, 3))
        np.add.at(out, ids, x)
        return out / np.bincount(ids, minlength=U)[:, None]

    rest = np_lbs(bind, np_skin_matrices(deformer, deformer.skeleton.rest_pose(1).double().numpy()), idx, w)[0]
    s0 = np_smooth(weld(rest), nb, iterations, step)
    neighbour = np_tangent_neighbour(s0, np_normals(s0, faces), nb, rule)
    deltas = np.einsum("vab,va->vb", np_frames(s0, faces, neighbour)[ids], rest - s0[ids])  # F(S0)^T (R - S0)
    posed = np_lbs(bind, np_skin_matrices(deformer, rotations), idx, w)
    out = np.zeros_like(posed)
    for q in range(len(posed)):
        s = np_smooth(weld(posed[q]), nb, iterations, step)
        out[q] = s[ids] + np.einsum("vab,vb->va", np_frames(s, faces, neighbour)[ids], deltas)
    return out


def _delta_mush_poses(d, rng: np.random.Generator) -> np.ndarray:
    """Rest, animation frames and moderate random bends (relative to rest) of every joint: ``(Q, J, 4)``."""
    rel = rng.normal(size=(4, d.num_joints, 3)) * 0.4
    half = np.linalg.norm(rel, axis=-1, keepdims=True)
    rel_q = np.concatenate([np.sin(half) * rel / half, np.cos(half)], -1)
    rest_q = d.skeleton.rest_rotations.double().numpy()
    return np.concatenate([_pose_batch(d, rng, 0), np_qmul(rest_q[None], rel_q)])


@pytest.mark.parametrize("rule", ["projection"])
@pytest.mark.parametrize(("iterations", "step"), [(10, 0.5), (3, 1.0)])
def test_delta_mush_gltf_matches_numpy_reference(iterations: int, step: float, rule: str) -> None:
    path = ASSETS / "RiggedSimple.glb"
    d = load_gltf(path, deformer="delta_mush", dtype=torch.float64, iterations=iterations, step=step)
    poses = _delta_mush_poses(d, np.random.default_rng(2))
    ref = np_delta_mush(d, poses, iterations, step, rule)
    got = d(torch.from_numpy(poses)).numpy()
    err = np.abs(got - ref).max()
    assert err < TOL, f"Delta Mush ({rule} tangent rule) vs numpy reference: max abs error {err:.3g} >= {TOL}"
    # the rest pose gives back the rest mesh, and the smoothing moved the mesh (the deltas matter)
    assert np.abs(got[0] - d.rest_vertices().numpy()).max() < 1e-9
    assert np.abs(np_smooth(ref, np_neighbours(d.faces.numpy(), d.num_vertices), iterations, step) - ref).max() > 1e-3


def test_delta_mush_gltf_keeps_split_vertices_together() -> None:
    d = load_gltf(ASSETS / "RiggedSimple.glb", deformer="delta_mush", dtype=torch.float64)
    bind = d.bind_vertices.numpy()
    key = np.unique(bind.round(9), axis=0, return_inverse=True)[1].ravel()
    i, j = np.nonzero((key[:, None] == key[None, :]) & np.triu(np.ones((len(key),) * 2, bool), 1))
    assert len(i) > 0, "RiggedSimple.glb: expected split (coincident) vertices"
    got = d(torch.from_numpy(_delta_mush_poses(d, np.random.default_rng(3)))).numpy()
    gap = np.abs(got[:, i] - got[:, j]).max()
    assert gap < 1e-6, f"Delta Mush opens the seams of split vertices: gap {gap:.3g}"
