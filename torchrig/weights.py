"""Sparse skin weights: softmax over each vertex's top-K logits, chosen from a per-vertex candidate set.

Each vertex ``i`` has ``C`` candidate bones ``candidates[i] (C,)`` (``C > K``, typically
``min(B, 2K)``) with logits ``z_i (C,)``. Its weights are

    w_i = softmax(z_i restricted to S_i),   S_i = the K largest valid logits of vertex i,

and exactly zero on every other bone. Non-negativity, partition of unity and at most ``K``
non-zeros therefore hold by construction, for any logits.

Logits outside ``S_i`` get no gradient through the top-K weights, so a weights step has two
stages (see :mod:`torchrig.fit.steps`): optimise over *all* ``C`` candidates
(:meth:`SparseWeights.candidate_weights`), then keep the top ``K`` and refine on that support
(``support=`` argument); between steps the non-support candidates are re-selected. The fitter's
default step solves both stages exactly (a per-vertex QP on the simplex) and stores the result
as logits ``log w`` with exact zeros (:func:`support_logits`), so :meth:`SparseWeights.forward`
reproduces it; its LBFGS/Adam alternative optimises the logits themselves. Invalid candidate
slots (``valid == False``: fewer bones than slots) never carry weight.

Vertices in ``lock`` keep their weights: their logits are detached in every forward pass (no
gradient reaches them) and the fitter never changes their candidates.

Pure functions: :func:`sparse_softmax`, :func:`mesh_edges`, :func:`laplacian_smoothness`,
:func:`proximity_weights`. The module :class:`SparseWeights` only owns the logits and buffers.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from torchrig.errors import InputError

__all__ = [
    "SparseWeights",
    "sparse_softmax",
    "mesh_edges",
    "laplacian_smoothness",
    "proximity_weights",
    "bone_segments",
    "support_logits",
]

#: logit given to masked-out slots: ``exp`` of it underflows to exactly 0 in float32 and float64
_MASKED = -1e30


def _check_vc(name: str, x: Tensor, V: int, C: int) -> None:
    if tuple(x.shape) != (V, C):
        raise InputError(f"{name}: expected shape ({V}, {C}) (V, C), got {tuple(x.shape)}")


def sparse_softmax(
    logits: Tensor,
    candidates: Tensor,
    valid: Tensor,
    k: int,
    support: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Sparse weights from candidate logits: softmax over the top-``k`` valid logits of each row.

    Args:
        logits: ``(V, C)`` candidate logits.
        candidates: ``(V, C)`` long bone index of each candidate slot.
        valid: ``(V, C)`` bool, slots that may carry weight (each row needs at least one).
        k: number of influences ``K`` (``<= C``).
        support: optional ``(V, C)`` bool; when given, the softmax runs over exactly these slots
            (``valid & support``) instead of the top ``k``, and the result has ``C`` columns.

    Returns:
        ``indices (V, K)`` long and ``values (V, K)`` (``(V, C)`` each when ``support`` is given);
        padding slots (fewer than ``K`` valid candidates) have index 0 and weight exactly 0.
    """
    V, C = logits.shape
    _check_vc("sparse_softmax(candidates)", candidates, V, C)
    _check_vc("sparse_softmax(valid)", valid, V, C)
    if not 1 <= k <= C:
        raise InputError(f"sparse_softmax: need 1 <= k <= C={C}, got k={k}")
    z = logits.masked_fill(~valid, _MASKED)
    if support is not None:
        _check_vc("sparse_softmax(support)", support, V, C)
        keep = valid & support
        z = z.masked_fill(~keep, _MASKED)
        w = torch.softmax(z, dim=1) * keep
        return torch.where(keep, candidates, torch.zeros_like(candidates)), w
    top, pos = torch.topk(z, k, dim=1)
    keep = valid.gather(1, pos)
    w = torch.softmax(top.masked_fill(~keep, _MASKED), dim=1) * keep
    idx = torch.where(keep, candidates.gather(1, pos), torch.zeros_like(pos))
    return idx, w


def mesh_edges(faces: Tensor, num_vertices: int | None = None) -> Tensor:
    """Unique undirected edges ``(E, 2)`` (``a < b``, sorted) of a triangle mesh ``faces (F, 3)``."""
    if faces.dim() != 2 or faces.shape[1] != 3:
        raise InputError(f"mesh_edges: faces must have shape (F, 3), got {tuple(faces.shape)}")
    f = faces.long()
    e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], dim=0)
    e = torch.sort(e, dim=1).values
    e = e[e[:, 0] != e[:, 1]]
    n = int(num_vertices) if num_vertices is not None else (int(f.max()) + 1 if f.numel() else 0)
    key = torch.unique(e[:, 0] * max(n, 1) + e[:, 1])
    return torch.stack([key // max(n, 1), key % max(n, 1)], dim=1)


def laplacian_smoothness(indices: Tensor, values: Tensor, edges: Tensor) -> Tensor:
    """Graph-Laplacian smoothness ``sum_{(a,b) in edges} ||w_a - w_b||^2`` of sparse weights (Le & Deng 2014).

    Computed without densifying: ``||w_a - w_b||^2 = |w_a|^2 + |w_b|^2 - 2 w_a . w_b`` with
    ``w_a . w_b = sum_{k,l} w_ak w_bl [idx_ak == idx_bl]`` (``O(E K^2)``); duplicate indices in a
    row are handled (they add up, as in LBS).

    Args:
        indices: ``(V, K)`` long bone indices.
        values: ``(V, K)`` weights.
        edges: ``(E, 2)`` long vertex pairs.

    Returns:
        A scalar (0 for an empty edge list).
    """
    if indices.shape != values.shape or indices.dim() != 2:
        raise InputError(
            f"laplacian_smoothness: indices and values must both be (V, K), got "
            f"{tuple(indices.shape)} and {tuple(values.shape)}"
        )
    if edges.numel() == 0:
        return values.sum() * 0.0
    if edges.dim() != 2 or edges.shape[1] != 2:
        raise InputError(f"laplacian_smoothness: edges must have shape (E, 2), got {tuple(edges.shape)}")

    def dot(ia: Tensor, wa: Tensor, ib: Tensor, wb: Tensor) -> Tensor:
        same = (ia[:, :, None] == ib[:, None, :]).to(wa.dtype)
        return torch.einsum("ek,el,ekl->e", wa, wb, same)

    ia, wa = indices[edges[:, 0]], values[edges[:, 0]]
    ib, wb = indices[edges[:, 1]], values[edges[:, 1]]
    return (dot(ia, wa, ia, wa) + dot(ib, wb, ib, wb) - 2.0 * dot(ia, wa, ib, wb)).sum()


def bone_segments(inverse_bind: Tensor, parents: Tensor) -> tuple[Tensor, Tensor]:
    """Bind-pose bone segments for proximity: ``heads (J, 3)`` and ``tails (J, 3)`` in mesh space.

    Joint ``j`` sits at the origin of ``inv(IBM_j)``; its bone runs to the mean position of its
    children (a leaf's bone continues its parent's direction by half the parent's length, a lone
    root is a point).
    """
    pos = torch.linalg.inv(inverse_bind)[:, :3, 3]
    J = pos.shape[0]
    par = parents.tolist()
    tails = pos.clone()
    for j in range(J):
        kids = [c for c in range(J) if par[c] == j]
        if kids:
            tails[j] = pos[kids].mean(0)
        elif par[j] >= 0:
            tails[j] = pos[j] + 0.5 * (pos[j] - pos[par[j]])
    return pos, tails


def proximity_weights(vertices: Tensor, heads: Tensor, tails: Tensor, power: float = 4.0) -> Tensor:
    """Dense ``(V, B)`` weights ``~ 1 / d_ib^power`` from each vertex to each bone segment, rows summing to 1.

    A fallback initialisation (no source weights, no dependency matrix). ``d_ib`` is the distance
    from vertex ``i (V, 3)`` to the segment ``heads[b] -> tails[b]`` (``(B, 3)`` each), floored at
    1e-6 of the mesh size.
    """
    if vertices.dim() != 2 or vertices.shape[1] != 3:
        raise InputError(f"proximity_weights: vertices must be (V, 3), got {tuple(vertices.shape)}")
    if heads.shape != tails.shape or heads.dim() != 2 or heads.shape[1] != 3:
        raise InputError(
            f"proximity_weights: heads/tails must be (B, 3), got {tuple(heads.shape)}, {tuple(tails.shape)}"
        )
    seg = tails - heads  # (B, 3)
    rel = vertices[:, None, :] - heads[None]  # (V, B, 3)
    L2 = (seg * seg).sum(-1).clamp(min=1e-30)
    t = ((rel * seg).sum(-1) / L2).clamp(0.0, 1.0)
    d = torch.linalg.norm(rel - t[..., None] * seg, dim=-1)
    size = float(torch.linalg.norm(vertices.max(0).values - vertices.min(0).values)) or 1.0
    d = d / size
    w = d.clamp(min=1e-6) ** (-power)
    return w / w.sum(1, keepdim=True)


class SparseWeights(nn.Module):
    """Per-vertex candidate logits; weights = softmax over each vertex's top-``K`` valid logits.

    Args:
        candidates: ``(V, C)`` long bone indices of each vertex's candidate slots.
        logits: ``(V, C)`` initial logits (the trainable parameter).
        k: influences per vertex ``K`` (``<= C``).
        num_bones: current number of bones ``B`` (indices must lie in ``[0, B)``).
        valid: ``(V, C)`` bool usable slots (default all).
        lock: ``(V,)`` bool, vertices whose weights stay fixed (default none).

    Buffers: ``candidates``, ``valid``, ``lock``; parameter: ``logits``.
    """

    def __init__(
        self,
        candidates: Tensor,
        logits: Tensor,
        k: int,
        num_bones: int,
        valid: Tensor | None = None,
        lock: Tensor | None = None,
    ) -> None:
        super().__init__()
        if candidates.dim() != 2:
            raise InputError(f"SparseWeights: candidates must be (V, C), got {tuple(candidates.shape)}")
        V, C = candidates.shape
        _check_vc("SparseWeights(logits)", logits, V, C)
        if not 1 <= k <= C:
            raise InputError(f"SparseWeights: need 1 <= K <= C={C}, got K={k}")
        valid = torch.ones(V, C, dtype=torch.bool, device=candidates.device) if valid is None else valid.bool()
        _check_vc("SparseWeights(valid)", valid, V, C)
        if not bool(valid.any(1).all()):
            raise InputError("SparseWeights: every vertex needs at least one valid candidate")
        lock = torch.zeros(V, dtype=torch.bool, device=candidates.device) if lock is None else lock.bool()
        if tuple(lock.shape) != (V,):
            raise InputError(f"SparseWeights(lock): expected shape ({V},), got {tuple(lock.shape)}")
        if candidates.numel() and (int(candidates[valid].min()) < 0 or int(candidates[valid].max()) >= num_bones):
            raise InputError(f"SparseWeights: candidate bone indices must lie in [0, {num_bones})")
        self.k = int(k)
        self.num_bones = int(num_bones)
        self.register_buffer("candidates", candidates.long().clone())
        self.register_buffer("valid", valid.clone())
        self.register_buffer("lock", lock.clone())
        self.logits = nn.Parameter(logits.clone())

    # ----------------------------------------------------------------------------- construction
    @classmethod
    def from_dense(
        cls,
        prior: Tensor,
        k: int,
        num_candidates: int,
        weights: Tensor | None = None,
        floor: float | None = 1e-3,
        lock: Tensor | None = None,
    ) -> SparseWeights:
        """Candidates = each row's ``C`` largest ``prior (V, B)`` scores; logits from ``weights``.

        Args:
            prior: ``(V, B)`` non-negative scores ranking the candidate bones.
            k: influences ``K``.
            num_candidates: ``C``; slots beyond ``B`` are padding (``valid = False``) until
                :meth:`add_bones` / :meth:`insert_candidate` fill them. ``K`` is clamped to ``C``.
            weights: ``(V, B)`` initial weights (default ``prior``); their top ``K`` per row is the
                initial support and becomes exact (renormalised) softmax weights; every other
                candidate starts at relative weight ``floor``.
            floor: relative weight of non-support candidates (``0 < floor < 1``), or None for
                exact zeros (every row then reproduces ``weights`` exactly, as locked rows always do).
            lock: ``(V,)`` bool locked vertices.
        """
        if prior.dim() != 2:
            raise InputError(f"SparseWeights.from_dense: prior must be (V, B), got {tuple(prior.shape)}")
        V, B = prior.shape
        weights = prior if weights is None else weights
        if tuple(weights.shape) != (V, B):
            raise InputError(f"SparseWeights.from_dense: weights must be ({V}, {B}), got {tuple(weights.shape)}")
        C_total = int(num_candidates)
        if C_total < 1:
            raise InputError(f"SparseWeights.from_dense: num_candidates must be >= 1, got {C_total}")
        C = min(C_total, B)
        k_all = min(int(k), C_total)
        k = min(int(k), C)
        # rank: the top-K positive initial weights first (scores >= 2), then the prior (scores <= 1)
        w = weights.clamp(min=0)
        top_w, top_i = torch.topk(w, k, dim=1)
        p = prior.clamp(min=0)
        score = p / p.amax(1, keepdim=True).clamp(min=1e-30)
        score = score.scatter(1, top_i, torch.where(top_w > 0, 2.0 + top_w, score.gather(1, top_i)))
        cand = torch.topk(score, C, dim=1).indices
        wc = w.gather(1, cand)
        wc = torch.where(score.gather(1, cand) >= 2.0, wc, torch.zeros_like(wc))
        s = wc.sum(1, keepdim=True)
        fallback = torch.zeros_like(wc)
        fallback[:, 0] = 1.0  # no positive weight: all on the best-ranked candidate
        wc = torch.where(s > 0, wc / s.clamp(min=1e-30), fallback)
        lock_ = torch.zeros(V, dtype=torch.bool, device=prior.device) if lock is None else lock.bool()
        if floor is None:
            lock_ = torch.ones_like(lock_)
        logits = support_logits(wc, 1e-3 if floor is None else floor, exact=lock_)
        valid = torch.ones(V, C_total, dtype=torch.bool, device=prior.device)
        if C_total > C:  # padding slots for bones added later
            pad = C_total - C
            cand = torch.cat([cand, torch.zeros(V, pad, dtype=cand.dtype, device=cand.device)], 1)
            logits = torch.cat([logits, torch.full((V, pad), _MASKED, dtype=logits.dtype, device=logits.device)], 1)
            valid[:, C:] = False
        return cls(cand, logits, k_all, B, valid=valid, lock=lock)

    # ----------------------------------------------------------------------------- properties
    @property
    def num_vertices(self) -> int:
        return int(self.candidates.shape[0])

    @property
    def num_candidates(self) -> int:
        return int(self.candidates.shape[1])

    def effective_logits(self) -> Tensor:
        """``(V, C)`` logits with the locked rows detached (no gradient reaches them)."""
        if bool(self.lock.any()):
            return torch.where(self.lock[:, None], self.logits.detach(), self.logits)
        return self.logits

    # ----------------------------------------------------------------------------- weights
    def forward(self, support: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Sparse weights ``(indices (V, K), values (V, K))`` (``(V, C)`` each when ``support`` is given)."""
        return sparse_softmax(self.effective_logits(), self.candidates, self.valid, self.k, support)

    def candidate_weights(self) -> Tensor:
        """``(V, C)`` softmax over *all* valid candidates (stage 1 of a weights step)."""
        return sparse_softmax(self.effective_logits(), self.candidates, self.valid, self.k, self.valid)[1]

    def support(self) -> Tensor:
        """``(V, C)`` bool: the slots of each vertex's top-``K`` valid logits."""
        z = self.logits.detach().masked_fill(~self.valid, _MASKED)
        pos = torch.topk(z, self.k, dim=1).indices
        sup = torch.zeros_like(self.valid).scatter(1, pos, True)
        return sup & self.valid

    def dense(self) -> Tensor:
        """Dense ``(V, B)`` weights (for inspection and tests; not for hot paths)."""
        idx, w = self.forward()
        out = torch.zeros(self.num_vertices, self.num_bones, dtype=w.dtype, device=w.device)
        return out.scatter_add(1, idx, w)

    def smoothness(self, edges: Tensor) -> Tensor:
        """:func:`laplacian_smoothness` of the current top-``K`` weights over ``edges (E, 2)``."""
        idx, w = self.forward()
        return laplacian_smoothness(idx, w, edges)

    # ----------------------------------------------------------------------------- editing
    def add_bones(self, n: int) -> list[int]:
        """Register ``n`` new bones (helpers); returns their indices. No vertex uses them yet."""
        new = list(range(self.num_bones, self.num_bones + int(n)))
        self.num_bones += int(n)
        return new

    @torch.no_grad()
    def set_candidates(self, candidates: Tensor, valid: Tensor, logits: Tensor) -> None:
        """Replace the candidate sets of the *unlocked* vertices (locked rows are kept)."""
        V, C = self.candidates.shape
        for name, x in (("candidates", candidates), ("valid", valid), ("logits", logits)):
            _check_vc(f"SparseWeights.set_candidates({name})", x, V, C)
        ok = valid & ~self.lock[:, None]
        if ok.any() and (int(candidates[ok].min()) < 0 or int(candidates[ok].max()) >= self.num_bones):
            raise InputError(f"SparseWeights.set_candidates: bone indices must lie in [0, {self.num_bones})")
        keep = self.lock[:, None]
        self.candidates.copy_(torch.where(keep, self.candidates, candidates))
        self.valid.copy_(torch.where(keep, self.valid, valid.bool()))
        self.logits.copy_(torch.where(keep, self.logits, logits.to(self.logits)))

    @torch.no_grad()
    def insert_candidate(self, rows: Tensor, bone: int, weight: float) -> None:
        """Give unlocked vertices ``rows (n,)`` candidate ``bone`` with weight ``weight`` in ``(0, 1)``.

        The bone takes an invalid slot if the row has one, else the slot with the lowest logit
        (outside the support when ``C > K``). Its logit is set so that, on the new top-``K``
        support, it carries ``weight`` and the others share ``1 - weight`` in their old ratios
        (the smallest old support weight leaves the support if the bone pushes it out).
        """
        if not 0.0 < weight < 1.0:
            raise InputError(f"SparseWeights.insert_candidate: weight must lie in (0, 1), got {weight}")
        if not 0 <= bone < self.num_bones:
            raise InputError(f"SparseWeights.insert_candidate: bone {bone} not in [0, {self.num_bones})")
        rows = rows.to(self.candidates.device).long()
        rows = rows[~self.lock[rows]]
        if rows.numel() == 0:
            return
        z = self.logits[rows].masked_fill(~self.valid[rows], _MASKED)
        has = (self.candidates[rows] == bone) & self.valid[rows]
        # slot: an existing slot of this bone, else the lowest logit (invalid slots are lowest)
        slot = torch.where(has.any(1), has.float().argmax(1), z.argmin(1))
        z = z.scatter(1, slot[:, None], _MASKED)
        top = torch.topk(z, min(self.k, z.shape[1]) - 1, dim=1).values if self.k > 1 else z[:, :0]
        lse = (
            torch.logsumexp(top, dim=1) if top.shape[1] else torch.zeros(rows.shape[0], dtype=z.dtype, device=z.device)
        )
        new = lse + math.log(weight / (1.0 - weight))
        self.candidates[rows, slot] = bone
        self.valid[rows, slot] = True
        self.logits[rows, slot] = new.to(self.logits.dtype)

    # ----------------------------------------------------------------------------- state
    def state(self) -> dict:
        """Plain dict of tensors and ints (see :meth:`from_state`)."""
        return {
            "candidates": self.candidates.clone(),
            "valid": self.valid.clone(),
            "lock": self.lock.clone(),
            "logits": self.logits.detach().clone(),
            "k": self.k,
            "num_bones": self.num_bones,
        }

    @classmethod
    def from_state(cls, d: dict) -> SparseWeights:
        return cls(d["candidates"], d["logits"], int(d["k"]), int(d["num_bones"]), valid=d["valid"], lock=d["lock"])


def support_logits(weights: Tensor, floor: float = 1e-3, exact: Tensor | None = None) -> Tensor:
    """Logits ``(V, C)`` whose top-``K`` softmax reproduces candidate weights ``(V, C)`` (rows summing to 1).

    Positive weights get ``log(w)``; zero weights get ``min(log(floor * max_w), min log(w) - 1)``,
    so every positive weight ranks above every zero one and, in a softmax over all candidates,
    a zero slot starts at relative weight about ``floor``. Rows in ``exact (V,)`` (locked vertices)
    give zero weights a logit ``1e4`` below, so they stay exactly 0 in any softmax.
    """
    if not 0.0 < floor < 1.0:
        raise InputError(f"support_logits: floor must lie in (0, 1), got {floor}")
    pos = weights > 0
    z = torch.log(weights.clamp(min=1e-300 if weights.dtype == torch.float64 else 1e-38))
    zmax = torch.where(pos, z, torch.full_like(z, -math.inf)).amax(1, keepdim=True)
    zmin = torch.where(pos, z, torch.full_like(z, math.inf)).amin(1, keepdim=True)
    base = torch.minimum(zmax + math.log(floor), zmin - 1.0)
    if exact is not None:
        base = torch.where(exact[:, None].to(base.device), zmax - 1e4, base)
    return torch.where(pos, z, base)
