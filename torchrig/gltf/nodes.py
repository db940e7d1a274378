"""glTF node tree walks and node transforms, torch-free (spec section 3.5 "Nodes and Hierarchy").

:func:`node_parents` (tree and cycle checks), :func:`node_levels` (depth from the scene roots, for
batched global transforms), :func:`node_vector` (a checked ``translation``/``rotation``/``scale``/
``matrix``). The two numpy rotation helpers (:func:`quat_to_matrix_np`, :func:`trs_np`) exist because
this layer, like a game engine, must not import torch; all other rotation math lives in
:mod:`torchrig.rotations`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from torchrig.gltf.reader import GltfFile, get, is_int

__all__ = ["node_parents", "node_levels", "node_vector", "node_trs_vectors", "node_local", "quat_to_matrix_np",
           "trs_np"]  # fmt: skip


def quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of xyzw quaternions ``(..., 4)`` (normalised first)."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    m = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return np.stack(m, -1).reshape(q.shape[:-1] + (3, 3))


def trs_np(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``T @ R @ S`` of ``(..., 3)``, ``(..., 4)``, ``(..., 3)`` (broadcast): ``(..., 4, 4)``."""
    r = quat_to_matrix_np(q) * s[..., None, :]
    shape = np.broadcast_shapes(r.shape[:-2], t.shape[:-1])
    m = np.zeros(shape + (4, 4))
    m[..., :3, :3] = r
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def node_parents(f: GltfFile) -> list[int]:
    """Parent node of every node (-1 for roots); refuses bad children, shared children, cycles."""
    nodes = f.items("nodes")
    parent = [-1] * len(nodes)
    for i, node in enumerate(nodes):
        children = get(node, "children", [])
        if not isinstance(children, list):
            raise f.error(f"node {i}: children must be an array of node indices, got {children!r}")
        for c in children:
            if not is_int(c) or not 0 <= c < len(nodes):
                raise f.error(f"node {i}: child {c!r} does not exist ({len(nodes)} nodes)")
            if parent[c] != -1 or c == i:
                raise f.error(f"node {c} has several parents ({parent[c]} and {i}): not a tree")
            parent[c] = i
    rooted: set[int] = set()  # nodes whose chain of parents is known to end at a root: O(nodes) overall
    for i in range(len(nodes)):
        chain, seen, p = [], set(), i
        while p != -1 and p not in rooted:
            if p in seen:
                raise f.error(f"cycle in the node hierarchy: nodes {chain[chain.index(p) :] + [p]}")
            chain.append(p)
            seen.add(p)
            p = parent[p]
        rooted.update(chain)
    return parent


def node_levels(f: GltfFile, parent: list[int]) -> tuple[list[np.ndarray], np.ndarray]:
    """Nodes by depth below the default scene's roots: ``(levels, depth)``; depth -1 = not in the scene.

    ``levels[k]`` ``(n_k,)`` holds the nodes at depth ``k``; globals follow level by level as
    ``G = G_parent @ L`` (roots: ``G = L``).
    """
    n = len(parent)
    scenes = f.items("scenes")
    scene = get(f.doc, "scene", 0)
    if scenes:
        if not is_int(scene) or not 0 <= scene < len(scenes):
            raise f.error(f"scene {scene!r} does not exist ({len(scenes)} scenes)")
        roots = get(scenes[scene], "nodes", [])
        if not isinstance(roots, list) or not all(is_int(r) and 0 <= r < n for r in roots):
            raise f.error(f"scene {scene}: nodes must be indices in [0, {n}), got {roots!r}")
        if any(parent[r] != -1 for r in roots):
            raise f.error(f"scene {scene}: a root node {roots} has a parent")
    else:
        roots = [i for i in range(n) if parent[i] < 0]
    depth = np.full(n, -1, dtype=np.int64)
    children: list[list[int]] = [[] for _ in range(n)]
    for i, p in enumerate(parent):
        if p >= 0:
            children[p].append(i)
    levels, frontier = [], sorted(set(roots))
    while frontier:
        depth[frontier] = len(levels)
        levels.append(np.asarray(frontier, dtype=np.int64))
        frontier = [c for i in frontier for c in children[i]]
    return levels, depth


def node_vector(f: GltfFile, i: int, key: str, n: int, default: list[float]) -> np.ndarray:
    """Node ``i``'s ``key`` (``translation`` 3, ``rotation`` 4, ``scale`` 3, ``matrix`` 16) as finite float64."""
    value = get(f.items("nodes")[i], key)
    if value is None:
        return np.array(default, dtype=np.float64)
    ok = isinstance(value, list | tuple) and all(isinstance(x, int | float) for x in value)
    arr = np.asarray(value, dtype=np.float64) if ok else np.zeros(0)
    if arr.shape != (n,) or not np.isfinite(arr).all():
        raise f.error(f"node {i}: {key} must be {n} finite numbers, got {value!r}")
    return arr


def node_trs_vectors(f: GltfFile, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Node ``i``'s ``(translation (3,), rotation (4,) unit xyzw, scale (3,))`` with the spec defaults."""
    t = node_vector(f, i, "translation", 3, [0.0, 0.0, 0.0])
    q = node_vector(f, i, "rotation", 4, [0.0, 0.0, 0.0, 1.0])
    s = node_vector(f, i, "scale", 3, [1.0, 1.0, 1.0])
    norm = np.linalg.norm(q)
    if norm < 1e-6:
        raise f.error(f"node {i}: rotation {q.tolist()} is not a unit quaternion")
    return t, q / norm, s


def node_local(f: GltfFile, i: int) -> np.ndarray:
    """Local transform ``(4, 4)`` of node ``i``: its ``matrix`` (column-major in the file) or ``T @ R @ S``."""
    node: Any = f.items("nodes")[i]
    if get(node, "matrix") is not None:
        return node_vector(f, i, "matrix", 16, []).reshape(4, 4).T
    return trs_np(*node_trs_vectors(f, i))
