"""Top-K non-negative least-squares re-solve of all skin weights against fixed bone transforms.

The last step of the strongest peer pipeline (Dem Bones with the skeleton locked + a Lasso controller
+ one weight re-solve): once the controller predicts the helpers' transforms, the weights that were
fitted to Dem Bones' *per-pose* helper transforms are re-solved against the *predicted* ones, so the
rig is consistent with what runs at runtime.

Per vertex ``i`` (independent problems), with ``A_i`` the ``(3 Q, B)`` matrix whose column ``b``
stacks ``M_qb [u_i; 1]`` over the training poses (``M_qb`` the ``B = J + H`` skinning matrices):

    min_w |A_i w - y_i|^2 + lam_i (1^T w - 1)^2,   w >= 0,

over the vertex's candidate bones (the bones its ``rings``-ring neighbourhood already uses), solved by
:func:`scipy.optimize.nnls` on the Cholesky factor of the ``(C, C)`` Gram matrix ``A_i^T A_i + lam_i 1 1^T``
(never on the ``3 Q`` rows). The ``K`` largest weights are kept, the problem is solved again on them,
and the weights are renormalised to sum to one. A vertex keeps its old weights when the new ones do
not lower its training error, so the re-solve never raises the training error.

The Gram matrices come from ``P_bc = sum_q M_qb[:3]^T M_qc[:3]`` ``(B, B, 4, 4)`` and ``r_ib = sum_q
M_qb[:3]^T y_qi`` ``(V, B, 4)``: ``G_i[b, c] = u_i^T P_bc u_i``, ``g_i[b] = u_i^T r_ib`` (homogeneous ``u``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchrig.deformers.base import pose_chunks
from torchrig.errors import InputError
from torchrig.skinning import check_sparse_weights

__all__ = ["ResolveResult", "resolve_weights", "vertex_adjacency", "weight_normal_equations"]


def vertex_adjacency(faces: Tensor, V: int):
    """Symmetric vertex adjacency ``(V, V)`` of a triangle mesh ``faces (F, 3)`` (scipy CSR, self loops included)."""
    from scipy.sparse import coo_matrix  # lazy: scipy stays out of `import torchrig.refine`

    f = faces.numpy()
    a = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]], np.repeat(np.arange(V)[:, None], 2, 1)])
    a = np.concatenate([a, a[:, ::-1]])
    return coo_matrix((np.ones(len(a)), (a[:, 0], a[:, 1])), shape=(V, V)).tocsr()


@dataclass
class ResolveResult:
    """What :func:`resolve_weights` returns.

    Attributes:
        weight_indices, weight_values: ``(V, K)`` new weights (non-negative, rows summing to one).
        rmse_before, rmse_after: training RMSE (over poses and vertices) of the old and new weights.
        changed: number of vertices whose weights were replaced.
        seconds: wall time.
    """

    weight_indices: Tensor
    weight_values: Tensor
    rmse_before: float
    rmse_after: float
    changed: int
    seconds: float


def weight_normal_equations(bind_vertices: Tensor, transforms: Tensor, targets: Tensor) -> tuple[Tensor, ...]:
    """Per-vertex normal equations of the weights: ``G (V, B, B)``, ``g (V, B)``, ``yy (V,)`` (float64).

    ``|A_i w - y_i|^2 = w^T G_i w - 2 g_i^T w + yy_i`` for bind vertices ``(V, 3)``, skinning matrices
    ``transforms (Q, B, 4, 4)`` and targets ``(Q, V, 3)``.
    """
    u = torch.cat([bind_vertices, torch.ones_like(bind_vertices[:, :1])], 1).double()  # (V, 4)
    m = transforms[..., :3, :].double()  # (Q, B, 3, 4)
    y = targets.double()
    P = torch.einsum("qbra,qcrd->bcad", m, m)  # (B, B, 4, 4)
    V, B = u.shape[0], m.shape[1]
    r = torch.zeros(V, B, 4, dtype=torch.float64, device=m.device)
    yy = torch.zeros(V, dtype=torch.float64, device=m.device)
    for c in pose_chunks(m.shape[0], V * B):
        r += torch.einsum("qbra,qvr->vba", m[c], y[c])
        yy += (y[c] ** 2).sum((0, 2))
    G = torch.einsum("va,bcad,vd->vbc", u, P, u)
    g = torch.einsum("vba,va->vb", r, u)
    return G, g, yy


def _candidates(indices: Tensor, values: Tensor, faces: Tensor, num_bones: int, rings: int) -> np.ndarray:
    """``(V, B)`` bool: the bones used by a vertex or by any vertex within ``rings`` edges of it."""
    V = indices.shape[0]
    used = np.zeros((V, num_bones))
    rows = np.repeat(np.arange(V), indices.shape[1])
    on = values.reshape(-1).numpy() > 0
    used[rows[on], indices.reshape(-1).numpy()[on]] = 1.0
    if rings:
        adj = vertex_adjacency(faces, V)  # self loops included: each product grows the set by one ring
        for _ in range(rings):
            used = adj @ used
    return used > 0


def _sse(W: Tensor, G: Tensor, g: Tensor, yy: Tensor) -> Tensor:
    """``(V,)`` training squared error ``w_i^T G_i w_i - 2 g_i^T w_i + yy_i`` of dense weights ``W (V, B)``."""
    return torch.einsum("vb,vbc,vc->v", W, G, W) - 2 * (g * W).sum(1) + yy


def _nnls_sum_one(G: np.ndarray, g: np.ndarray, lam: float) -> np.ndarray:
    """``argmin_{w >= 0} w^T G w - 2 g^T w + lam (1^T w - 1)^2`` through scipy's NNLS on a Cholesky factor."""
    from scipy.optimize import nnls  # lazy: scipy stays out of `import torchrig.refine`

    n = len(g)
    H = G + lam * np.ones((n, n)) + 1e-12 * max(np.trace(G) / n, 1e-300) * np.eye(n)
    rhs = g + lam
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:  # semi-definite: an eigen-factor instead
        ev, vec = np.linalg.eigh(H)
        L = vec * np.sqrt(np.clip(ev, 0.0, None))
    # |L^T w - z|^2 with L z = rhs equals w^T H w - 2 rhs^T w + const
    z = np.linalg.lstsq(L, rhs, rcond=None)[0]
    w, _ = nnls(L.T, z, maxiter=50 * n)
    return w


def resolve_weights(
    bind_vertices: Tensor,
    faces: Tensor,
    transforms: Tensor,
    targets: Tensor,
    weight_indices: Tensor,
    weight_values: Tensor,
    max_influences: int = 4,
    rings: int = 1,
    sum_weight: float = 1e3,
) -> ResolveResult:
    """Re-solve every vertex's weights by top-K NNLS against fixed ``transforms`` (see the module docstring).

    Args:
        bind_vertices: ``(V, 3)``; faces: ``(F, 3)`` (the candidate neighbourhoods).
        transforms: ``(Q, B, 4, 4)`` skinning matrices of all bones (joints, then helpers) per training pose.
        targets: ``(Q, V, 3)`` training vertices.
        weight_indices, weight_values: ``(V, K0)`` current weights over the ``B`` bones.
        max_influences: ``K``, non-zero weights per vertex after the re-solve.
        rings: candidate bones come from the vertex's ``rings``-ring neighbourhood (0: its own bones).
        sum_weight: penalty of ``(1^T w - 1)^2``, relative to the mean diagonal of the vertex's Gram matrix.

    Returns:
        A :class:`ResolveResult` (weights in ``weight_values``' dtype, ``K`` columns).
    """
    t0 = time.perf_counter()
    V, B = bind_vertices.shape[0], transforms.shape[1]
    if transforms.dim() != 4 or transforms.shape[2:] != (4, 4):
        raise InputError(f"resolve_weights: transforms must have shape (Q, B, 4, 4), got {tuple(transforms.shape)}")
    if targets.shape != (transforms.shape[0], V, 3):
        raise InputError(f"resolve_weights: targets must have shape ({transforms.shape[0]}, {V}, 3), "
                         f"got {tuple(targets.shape)}")  # fmt: skip
    if int(max_influences) != max_influences or max_influences < 1:
        raise InputError(f"resolve_weights: max_influences must be an integer >= 1, got {max_influences!r}")
    check_sparse_weights(bind_vertices, weight_indices, weight_values, B)
    # the normal equations where the data lives (a GPU builds them fast), then the per-vertex NNLS on the CPU (scipy)
    G, g, yy = (x.cpu() for x in weight_normal_equations(bind_vertices, transforms, targets))
    old = torch.zeros(V, B, dtype=torch.float64).scatter_add_(1, weight_indices.cpu(), weight_values.cpu().double())
    err_old = _sse(old, G, g, yy)
    cand = _candidates(weight_indices.cpu(), weight_values.cpu(), faces.cpu(), B, rings)
    Gn, gn = G.numpy(), g.numpy()
    K = int(max_influences)
    new = old.numpy().copy()
    for i in range(V):
        c = np.nonzero(cand[i])[0]
        Gi, gi = Gn[i][np.ix_(c, c)], gn[i][c]
        lam = sum_weight * max(float(np.trace(Gi)) / len(c), 1e-30)
        w = _nnls_sum_one(Gi, gi, lam)
        if np.count_nonzero(w) > K:  # keep the K largest and solve again on them
            c = c[np.argsort(-w, kind="stable")[:K]]
            w = _nnls_sum_one(Gn[i][np.ix_(c, c)], gn[i][c], lam)
        s = w.sum()
        if s <= 0:
            continue
        row = np.zeros(B)
        row[c] = w / s
        new[i] = row
    new_t = torch.from_numpy(new)
    err_new = _sse(new_t, G, g, yy)
    better = err_new < err_old
    final = torch.where(better[:, None], new_t, old)
    err = torch.where(better, err_new, err_old)
    val, idx = final.topk(min(K, B), dim=1)
    val = val / val.sum(1, keepdim=True)
    if K > B:  # fewer bones than slots: the padding slots hold bone 0 at weight 0 (the rig's convention)
        val = torch.cat([val, val.new_zeros(V, K - B)], dim=1)
        idx = torch.cat([idx, idx.new_zeros(V, K - B)], dim=1)
    n = transforms.shape[0] * V
    return ResolveResult(
        weight_indices=idx.to(weight_indices.device),
        weight_values=val.to(weight_values),
        rmse_before=float(torch.sqrt(err_old.clamp(min=0).sum() / n)),
        rmse_after=float(torch.sqrt(err.clamp(min=0).sum() / n)),
        changed=int(better.sum()),
        seconds=time.perf_counter() - t0,
    )
