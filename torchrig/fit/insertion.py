"""Incremental helper insertion (Mukai 2018, section 4.3): where a new helper bone goes and how it starts.

After a round of the SSDS fit converges, the vertex with the largest error seeds a region (its
1-ring, grown ring by ring to a minimum size); per training pose, the closed-form similarity
(:func:`torchrig.fit.umeyama.similarity_transform`) mapping the region's bind vertices onto their
targets initialises the new helper's skinning matrix, which is converted to the helper's local
TRS relative to its parent joint.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchrig.errors import InputError
from torchrig.fit.data import FitData
from torchrig.fit.ssds_config import SSDSConfig
from torchrig.fit.umeyama import similarity_transform
from torchrig.rotations import matrix_to_trs, quat_identity

__all__ = [
    "RegionRule",
    "Ownership",
    "InsertionScene",
    "grow_region",
    "region_parent",
    "helper_initialisation",
    "blend_gain",
    "choose_insertion",
    "mirror_map",
    "mirror_pair",
    "owned_by",
]


@dataclass(frozen=True)
class RegionRule:
    """How an insertion region grows around its seed vertex (:func:`grow_region`).

    Attributes:
        min_size: rings are added while the region has fewer vertices than this.
        error_ratio: beyond ``min_size``, rings are added while their mean error is at least this fraction of
            the seed's (default 0.5).
        max_size: a region never exceeds this many vertices (default None: no limit).
    """

    min_size: int
    error_ratio: float = 0.5
    max_size: int | None = None

    @classmethod
    def from_config(cls, cfg: SSDSConfig, num_vertices: int) -> RegionRule:
        """The fit's rule: ``region_vertices``, ``region_error_ratio``, ``region_max_fraction`` of ``num_vertices``."""
        max_size = max(cfg.region_vertices, int(cfg.region_max_fraction * num_vertices))
        return cls(cfg.region_vertices, cfg.region_error_ratio, max_size)


@dataclass(frozen=True)
class Ownership:
    """Which joint a vertex depends on: the dependency matrix when given, else the current weights.

    Attributes:
        num_joints: ``J``.
        dependency: ``(V, J)`` dependency matrix, or None.
        indices, values: ``(V, K)`` the current sparse weights over ``J + H`` bones (used without a dependency
            matrix; each helper's weight is credited to its parent joint).
        helper_parents: ``(H,)`` the helpers' parent joints.
    """

    num_joints: int
    dependency: Tensor | None = None
    indices: Tensor | None = None
    values: Tensor | None = None
    helper_parents: Tensor | None = None


@dataclass(frozen=True)
class InsertionScene:
    """What :func:`choose_insertion` looks at: the mesh, the targets and the current fit.

    Attributes:
        vertex_sse: ``(V,)`` current per-vertex squared error over the training poses.
        edges: ``(E, 2)`` mesh edges.
        bind_vertices: ``(V, 3)``.
        targets: ``(Q, V, 3)``.
        current: ``(Q, V, 3)`` the current predictions.
        lock: ``(V,)`` vertices that cannot take a helper (never seeds), or None.
    """

    vertex_sse: Tensor
    edges: Tensor
    bind_vertices: Tensor
    targets: Tensor
    current: Tensor
    lock: Tensor | None = None


def grow_region(seed: int, edges: Tensor, num_vertices: int, rule: RegionRule, error: Tensor | None = None) -> Tensor:
    """Vertex indices ``(N,)`` of ``seed``'s 1-ring, grown by whole rings around it.

    Rings are added while the region has fewer than ``rule.min_size`` vertices, then, if per-vertex
    ``error (V,)`` is given, while the newest ring's mean error is at least ``rule.error_ratio`` times
    the seed's (so the region covers the error blob whatever the mesh resolution). Growth also
    stops when the connected component is exhausted or the region would exceed ``rule.max_size``.

    Args:
        seed: the seed vertex.
        edges: ``(E, 2)`` undirected mesh edges.
        num_vertices: ``V``.
    """
    if not 0 <= seed < num_vertices:
        raise InputError(f"grow_region: seed {seed} not in [0, {num_vertices})")
    min_size, error_ratio = rule.min_size, rule.error_ratio
    max_size = num_vertices if rule.max_size is None else max(int(rule.max_size), 1)
    inside = torch.zeros(num_vertices, dtype=torch.bool, device=edges.device)
    inside[seed] = True
    a, b = edges[:, 0], edges[:, 1]
    ring = 0
    while True:
        grow = inside.clone()
        grow[b[inside[a]]] = True
        grow[a[inside[b]]] = True
        new = grow & ~inside
        n_new = int(new.sum())
        if n_new == 0 or (ring >= 1 and int(grow.sum()) > max_size):
            break
        if ring >= 1 and int(inside.sum()) >= min_size:
            if error is None or float(error[new].mean()) < error_ratio * float(error[seed]):
                break
        inside = grow
        ring += 1
    return torch.nonzero(inside)[:, 0]


def dilate(mask: Tensor, edges: Tensor, rings: int) -> Tensor:
    """``mask (V, N)`` bool grown by ``rings`` mesh rings along ``edges (E, 2)``, per column: ``(V, N)``."""
    a, b = edges[:, 0], edges[:, 1]
    out = mask.to(torch.float32)
    for _ in range(int(rings)):
        out = out.index_add(0, b, out[a]).index_add(0, a, out[b]).clamp_(max=1.0)  # one ring, both directions
    return out > 0


def _credit_helpers(idx: Tensor, num_joints: int, helper_parents: Tensor | None) -> Tensor:
    """Bone indices ``idx`` over ``J + H`` bones with each helper ``J + h`` replaced by its parent joint."""
    if helper_parents is None or not helper_parents.numel():
        return idx
    hp = helper_parents.to(idx.device)
    return torch.where(idx >= num_joints, hp[(idx - num_joints).clamp(min=0, max=hp.numel() - 1)], idx)


def region_parent(region: Tensor, owner: Ownership) -> int:
    """The joint the region ``(N,)`` depends on most: ``argmax_j sum_{i in region} dep_ij``.

    ``dep`` is the dependency matrix ``(V, J)`` when given, else the current sparse weights
    ``(V, K)`` over ``J + H`` bones with each helper's weight credited to its parent joint.
    """
    num_joints, dependency, helper_parents = owner.num_joints, owner.dependency, owner.helper_parents
    weight_indices, weight_values = owner.indices, owner.values
    if dependency is not None:
        if dependency.dim() != 2 or dependency.shape[1] != num_joints:
            raise InputError(f"region_parent: dependency must be (V, {num_joints}), got {tuple(dependency.shape)}")
        return int(dependency[region].sum(0).argmax())
    if weight_indices is None or weight_values is None:
        raise InputError("region_parent: give a dependency matrix or the current weights")
    idx, w = _credit_helpers(weight_indices[region], num_joints, helper_parents), weight_values[region]
    score = torch.zeros(num_joints, dtype=w.dtype, device=w.device).index_add_(0, idx.reshape(-1), w.reshape(-1))
    return int(score.argmax())


def helper_initialisation(
    d: FitData, region: Tensor, parent: int, rigid: bool = False
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Rest translation and per-pose local TRS of a helper fitted to the vertices ``region (N,)``.

    Per pose ``q``, ``X_q = [s R | t]`` is the similarity (rigid if ``rigid``) with
    ``X_q v_i ~= y_qi`` over the region. The helper has rest TRS ``R0 = T(c_p)``, ``c_p`` the
    region's bind centroid in the parent's frame (``IBM_p c``), so ``IBM_h = inv(R0) IBM_p``;
    its skinning matrix ``inv(mesh) G_qp L_q IBM_h = X_q`` gives the local transform
    ``L_q = inv(G_qp) mesh X_q inv(IBM_p) R0``, split into TRS.

    Args:
        d: the fit's data (bind vertices, targets, joint globals, inverse bind and mesh transforms).
        region: the region's vertices.
        parent: parent joint index.
        rigid: fit a rigid transform (scale 1).

    Returns:
        ``rest_translation (3,)``, ``t (Q, 3)``, ``q (Q, 4)``, ``s (Q, 3)``.
    """
    region_vertices = d.v[region]
    targets = d.Y[region].reshape(region.numel(), d.Q, 3).transpose(0, 1)  # (Q, N, 3)
    joint_globals, inverse_bind, mesh_transform = d.G, d.ibm, d.mesh_transform
    dt = region_vertices.dtype
    src = region_vertices.to(torch.float64)
    dst = targets.to(torch.float64)
    scale, R, t = similarity_transform(src[None], dst, with_scale=not rigid)
    Q = dst.shape[0]
    X = torch.eye(4, dtype=torch.float64, device=src.device).repeat(Q, 1, 1)
    X[:, :3, :3] = scale[:, None, None] * R
    X[:, :3, 3] = t
    ibm_p = inverse_bind[parent].to(torch.float64)
    centroid = torch.cat([src.mean(0), torch.ones(1, dtype=torch.float64, device=src.device)])
    c_p = (ibm_p @ centroid)[:3]
    R0 = torch.eye(4, dtype=torch.float64, device=src.device)
    R0[:3, 3] = c_p
    G = joint_globals[:, parent].to(torch.float64)
    L = torch.linalg.inv(G) @ mesh_transform.to(torch.float64) @ X @ torch.linalg.inv(ibm_p) @ R0
    lt, lq, ls = matrix_to_trs(L)
    if rigid:
        ls = torch.ones_like(ls)
    lq = torch.where(torch.isfinite(lq).all(-1, keepdim=True), lq, quat_identity(Q, dtype=lq.dtype, device=lq.device))
    return c_p.to(dt), lt.to(dt), lq.to(dt), ls.clamp(min=1e-6).to(dt)


def _dominant_joint(owner: Ownership, num_vertices: int) -> Tensor:
    """Per vertex, the joint it depends on most ``(V,)`` (helpers credited to their parents)."""
    if owner.dependency is not None:
        return owner.dependency.argmax(1)
    idx = _credit_helpers(owner.indices, owner.num_joints, owner.helper_parents)
    values = owner.values
    dense = torch.zeros(num_vertices, owner.num_joints, dtype=values.dtype, device=values.device)
    return dense.scatter_add_(1, idx, values).argmax(1)


def owned_by(owner: Ownership, num_vertices: int, joints: list[int]) -> Tensor:
    """``(V,)`` bool: the vertices that depend most on one of ``joints`` (helpers credited to their parents)."""
    dominant = _dominant_joint(owner, num_vertices)
    return torch.isin(dominant, torch.as_tensor(joints, dtype=dominant.dtype, device=dominant.device))


def blend_gain(current: Tensor, helper: Tensor, targets: Tensor) -> Tensor:
    """Per vertex, the SSE a new bone can remove by a blend weight ``alpha in [0, 1]`` alone: ``(N,)``.

    With ``p_qi`` the current prediction and ``h_qi`` the new bone's, vertex ``i`` becomes
    ``(1 - a) p_qi + a h_qi``; ``sum_q |y - p - a (h - p)|^2`` is minimised in closed form at
    ``a* = clamp(<y - p, h - p> / |h - p|^2, 0, 1)`` (sums over the poses), and the gain is
    ``sum_q |y - p|^2`` minus that minimum. All three arguments are ``(Q, N, 3)``.
    """
    r, d = targets - current, helper - current
    num, den = (r * d).sum((0, 2)), (d * d).sum((0, 2))
    a = torch.where(den > 0, num / den.clamp(min=1e-300), torch.zeros_like(num)).clamp(0.0, 1.0)
    return 2 * a * num - a * a * den


def choose_insertion(
    scene: InsertionScene,
    owner: Ownership,
    rule: RegionRule,
    num_candidates: int,
    rigid: bool = False,
    score: Callable[[Tensor, int], float] | None = None,
    mirror: Tensor | None = None,
    exclude: Sequence[int] = (),
    extra: Sequence[Tensor] = (),
) -> dict:
    """Where the next helper goes, looking at the whole mesh: the best of several candidate regions.

    Candidates are picked greedily over the whole body: the vertex with the largest error seeds a
    region (:func:`grow_region`); then every vertex that depends mostly on the same joint as that
    region (:func:`region_parent`), and the region itself, is excluded, and the next largest error
    seeds the next candidate, so at most one candidate per joint region and candidates spread over
    the body. Each candidate is scored by a one-step helper fit: the per-pose similarity of the
    region (:func:`torchrig.fit.umeyama.similarity_transform`) as the new bone, and the SSE it
    removes from the region's vertices with the best blend weight per vertex (:func:`blend_gain`).
    The candidate with the largest gain wins (ties within 1e-9 relative go to the earlier one). ``score`` replaces
    that one-step score (e.g. the gain through a controller on held-back poses); with ``mirror`` every candidate's
    mirror image (the region grown from the mirror vertex of its seed, a left/right counterpart) is tried too,
    unless that vertex is already excluded. A region whose parent is in ``exclude`` is not a candidate (its vertices
    and its joint's are excluded all the same, and it does not count toward ``num_candidates``); only when every
    region has such a parent does the first of them win.

    Args:
        scene: the mesh, the targets and the current fit.
        owner: which joint each vertex depends on (:func:`region_parent`).
        rule: how each candidate's region grows (:func:`grow_region`).
        num_candidates: candidate regions tried (1: the worst vertex's region, the paper's rule).
        rigid: score rigid helpers (no scale).
        score: ``f(region (N,), parent) -> gain`` (default: the one-step fit above).
        mirror: ``(V,)`` each vertex's mirror image (:func:`mirror_map`), or None.
        exclude: parent joints no candidate may have (those of rejected helpers).
        extra: further candidate regions ``(N,)`` (e.g. :func:`torchrig.fit.clusters.residual_clusters`), scored the
            same way after the greedy ones (their ``seed`` is their worst vertex).

    Returns:
        ``{"seed": int, "region": (N,) long, "parent": int, "gain": float, "candidates": list of
        (seed, parent, gain)}``.
    """
    bind_vertices, targets, current, vertex_sse = scene.bind_vertices, scene.targets, scene.current, scene.vertex_sse
    V = bind_vertices.shape[0]
    err = vertex_sse.to(torch.float64).clone()
    if scene.lock is not None:
        err = err.masked_fill(scene.lock, -1.0)
    excluded = {int(j) for j in exclude}
    dominant = _dominant_joint(owner, V) if num_candidates > 1 or excluded else None
    tried = []
    best, first_excluded = None, None

    def consider(seed: int) -> bool:
        nonlocal first_excluded
        region = grow_region(seed, scene.edges, V, rule, vertex_sse)
        parent = region_parent(region, owner)
        if parent in excluded:
            if first_excluded is None:
                first_excluded = {"seed": seed, "region": region, "parent": parent, "gain": 0.0}
            err[region] = -1.0
            err[dominant == parent] = -1.0
            return False
        record(seed, region, parent, 0.0 if num_candidates <= 1 and not extra else region_score(region, parent))
        err[region] = -1.0
        if dominant is not None:
            err[dominant == parent] = -1.0
        return True

    def record(seed: int, region: Tensor, parent: int, gain: float) -> None:
        nonlocal best
        tried.append((seed, parent, gain))
        if best is None or gain > best["gain"] * (1 + 1e-9):
            best = {"seed": seed, "region": region, "parent": parent, "gain": gain}

    def region_score(region: Tensor, parent: int) -> float:
        if score is not None:
            return float(score(region, parent))
        src = bind_vertices[region].to(torch.float64)
        dst = targets[:, region].to(torch.float64)
        scale, R, t = similarity_transform(src[None], dst, with_scale=not rigid)
        h = (scale[:, None, None] * R) @ src.T + t[..., None]  # (Q, 3, N)
        return float(blend_gain(current[:, region].to(torch.float64), h.transpose(1, 2), dst).sum())

    found = 0
    while found < max(1, int(num_candidates)):
        if float(err.max()) <= 0 and (tried or first_excluded is not None):
            break
        seed = int(err.argmax())
        found += consider(seed)
        if mirror is not None and num_candidates > 1 and float(err[int(mirror[seed])]) >= 0:  # not excluded yet
            consider(int(mirror[seed]))
    for region in extra:
        region = region.to(torch.long)
        parent = region_parent(region, owner)
        if parent in excluded or region.numel() == 0:
            continue
        record(int(region[vertex_sse[region].argmax()]), region, parent, region_score(region, parent))
    best = best if best is not None else first_excluded
    best["candidates"] = tried
    return best


def mirror_pair(
    last_region: Tensor,
    mirror: Tensor,
    lock: Tensor,
    vertex_sse: Tensor,
    owner: Ownership,
    helper_parents: Tensor,
    exclude: Sequence[int] = (),
) -> tuple[int, Tensor, int] | None:
    """The region for the left/right counterpart of the last helper (``fit.insertion_pairs``), or None.

    The counterpart's region is the mirror image of the last helper's region (its vertices' mirror images, the locked
    ones left out) and its parent the joint that image depends on most (:func:`region_parent`). It is returned only
    when that joint is another than the last helper's parent (the region is not on the plane of symmetry), is not in
    ``exclude`` and has fewer helpers than the last helper's parent, so every left helper gets one right helper and
    no more.

    Args:
        last_region: ``(N,)`` the vertices of the last helper's insertion region.
        mirror: ``(V,)`` each vertex's mirror image (:func:`mirror_map`).
        lock: ``(V,)`` bool, vertices whose weights stay fixed.
        vertex_sse: ``(V,)`` each vertex's current squared error (the seed is the region's worst vertex).
        owner: which joint each vertex depends on.
        helper_parents: ``(H,)`` the parent joint of every helper so far, the last one last.
        exclude: joints no helper may have (those of rejected helpers).

    Returns:
        ``(seed, region (M,), parent)`` or None.
    """
    if helper_parents.numel() == 0:
        return None
    region = torch.unique(mirror[last_region])
    region = region[~lock[region]]
    if region.numel() == 0:
        return None
    parent, last = region_parent(region, owner), int(helper_parents[-1])
    counts = torch.bincount(helper_parents.cpu(), minlength=max(parent, last) + 1)
    if parent == last or parent in {int(j) for j in exclude} or int(counts[parent]) >= int(counts[last]):
        return None
    return int(region[vertex_sse[region].argmax()]), region, parent


def mirror_map(vertices: Tensor, tolerance: float = 0.02) -> Tensor | None:
    """Each vertex's mirror image ``(V,)`` across the mesh's plane of symmetry, or None if it has none.

    The planes tried are those through the bounding box's centre normal to each axis; a plane counts when the
    reflected vertices lie, at the 90th percentile, within ``tolerance`` bbox diagonals of a vertex (a modelled
    character is seldom exactly symmetric). The plane with the smallest such distance wins; each vertex maps to
    the vertex nearest to its reflection. ``vertices (V, 3)``.
    """
    v = vertices.to(torch.float64)
    lo, hi = v.min(0).values, v.max(0).values
    diag = float(torch.linalg.norm(hi - lo))
    if diag <= 0:
        return None
    best, best_d = None, tolerance * diag
    for axis in range(3):
        r = v.clone()
        r[:, axis] = (lo[axis] + hi[axis]) - r[:, axis]
        near, dist = _nearest(r, v)
        d90 = float(torch.quantile(dist, 0.9))
        if d90 <= best_d:
            best, best_d = near, d90
    return best


def _nearest(points: Tensor, vertices: Tensor, chunk: int = 2048) -> tuple[Tensor, Tensor]:
    """Index ``(N,)`` and distance ``(N,)`` of the nearest of ``vertices (V, 3)`` to each of ``points (N, 3)``."""
    idx, dist = [], []
    for i in range(0, points.shape[0], chunk):
        d = torch.cdist(points[i : i + chunk], vertices)
        m = d.min(1)
        idx.append(m.indices)
        dist.append(m.values)
    return torch.cat(idx), torch.cat(dist)
