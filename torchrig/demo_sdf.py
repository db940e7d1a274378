"""Closed, welded surfaces of implicit shapes for the character demos (numpy, deterministic, no extra dependency).

A character's body is the zero set of a signed distance function (negative inside): a smooth union
(:func:`smooth_min`) of tapered capsules (:func:`sdf_capsule`) and ellipsoids (:func:`sdf_ellipsoid`).
:func:`marching_tetrahedra` samples it on a regular grid, splits every cube into the six Kuhn
tetrahedra (all sharing the cube's main diagonal, so neighbouring cubes agree on every shared face)
and cuts each tetrahedron along the linear interpolant of its four corner values. The result is a
closed 2-manifold: every surface edge lies in one tetrahedron face, which exactly two tetrahedra
share. One vertex per grid edge the surface crosses, so the mesh is welded by construction (no two
vertices share a position); grid values closer to zero than ``snap * h`` are pushed away from it so
that no vertex lands on (or next to) a grid node.
"""

from __future__ import annotations

from itertools import permutations

import numpy as np

from torchrig.errors import InputError

__all__ = ["sdf_capsule", "sdf_ellipsoid", "smooth_min", "smooth_union", "marching_tetrahedra"]


def sdf_capsule(p: np.ndarray, a, b, ra: float, rb: float) -> np.ndarray:
    """Distance-like field ``(N,)`` of a capsule from ``a (3,)`` to ``b (3,)``, radius ``ra`` -> ``rb``.

    ``|p - c(t)| - r(t)`` with ``c(t)`` the closest point of the segment and ``r`` linear in ``t``
    (exact for ``ra = rb``; a smooth, 1-Lipschitz-ish field otherwise). ``p``: ``(N, 3)``.
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-30), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - (ra + t * (rb - ra))


def sdf_ellipsoid(p: np.ndarray, centre, radii) -> np.ndarray:
    """Approximate signed distance ``(N,)`` to an axis-aligned ellipsoid: ``(|(p - c) / r| - 1) min(r)``."""
    r = np.asarray(radii, float)
    return (np.linalg.norm((p - np.asarray(centre, float)) / r, axis=1) - 1.0) * float(r.min())


def smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (blend width ``k``): ``min(a, b) - h^2 k / 4``, ``h = max(k - |a - b|, 0) / k``."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


def smooth_union(fields: list[np.ndarray], k: float) -> np.ndarray:
    """Smooth union of several fields ``(N,)`` (folded left to right)."""
    out = fields[0]
    for f in fields[1:]:
        out = smooth_min(out, f, k)
    return out


# Kuhn triangulation of the unit cube: corners as bit offsets (x, y, z), one tetrahedron per axis order
_CORNERS = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)])
_TETS = []
for _perm in permutations(range(3)):
    _path, _o = [0], np.zeros(3, int)
    for _ax in _perm:
        _o = _o.copy()
        _o[_ax] = 1
        _path.append(int(_o[0] * 4 + _o[1] * 2 + _o[2]))
    _TETS.append(_path)
_TETS = np.array(_TETS)  # (6, 4) corner ids


def _case_table() -> dict[int, list[list[tuple[int, int]]]]:
    """Per inside-mask (4 bits) of a tetrahedron: its triangles, each as 3 (inside, outside) corner pairs."""
    table = {}
    for code in range(1, 15):
        ins = [i for i in range(4) if code >> i & 1]
        out = [i for i in range(4) if not code >> i & 1]
        if len(ins) == 1:
            tris = [[(ins[0], o) for o in out]]
        elif len(ins) == 3:
            tris = [[(i, out[0]) for i in ins]]
        else:  # a quad on edges ia, ib, jb, ja (consecutive ones share a tetrahedron face)
            (i, j), (a, b) = ins, out
            tris = [[(i, a), (i, b), (j, b)], [(i, a), (j, b), (j, a)]]
        table[code] = tris
    return table


_TABLE = _case_table()


def marching_tetrahedra(values: np.ndarray, origin, h: float, snap: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """The closed surface ``values = 0`` of a field sampled on a grid (negative inside).

    Args:
        values: ``(nx, ny, nz)`` field at the nodes ``origin + h * (i, j, k)``; it must be positive on
            the grid's boundary (the surface may not touch it).
        origin: ``(3,)`` position of node ``(0, 0, 0)``; h: grid spacing.
        snap: values with ``|f| < snap * h`` are set to ``+-snap * h`` (keeps vertices off the nodes).

    Returns:
        ``vertices (V, 3)`` float64, ``faces (F, 3)`` int64, counter-clockwise seen from outside.
    """
    f = np.asarray(values, dtype=np.float64)
    if f.ndim != 3 or min(f.shape) < 2:
        raise InputError(f"marching_tetrahedra: values must have shape (nx, ny, nz) with each >= 2, got {f.shape}")
    border = np.concatenate([f[[0, -1]].ravel(), f[:, [0, -1]].ravel(), f[:, :, [0, -1]].ravel()])
    if (border <= 0).any():
        raise InputError("marching_tetrahedra: the surface reaches the grid's boundary; enlarge the grid")
    eps = snap * h
    f = np.where(np.abs(f) < eps, np.where(f < 0, -eps, eps), f)
    nx, ny, nz = f.shape
    strides = np.array([ny * nz, nz, 1])
    flat = f.ravel()
    # cubes the surface crosses (corner values of both signs)
    base = np.stack(np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), np.arange(nz - 1), indexing="ij"), -1)
    base = base.reshape(-1, 3) @ strides
    corner_ids = base[:, None] + _CORNERS @ strides  # (C, 8)
    cv = flat[corner_ids]
    cross = (cv < 0).any(1) & (cv > 0).any(1)
    corner_ids = corner_ids[cross]
    N = flat.size
    keys, inner, outer = [], [], []
    for tet in _TETS:
        ids = corner_ids[:, tet]  # (C, 4) node ids
        inside = flat[ids] < 0
        code = (inside * (1 << np.arange(4))).sum(1)
        for c, tris in _TABLE.items():
            sel = ids[code == c]
            if not len(sel):
                continue
            ins = sel[:, [i for i in range(4) if c >> i & 1]]
            outs = sel[:, [i for i in range(4) if not c >> i & 1]]
            for tri in tris:
                a = np.stack([sel[:, i] for i, _ in tri], 1)
                b = np.stack([sel[:, o] for _, o in tri], 1)
                keys.append(np.minimum(a, b) * N + np.maximum(a, b))
                inner.append(ins)
                outer.append(outs)
    key = np.concatenate(keys)  # (F, 3) edge keys
    uniq, faces = np.unique(key, return_inverse=True)
    faces = faces.reshape(-1, 3).astype(np.int64)
    na, nb = uniq // N, uniq % N
    fa, fb = flat[na], flat[nb]
    pa = np.stack(np.unravel_index(na, f.shape), 1) * h
    pb = np.stack(np.unravel_index(nb, f.shape), 1) * h
    verts = np.asarray(origin, float) + pa + (fa / (fa - fb))[:, None] * (pb - pa)
    # orient: the normal must point from the tetrahedron's inside corners to its outside corners
    grid_pos = lambda ids: np.stack(np.unravel_index(ids, f.shape), -1) * h  # noqa: E731
    up = np.concatenate([grid_pos(o).mean(1) - grid_pos(i).mean(1) for i, o in zip(inner, outer, strict=True)])
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    flip = (np.cross(v1 - v0, v2 - v0) * up).sum(1) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return verts, faces
