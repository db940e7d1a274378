"""Candidate helper regions from a clustering of the residual (``fit.insertion_clusters``).

Dem Bones initialises its bones by clustering vertices by their motion; here the vertices with the largest error are
clustered by their residual trajectories ``r_i = (y_qi - p_qi)_q`` (what the current fit misses, over all poses),
so that each cluster is a set of vertices that one new bone moving them alike could fix, wherever they lie on the
mesh. The clusters are candidate regions beside the greedy worst-vertex ones of
:func:`torchrig.fit.insertion.choose_insertion`, scored the same way.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["residual_clusters"]


def residual_clusters(
    residual: Tensor,
    vertex_sse: Tensor,
    num_clusters: int,
    min_size: int,
    max_size: int,
    lock: Tensor | None = None,
    max_vertices: int = 2000,
    dims: int = 16,
    iterations: int = 20,
) -> list[Tensor]:
    """Vertex index sets ``(N_c,)`` of up to ``num_clusters`` clusters of the worst vertices' residual trajectories.

    1. the ``max_vertices`` vertices with the largest ``vertex_sse (V,)`` (locked ones excluded) are taken;
    2. their residuals ``residual (Q, V, 3)``, as rows of length ``3Q``, are projected on their ``dims`` leading
       principal directions (no centring: a residual of zero stays at the origin);
    3. k-means, weighted by each vertex's squared error, from deterministic farthest-point seeds (the worst vertex
       first), ``iterations`` Lloyd steps;
    4. clusters with fewer than ``min_size`` vertices are dropped; larger than ``max_size`` keep their worst
       ``max_size`` vertices.

    The result does not depend on the random state. Returns the clusters, worst total error first.
    """
    err = vertex_sse.to(torch.float64)
    if lock is not None:
        err = err.masked_fill(lock, 0.0)
    M = min(int(max_vertices), int((err > 0).sum()))
    if M < max(min_size, 2) or num_clusters < 1:
        return []
    top = torch.topk(err, M).indices
    X = residual[:, top].to(torch.float64).permute(1, 0, 2).reshape(M, -1)  # (M, 3Q)
    q = min(int(dims), *X.shape)
    Vh = torch.linalg.svd(X, full_matrices=False).Vh
    Z = X @ Vh[:q].T  # (M, q)
    w = err[top]
    k = min(int(num_clusters), M)
    centres = [0]  # the worst vertex (topk is sorted)
    dist = ((Z - Z[0]) ** 2).sum(1)
    for _ in range(1, k):
        nxt = int(torch.argmax(dist * w))
        if float(dist[nxt]) <= 0:
            break
        centres.append(nxt)
        dist = torch.minimum(dist, ((Z - Z[nxt]) ** 2).sum(1))
    C = Z[centres].clone()
    for _ in range(int(iterations)):  # Lloyd: each centre the error-weighted mean of its vertices (kept if empty)
        labels = torch.cdist(Z, C).argmin(1)
        mass = torch.zeros(C.shape[0], dtype=w.dtype, device=w.device).index_add_(0, labels, w)
        sums = torch.zeros_like(C).index_add_(0, labels, w[:, None] * Z)
        C = torch.where(mass[:, None] > 0, sums / mass.clamp(min=1e-300)[:, None], C)
    labels = torch.cdist(Z, C).argmin(1)
    out = []
    for c in range(C.shape[0]):
        members = torch.nonzero(labels == c)[:, 0]  # sorted by error, worst first (topk order)
        if members.numel() < min_size:
            continue
        members = members[: int(max_size)]
        out.append((float(w[members].sum()), top[members]))
    out.sort(key=lambda x: -x[0])
    return [region for _, region in out]
