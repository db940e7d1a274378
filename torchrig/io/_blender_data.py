"""Blender data to arrays: matrices, rotations, actions, vertex-group weights (for :mod:`torchrig.io.blender`).

Each function takes Blender objects (``bpy`` types) already loaded and returns numpy arrays; it imports no
Blender module itself. Rotations go through :mod:`torchrig.rotations` (xyzw).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from torchrig.rotations import matrix_to_quat, quat_conjugate, quat_multiply, quat_standardize

__all__ = ["matrix", "quat_of", "qmul", "qconj", "orthonormal", "animates_bones", "vertex_weights"]


def matrix(m) -> np.ndarray:
    """A Blender matrix (``mathutils.Matrix``) as a float64 ``(4, 4)`` array."""
    return np.array([list(row) for row in m], dtype=np.float64)


def quat_of(matrix3: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(..., 4)`` xyzw (w >= 0) of ``(..., 3, 3)`` rotation matrices."""
    return quat_standardize(matrix_to_quat(torch.from_numpy(np.asarray(matrix3, dtype=np.float64)))).numpy()


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of xyzw quaternions ``(..., 4)`` (:func:`torchrig.rotations.quat_multiply`)."""
    return quat_multiply(torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b, dtype=torch.float64)).numpy()


def qconj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion) of xyzw quaternions ``(..., 4)``."""
    return quat_conjugate(torch.as_tensor(q, dtype=torch.float64)).numpy()


def orthonormal(m3: np.ndarray) -> np.ndarray:
    """The rotation of ``(..., 3, 3)`` matrices (their scale divided out per column)."""
    return m3 / np.linalg.norm(m3, axis=-2, keepdims=True)


def animates_bones(action, names: set[str]) -> bool:
    """Whether an action has an F-curve on a pose bone of ``names`` (slotted actions and the older API)."""
    paths: list[str] = []
    if hasattr(action, "layers"):
        for layer in action.layers:
            for strip in layer.strips:
                for bag in getattr(strip, "channelbags", []):
                    paths.extend(fc.data_path for fc in bag.fcurves)
    if not paths and hasattr(action, "fcurves"):
        paths = [fc.data_path for fc in action.fcurves]
    return any(p.startswith('pose.bones["') and p.split('"')[1] in names for p in paths)


def vertex_weights(me, groups: dict[int, int], path: Path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(V, K)`` joint indices and weights from the vertex groups ``groups`` (group index -> joint), normalised."""
    rows: list[list[tuple[int, float]]] = []
    for v in me.vertices:
        rows.append([(groups[g.group], g.weight) for g in v.groups if g.group in groups and g.weight > 0])
    K = max(1, max((len(r) for r in rows), default=0))
    V = len(rows)
    wj = np.zeros((V, K), dtype=np.int64)
    wv = np.zeros((V, K), dtype=np.float64)
    unweighted = 0
    for i, r in enumerate(rows):
        if not r:
            wv[i, 0] = 1.0  # joint 0, the (first) root
            unweighted += 1
            continue
        r.sort(key=lambda x: -x[1])
        total = sum(w for _, w in r)
        for k, (j, w) in enumerate(r):
            wj[i, k], wv[i, k] = j, w / total
    if unweighted:
        warnings.warn(
            f"{path}: mesh object {name!r}: {unweighted} of {V} vertices are in no deforming bone's vertex group; "
            "their starting weight is the root joint's",
            stacklevel=4,
        )
    return wj, wv
