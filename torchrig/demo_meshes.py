"""Procedural closed meshes and smooth skin weights for the built-in demo rigs (numpy, deterministic).

- :func:`tube`: a closed capsule-like tube swept along a polyline (rounded ends, poles);
- :func:`y_tube`: a closed, watertight branching ("pair of pants") tube: a trunk that forks into two;
- :func:`merge`: several meshes as one (each component stays closed);
- :func:`segment_weights`: smooth LBS weights from the distances to bone segments (<= K influences,
  summing to one);
- :func:`closed_mesh_volume`: the enclosed volume of closed meshes, batched, in torch.

All builders return ``(vertices (V, 3) float64, faces (F, 3) int64)`` with outward (counter-clockwise)
faces, and every edge shared by exactly two faces.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from torchrig.errors import InputError
from torchrig.skinning import top_k_weights

__all__ = ["tube", "y_tube", "merge", "segment_distances", "segment_weights", "closed_mesh_volume"]

Mesh = tuple[np.ndarray, np.ndarray]


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perpendicular(t: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to the unit vector ``t (3,)``."""
    e = np.eye(3)[int(np.argmin(np.abs(t)))]
    return _normalize(e - (e @ t) * t)


def _transport_frames(path: np.ndarray, normal: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """Tangents, normals, binormals ``(R, 3)`` along a polyline (parallel transport, no twist)."""
    t = _normalize(np.gradient(path, axis=0))
    n = np.empty_like(t)
    n[0] = _perpendicular(t[0]) if normal is None else _normalize(normal - (normal @ t[0]) * t[0])
    for i in range(1, len(t)):
        n[i] = _normalize(n[i - 1] - (n[i - 1] @ t[i]) * t[i])
    return t, n, np.cross(t, n)


def _strips(rings: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Triangles joining consecutive rings of vertex indices (a ring of length 1 is a pole)."""
    faces = []
    for a, b in zip(rings[:-1], rings[1:], strict=True):
        if len(a) == 1:  # fan from a pole below the ring
            faces.append(np.stack([np.full(len(b), a[0]), np.roll(b, -1), b], 1))
        elif len(b) == 1:  # fan to a pole above the ring
            faces.append(np.stack([a, np.roll(a, -1), np.full(len(a), b[0])], 1))
        else:
            if len(a) != len(b):
                raise InputError(f"rings must have the same length, got {len(a)} and {len(b)}")
            a1, b1 = np.roll(a, -1), np.roll(b, -1)
            faces += [np.stack([a, a1, b1], 1), np.stack([a, b1, b], 1)]
    return faces


def tube(
    path: np.ndarray,
    radii: np.ndarray | float,
    sections: int = 16,
    caps: int = 3,
    normal: np.ndarray | None = None,
) -> Mesh:
    """A closed tube around the polyline ``path (R, 3)`` with per-point ``radii (R,)`` and rounded ends.

    Each end is closed by ``caps`` extra rings on a quarter circle and a pole, so the result is a
    watertight capsule-like surface. ``normal`` fixes where ring vertex 0 points (default: any).

    Returns:
        ``vertices (R * sections + 2 * caps * sections + 2, 3)``, ``faces (F, 3)``.
    """
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) < 2:
        raise InputError(f"tube: path must have shape (R >= 2, 3), got {path.shape}")
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (len(path),))
    t, n, b = _transport_frames(path, normal)
    theta = 2 * np.pi * np.arange(sections) / sections
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]

    def ring(c, r, nn, bb):
        return c + r * (cos * nn + sin * bb)

    beta = np.pi / 2 * np.arange(1, caps + 1) / (caps + 1)
    centers, rads, frame = [], [], []
    for bt in beta[::-1]:  # start cap, from the pole outwards
        centers.append(path[0] - t[0] * radii[0] * np.sin(bt))
        rads.append(radii[0] * np.cos(bt))
        frame.append(0)
    centers += list(path)
    rads += list(radii)
    frame += list(range(len(path)))
    for bt in beta:  # end cap, towards the pole
        centers.append(path[-1] + t[-1] * radii[-1] * np.sin(bt))
        rads.append(radii[-1] * np.cos(bt))
        frame.append(len(path) - 1)
    verts = [path[0] - t[0] * radii[0]]
    verts += [ring(c, r, n[f], b[f]) for c, r, f in zip(centers, rads, frame, strict=True)]
    verts.append(path[-1] + t[-1] * radii[-1])
    vertices = np.concatenate([np.atleast_2d(v) for v in verts])
    nr = len(centers)
    rings = [np.array([0])] + [1 + i * sections + np.arange(sections) for i in range(nr)]
    rings.append(np.array([1 + nr * sections]))
    return vertices, np.concatenate(_strips(rings)).astype(np.int64)


def y_tube(
    trunk_length: float = 1.0,
    radius: float = 0.2,
    branch_length: float = 1.0,
    branch_radius: float = 0.15,
    branch_angle: float = math.radians(35.0),
    sections: int = 16,
    seam: int = 4,
    trunk_rings: int = 12,
    branch_rings: int = 14,
    caps: int = 2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed, watertight Y: a trunk along +y from the origin that forks into two tubes.

    The trunk's top ring (``sections`` vertices, even) is split in two halves which, together with
    ``seam - 1`` shared crotch vertices, form the first ring of each branch (``sections / 2 + seam``
    vertices); the branches then round off into circles of ``branch_radius`` and go on along
    ``(+-sin a, cos a, 0)`` for ``branch_length``, with rounded ends.

    Returns:
        ``vertices (V, 3)``, ``faces (F, 3)``, ``branch_starts (2, 3)``: where each branch's axis starts
        (first the +x branch, then the -x one); branch ``i`` ends at
        ``branch_starts[i] + branch_length * (+-sin a, cos a, 0)``.
    """
    if sections % 2 or seam < 2:
        raise InputError(f"y_tube: sections must be even and seam >= 2, got {sections}, {seam}")
    N, m, r = sections, sections // 2, radius
    # trunk rings: right-handed about +y (vertex 0 at +z, then towards +x) so faces point outwards
    theta = 2 * np.pi * np.arange(N) / N
    around = np.stack([np.sin(theta), np.zeros(N), np.cos(theta)], 1)
    up = np.array([0.0, 1.0, 0.0])
    beta = np.pi / 2 * np.arange(1, caps + 1) / (caps + 1)
    verts = [np.array([[0.0, -r, 0.0]])]
    for bt in beta[::-1]:
        verts.append(-up * r * np.sin(bt) + r * np.cos(bt) * around)
    for y in np.linspace(0.0, trunk_length, trunk_rings):
        verts.append(up * y + r * around)
    rings = [np.array([0])] + [1 + i * N + np.arange(N) for i in range(caps + trunk_rings)]
    top = rings[-1]
    count = 1 + (caps + trunk_rings) * N
    # crotch seam from +z to -z over the fork, arched upwards
    z = r * (1 - 2 * np.arange(1, seam) / seam)
    seam_v = np.stack([np.zeros(seam - 1), trunk_length + 0.5 * r * np.sqrt(1 - (z / r) ** 2), z], 1)
    seam_idx = count + np.arange(seam - 1)
    verts.append(seam_v)
    count += seam - 1
    faces = _strips(rings)
    starts = []
    for side in (1.0, -1.0):
        if side > 0:  # +x half, back along the seam from -z to +z
            first = np.concatenate([top[: m + 1], seam_idx[::-1]])
        else:  # -x half (and vertex 0), then the seam from +z to -z
            first = np.concatenate([top[m:], top[:1], seam_idx])
        allv = np.concatenate(verts)
        d = np.array([side * math.sin(branch_angle), math.cos(branch_angle), 0.0])
        c0 = np.array([side * 0.45 * r, trunk_length + 0.15 * r, 0.0])
        starts.append(c0)
        nb = np.array([0.0, 0.0, 1.0])
        bb = np.cross(d, nb)
        rel = allv[first] - c0
        psi = np.arctan2(rel @ bb, rel @ nb)
        circle = np.cos(psi)[:, None] * nb + np.sin(psi)[:, None] * bb  # (n_b, 3) unit directions
        branch = [first]
        for tt in branch_length * np.arange(1, branch_rings + 1) / branch_rings:
            w = min(1.0, tt / (0.35 * branch_length))
            w = w * w * (3 - 2 * w)  # smoothstep from the split ring to a circle
            verts.append(c0 + tt * d + (1 - w) * rel + w * branch_radius * circle)
            branch.append(count + np.arange(len(first)))
            count += len(first)
        end = c0 + branch_length * d
        for bt in beta:
            verts.append(end + d * branch_radius * np.sin(bt) + branch_radius * np.cos(bt) * circle)
            branch.append(count + np.arange(len(first)))
            count += len(first)
        verts.append((end + d * branch_radius)[None])
        branch.append(np.array([count]))
        count += 1
        faces += _strips(branch)
    return np.concatenate(verts), np.concatenate(faces).astype(np.int64), np.stack(starts)


def merge(meshes: Sequence[Mesh]) -> Mesh:
    """Concatenate meshes into one ``(vertices, faces)`` (faces re-indexed)."""
    vs, fs, offset = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + offset)
        offset += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def segment_distances(vertices: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Distance ``(V, B)`` from every vertex ``(V, 3)`` to every segment ``starts (B, 3) -> ends (B, 3)``."""
    ab = ends - starts  # (B, 3)
    ap = vertices[:, None, :] - starts[None]  # (V, B, 3)
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-30), 0.0, 1.0)
    return np.linalg.norm(ap - t[..., None] * ab, axis=-1)


def segment_weights(
    vertices: np.ndarray,
    starts: np.ndarray,
    ends: np.ndarray,
    sigma: float,
    allowed: np.ndarray | None = None,
    max_influences: int = 4,
    cutoff: float = 1e-4,
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth LBS weights: a softmax of ``-distance / sigma`` to each bone's segment.

    Bone ``b`` is the segment ``starts[b] -> ends[b]``; across a joint the weight passes smoothly
    from one bone to the next over a length of about ``sqrt(2 r sigma)`` (``r`` the distance to the
    axis). Weights under ``cutoff`` are dropped, the ``max_influences`` largest are kept and
    renormalised. ``allowed (V, B)`` bool restricts which bones a vertex may use.

    Returns:
        ``indices (V, K)`` int64, ``values (V, K)`` float64 with ``K <= max_influences`` (columns that
        are zero for every vertex are dropped), non-negative, each row summing to one.
    """
    d = segment_distances(vertices, starts, ends)
    if allowed is not None:
        d = np.where(allowed, d, np.inf)
    logits = -(d - d.min(1, keepdims=True)) / sigma
    w = np.exp(logits)
    w /= w.sum(1, keepdims=True)
    idx, val = top_k_weights(torch.from_numpy(w), max_influences, eps=cutoff)
    keep = int((val > 0).sum(1).max())
    return idx[:, :keep].numpy(), val[:, :keep].numpy()


def closed_mesh_volume(vertices: Tensor, faces: Tensor) -> Tensor:
    """Enclosed volume of closed, outward-oriented meshes: ``(...)`` from ``vertices (..., V, 3)``.

    Divergence theorem: ``sum_f v0 . (v1 x v2) / 6`` over the faces ``(F, 3)``.
    """
    a, b, c = (vertices[..., faces[:, i], :] for i in range(3))
    return (a * torch.cross(b, c, dim=-1)).sum((-1, -2)) / 6.0
