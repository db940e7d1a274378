"""glTF node hierarchy: parents (tree and cycle checks), rest TRS and globals, skeleton parents and order."""

from __future__ import annotations

import heapq
from collections import Counter

import numpy as np
import torch

from torchrig.gltf.nodes import node_parents, node_trs_vectors, node_vector
from torchrig.gltf.reader import GltfFile, get
from torchrig.rotations import matrix_to_quat, trs_to_matrix

__all__ = ["Hierarchy", "node_trs", "node_name", "joint_names", "topological_order", "skeleton_parents"]


def node_trs(f: GltfFile, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local rest ``(t (3,), q (4,), s (3,))`` of node ``i`` (a ``matrix`` is decomposed)."""
    node = f.doc.nodes[i]
    if get(node, "matrix") is not None:
        m = node_vector(f, i, "matrix", 16, []).reshape(4, 4).T  # glTF matrices are column-major
        a = m[:3, :3]
        s = np.linalg.norm(a, axis=0)
        if (s < 1e-12).any():
            raise f.error(f"node {i}: matrix has a zero scale")
        if np.linalg.det(a) < 0:
            s[0] = -s[0]  # a reflection: one negative scale
        q = matrix_to_quat(torch.from_numpy(a / s)).numpy()
        back = trs_to_matrix(*(torch.from_numpy(x) for x in (m[:3, 3], q, s))).numpy()
        if np.abs(back - m).max() > 1e-5 * max(1.0, np.abs(m).max()) or np.abs(m[3] - [0, 0, 0, 1]).max() > 1e-6:
            raise f.error(f"node {i}: matrix is not a translation-rotation-scale (shear or projection)")
        return m[:3, 3].copy(), q, s
    return node_trs_vectors(f, i)


class Hierarchy:
    """Parents and memoised rest globals of all nodes."""

    def __init__(self, f: GltfFile) -> None:
        self.f = f
        self.parent = node_parents(f)
        self._local: dict[int, np.ndarray] = {}
        self._global: dict[int, np.ndarray] = {}

    def local(self, i: int) -> np.ndarray:
        if i not in self._local:
            t, q, s = (torch.from_numpy(x) for x in node_trs(self.f, i))
            self._local[i] = trs_to_matrix(t, q, s).numpy()
        return self._local[i]

    def globl(self, i: int) -> np.ndarray:
        if i == -1:
            return np.eye(4)
        chain = []  # ancestors without a memoised global, walked without recursion (deep hierarchies)
        while i != -1 and i not in self._global:
            chain.append(i)
            i = self.parent[i]
        glob = np.eye(4) if i == -1 else self._global[i]
        for n in reversed(chain):
            glob = self._global[n] = glob @ self.local(n)
        return glob


def node_name(f: GltfFile, i: int) -> str:
    return get(f.doc.nodes[i], "name") or f"node_{i}"


def joint_names(f: GltfFile, joints: list[int]) -> list[str]:
    raw = [get(f.doc.nodes[n], "name") or "" for n in joints]
    counts = Counter(raw)
    names: list[str] = []
    taken: set[str] = set()
    for i, name in enumerate(raw):
        name = f"joint_{i}" if not name else (f"{name}_{i}" if counts[name] > 1 else name)
        while name in taken:
            name = f"{name}_"
        names.append(name)
        taken.add(name)
    return names


def topological_order(parents: list[int]) -> list[int]:
    """A stable topological order of a forest given by ``parents`` (skin indices, -1 roots)."""
    children: dict[int, list[int]] = {}
    for j, p in enumerate(parents):
        children.setdefault(p, []).append(j)
    heap = list(children.get(-1, []))
    heapq.heapify(heap)
    order = []
    while heap:
        j = heapq.heappop(heap)
        order.append(j)
        for c in children.get(j, []):
            heapq.heappush(heap, c)
    return order


def skeleton_parents(f: GltfFile, h: Hierarchy, joints: list[int]) -> tuple[list[int], list[int]]:
    """Per skin joint: parent skin index (-1 for roots) and, for roots, the node above them."""
    index = {n: k for k, n in enumerate(joints)}
    parents, above = [], []
    for n in joints:
        p, between = h.parent[n], []
        while p != -1 and p not in index:
            between.append(p)
            p = h.parent[p]
        if p == -1:
            parents.append(-1)
            above.append(h.parent[n])
            continue
        for b in between:
            if np.abs(h.local(b) - np.eye(4)).max() > 1e-6:
                raise f.error(
                    f"joint {node_name(f, n)!r} hangs below joint {node_name(f, p)!r} through the non-joint "
                    f"node {node_name(f, b)!r}, which has a non-identity transform: not supported "
                    "(a pose holds one local rotation per joint)"
                )
        parents.append(index[p])
        above.append(-2)
    return parents, above
