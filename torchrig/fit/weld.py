"""Weld coincident vertices before fitting: glTF splits vertices at UV seams and hard normals.

Real assets often hold 2-6x more vertices than distinct positions (one 24-joint character: 1,728
vertices, 290 positions). Copies of one position move together in every pose, so fitting them
separately multiplies the cost of every ``O(V)`` step and can give the copies different weights
(a visible crack at the seam). :func:`weld` groups vertices that share a rest position (within
``rest_tolerance`` x the bbox diagonal ``d``) *and* whose targets agree in every training pose
(within ``target_tolerance`` x ``d``); the fit runs on one representative per group and
:meth:`WeldMap.expand` copies the result back, so every copy gets identical weights.

Copies whose targets disagree (a source that really tears the seam) are kept apart and a warning
says how many and by how much.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch import Tensor

from torchrig.errors import InputError

__all__ = ["WeldMap", "weld"]

log = logging.getLogger(__name__)


@dataclass
class WeldMap:
    """Map between the ``V`` original vertices and the ``U <= V`` welded ones.

    Attributes:
        unique: ``(U,)`` long, the representative original vertex of each welded vertex (the lowest
            index of its group), increasing, so a mesh without copies maps to itself.
        inverse: ``(V,)`` long, the welded vertex of each original vertex (``inverse[unique] == arange(U)``).
        kept_apart: number of vertices that share a rest position with an earlier one but were not
            welded because their targets disagree.
    """

    unique: Tensor
    inverse: Tensor
    kept_apart: int = 0

    @property
    def num_vertices(self) -> int:
        """``V``, the original vertex count."""
        return int(self.inverse.shape[0])

    @property
    def num_welded(self) -> int:
        """``U``, the welded vertex count."""
        return int(self.unique.shape[0])

    @property
    def identity(self) -> bool:
        """True when no vertex was welded (``U == V``)."""
        return self.num_welded == self.num_vertices

    def reduce(self, x: Tensor, dim: int = 0) -> Tensor:
        """The representatives' rows of ``x`` along ``dim`` (size ``V`` -> ``U``)."""
        return x.index_select(dim, self.unique.to(x.device))

    def expand(self, x: Tensor, dim: int = 0) -> Tensor:
        """Copy welded rows of ``x`` along ``dim`` back to every original vertex (size ``U`` -> ``V``)."""
        return x.index_select(dim, self.inverse.to(x.device))

    def remap_faces(self, faces: Tensor) -> Tensor:
        """``faces (F, 3)`` over original vertices -> ``(F', 3)`` over welded ones, degenerate faces dropped.

        A face split along a seam refers to copies; after remapping it joins its neighbours, so the
        welded mesh's edges (Laplacian, insertion rings) cross the seam.
        """
        f = self.inverse.to(faces.device)[faces.long()]
        ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        return f[ok]

    @classmethod
    def from_inverse(cls, inverse: Tensor, kept_apart: int = 0) -> WeldMap:
        """Rebuild a map from its ``inverse (V,)`` (a checkpoint stores only that)."""
        inverse = inverse.long()
        U = int(inverse.max()) + 1 if inverse.numel() else 0
        return cls(_first_index(inverse, U), inverse, kept_apart)

    @classmethod
    def identity_map(cls, num_vertices: int, device: torch.device | str = "cpu") -> WeldMap:
        """The map of a mesh fitted without welding."""
        ar = torch.arange(int(num_vertices), device=device)
        return cls(ar, ar.clone(), 0)


def _first_index(g: Tensor, n: int) -> Tensor:
    """The lowest index ``i`` with ``g[i] == u`` for each group ``u < n``: ``(n,)`` long, from ids ``g (V,)``."""
    V = g.shape[0]
    first = torch.full((n,), V, dtype=torch.long, device=g.device)
    return first.scatter_reduce_(0, g, torch.arange(V, device=g.device), reduce="amin")


def _groups(key: Tensor) -> tuple[Tensor, Tensor]:
    """Group ids ``(V,)`` of equal rows of ``key (V, k)`` and each vertex's representative (lowest index)."""
    _, g = torch.unique(key, dim=0, return_inverse=True)
    return g, _first_index(g, int(g.max()) + 1)[g]


def weld(
    rest: Tensor,
    targets: Tensor | None = None,
    lock: Tensor | None = None,
    diagonal: float | None = None,
    rest_tolerance: float = 1e-6,
    target_tolerance: float = 1e-5,
    context: str = "weld",
) -> WeldMap:
    """Group coincident vertices whose targets agree.

    Two vertices are welded when their rest positions fall in the same cell of a grid of size
    ``rest_tolerance * d`` (exact copies always do), they have the same ``lock`` flag, and their
    targets differ by at most ``target_tolerance * d`` (max over poses and axes). A vertex that
    shares a position with an earlier one but not its targets is kept apart (logged as a warning).

    Args:
        rest: ``(V, 3)`` bind (rest) positions.
        targets: ``(Q, V, 3)`` targets of the training poses (None: positions only).
        lock: optional ``(V,)`` bool, vertices whose weights are fixed (never welded with unlocked ones).
        diagonal: the length unit ``d`` (default: the rest mesh's bbox diagonal).
        rest_tolerance, target_tolerance: relative to ``d`` (``rest_tolerance = 0``: exact positions).
        context: prefix of the warning.

    Returns:
        A :class:`WeldMap`.
    """
    if rest.dim() != 2 or rest.shape[1] != 3:
        raise InputError(f"{context}: rest must be (V, 3), got {tuple(rest.shape)}")
    V = rest.shape[0]
    if targets is not None and (targets.dim() != 3 or targets.shape[1:] != (V, 3)):
        raise InputError(f"{context}: targets must be (Q, {V}, 3), got {tuple(targets.shape)}")
    if V == 0:
        return WeldMap.identity_map(0, rest.device)
    r = rest.detach().to(torch.float64)
    if diagonal is None:
        diagonal = float(torch.linalg.norm(r.max(0).values - r.min(0).values))
    d = max(float(diagonal), 1e-300)
    if rest_tolerance > 0:
        key = torch.round(r / (rest_tolerance * d)).to(torch.int64)
    else:
        key = r + 0.0  # -0.0 -> 0.0
    if lock is not None:
        key = torch.cat([key, lock.to(device=rest.device, dtype=key.dtype)[:, None]], 1)
    g, rep = _groups(key)
    kept_apart, worst = 0, 0.0
    ar = torch.arange(V, device=rep.device)
    if targets is not None and bool((rep != ar).any()):
        sub = torch.zeros(V, dtype=torch.long, device=rest.device)
        for _ in range(V):  # each pass splits off at least one vertex of every disagreeing group
            cop = torch.nonzero(rep != ar)[:, 0]  # copies only: (Q, n, 3) gathers, not the whole (Q, V, 3)
            yc = targets[:, cop.to(targets.device)].detach().to(torch.float64)
            yr = targets[:, rep[cop].to(targets.device)].detach().to(torch.float64)
            dev = (yc - yr).abs().amax((0, 2)).to(rep.device) if yc.shape[0] else torch.zeros(cop.numel())
            bad = dev > target_tolerance * d
            if not bool(bad.any()):
                break
            worst = max(worst, float(dev[bad].max()))
            sub[cop[bad]] += 1
            _, rep = _groups(torch.stack([g, sub], 1))
        kept_apart = int((sub > 0).sum())
    is_rep = rep == ar
    unique = torch.nonzero(is_rep)[:, 0]
    rank = torch.cumsum(is_rep.long(), 0) - 1
    inverse = rank[rep]
    if kept_apart:
        what = (
            f"{kept_apart} vertices share a rest position with another vertex but their targets differ by up to "
            f"{worst:.3g} ({100.0 * worst / d:.3g} % of the bbox diagonal, tolerance {100.0 * target_tolerance:.3g} %)"
        )
        log.warning("%s: %s; kept apart", context, what)
    return WeldMap(unique, inverse, kept_apart)
