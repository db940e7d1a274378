"""Delta Mush (Mancewicz, Derksen, Rijpkema, Wilson 2014): LBS, smoothing, and rest-pose detail deltas.

1. skin the mesh with LBS: ``P = LBS_q(v_bind)``;
2. smooth it with ``iterations`` umbrella steps ``x <- x + step * (mean_{j in N(i)} x_j - x_i)`` on
   the mesh graph (neighbours from the faces): ``S = smooth(P)``;
3. add back, in the local frame of the smoothed posed mesh, the detail the smoothing removed from the
   rest mesh: ``v_i = S_i + F_i(S) delta_i``, ``delta_i = F_i(S0)^T (R_i - S0_i)``, ``R`` the rest mesh,
   ``S0 = smooth(R)``.

The frame ``F_i = [t_i, b_i, n_i]`` has the area-weighted vertex normal ``n_i`` of the smoothed mesh,
the tangent ``t_i`` (the edge to a fixed neighbour, chosen at rest as the edge with the longest projection
onto the tangent plane, ``|e - (e.n_i) n_i|``, the lowest neighbour index on ties, then projected onto the
tangent plane) and ``b_i = n_i x t_i``. At the rest pose ``P = R`` and the output is the rest mesh (up to
rounding). All steps are batched over poses and differentiable.

Split vertices (glTF duplicates a vertex at UV seams and hard edges: same bind position, other index) are
one vertex of the smoothing graph, as in the DCC tool whose mesh has no such split: their LBS positions are
averaged, smoothed, given one normal and frame, and each copy keeps its own delta, so a seam never opens.
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer
from torchrig.errors import InputError
from torchrig.skinned_mesh import SkinnedMesh

__all__ = [
    "DeltaMushDeformer",
    "face_incidence",
    "mesh_edges",
    "smoothing_step_operator",
    "umbrella_smooth",
    "vertex_frames",
    "welded_ids",
]

_EPS = 1e-24


def mesh_edges(faces: Tensor, num_vertices: int) -> tuple[Tensor, Tensor]:
    """Directed edges ``(src (E,), dst (E,))`` of the mesh graph, both directions, each once.

    Args:
        faces: ``(F, 3)`` triangle indices.
        num_vertices: ``V``.
    """
    f = faces.long()
    e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = torch.cat([e, e.flip(1)])
    key = torch.unique(e[:, 0] * num_vertices + e[:, 1])
    return key // num_vertices, key % num_vertices


def umbrella_smooth(x: Tensor, src: Tensor, dst: Tensor, iterations: int, step: float) -> Tensor:
    """``iterations`` umbrella (uniform Laplacian) smoothing steps of ``x (..., V, 3)``; same shape.

    ``x_i <- x_i + step * (mean_{j: (i, j) an edge} x_j - x_i)``; vertices without neighbours stay.
    """
    V = x.shape[-2]
    deg = torch.zeros(V, dtype=x.dtype, device=x.device).index_add(0, src, torch.ones_like(src, dtype=x.dtype))
    inv_deg = torch.where(deg > 0, 1.0 / deg.clamp(min=1.0), torch.zeros_like(deg))[:, None]
    has = (deg > 0).to(x.dtype)[:, None]
    for _ in range(iterations):
        total = torch.zeros_like(x).index_add(-2, src, x[..., dst, :])
        x = x + step * (total * inv_deg - x * has)
    return x


def smoothing_step_operator(src: Tensor, dst: Tensor, num_vertices: int, step: float) -> tuple[Tensor, Tensor, Tensor]:
    """One umbrella step ``x <- B x`` as the rows of a sparse matrix ``B (V, V)`` in CSR form.

    ``B = I - step * diag(has) + step * D^-1 A`` (``A`` the adjacency of the directed edges ``src -> dst``, ``D`` the
    degrees, ``has`` 1 where a vertex has a neighbour): the same step as :func:`umbrella_smooth`, as one sparse
    product instead of a gather and a scatter over the edges (CesiumMan, 2,338 graph vertices, 200 poses, one
    thread: 0.04 s instead of 1.0 s).

    Returns:
        ``crow_indices (V + 1,)``, ``col_indices (V + E,)`` (each row sorted) and ``values (V + E,)`` float64.
    """
    V = int(num_vertices)
    deg = torch.bincount(src, minlength=V).to(torch.float64)
    diag = torch.arange(V, device=src.device)
    rows = torch.cat([diag, src])
    cols = torch.cat([diag, dst])
    vals = torch.cat([1.0 - step * (deg > 0).to(torch.float64), step / deg.clamp(min=1.0)[src]])
    order = torch.argsort(rows * max(V, 1) + cols)
    rows, cols, vals = rows[order], cols[order], vals[order]
    counts = torch.bincount(rows, minlength=V)
    crow = torch.cat([torch.zeros(1, dtype=torch.long, device=src.device), torch.cumsum(counts, 0)])
    return crow, cols, vals


def face_incidence(faces: Tensor, num_vertices: int) -> tuple[Tensor, Tensor, Tensor]:
    """The vertex-face incidence ``S (V, F)`` in CSR form (``S_vf`` = how often vertex ``v`` is a corner of face
    ``f``): ``S @ face_normals`` is :func:`vertex_normals`' sum of the face normals at each vertex.

    Returns:
        ``crow_indices (V + 1,)``, ``col_indices (nnz,)`` and ``values (nnz,)`` float64.
    """
    V, F = int(num_vertices), faces.shape[0]
    key = faces.long().reshape(-1) * max(F, 1) + torch.arange(F, device=faces.device).repeat_interleave(3)
    key, counts = torch.unique(key, return_counts=True)  # sorted: by vertex, then face
    rows, cols = key // max(F, 1), key % max(F, 1)
    crow = torch.cat([torch.zeros(1, dtype=torch.long, device=faces.device),
                      torch.cumsum(torch.bincount(rows, minlength=V), 0)])  # fmt: skip
    return crow, cols, counts.to(torch.float64)


def _csr(crow: Tensor, col: Tensor, values: Tensor, shape: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():  # "sparse CSR support is in beta": the product used here is stable
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, values, shape)


def _unit(v: Tensor) -> Tensor:
    return v / torch.sqrt((v * v).sum(-1, keepdim=True) + _EPS)


def vertex_normals(x: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals ``(..., V, 3)`` of meshes ``(..., V, 3)`` with faces ``(F, 3)``."""
    a, b, c = (x[..., faces[:, k], :] for k in range(3))
    fn = torch.cross(b - a, c - a, dim=-1)  # (..., F, 3), |fn| = 2 * area
    n = torch.zeros_like(x)
    for k in range(3):
        n = n.index_add(-2, faces[:, k], fn)
    return _unit(n)


def vertex_frames(x: Tensor, faces: Tensor, neighbour: Tensor) -> Tensor:
    """Orthonormal frames ``(..., V, 3, 3)`` (columns tangent, bitangent, normal) of meshes ``(..., V, 3)``.

    Args:
        x: vertices.
        faces: ``(F, 3)``.
        neighbour: ``(V,)`` the vertex whose edge defines each vertex's tangent.
    """
    n = vertex_normals(x, faces)
    e = x[..., neighbour, :] - x
    t = _unit(e - (e * n).sum(-1, keepdim=True) * n)
    return torch.stack([t, torch.cross(n, t, dim=-1), n], dim=-1)


class DeltaMushDeformer(Deformer):
    """Delta Mush on top of LBS (Mancewicz et al. 2014).

    Args:
        mesh: the skinned mesh (skin weights required).
        iterations: umbrella smoothing steps (default 10).
        step: smoothing step size in ``(0, 1]`` (default 0.5).
        name: as :class:`Deformer`.
    """

    requires_weights = True

    def __init__(
        self,
        mesh: SkinnedMesh,
        *,
        iterations: int = 10,
        step: float = 0.5,
        name: str = "",
    ) -> None:
        super().__init__(mesh, name=name)
        if int(iterations) != iterations or iterations < 0:
            raise InputError(f"DeltaMushDeformer: iterations must be an integer >= 0, got {iterations}")
        if not 0.0 < step <= 1.0:
            raise InputError(f"DeltaMushDeformer: step must lie in (0, 1], got {step}")
        self.iterations, self.step = int(iterations), float(step)
        weld, count = welded_ids(self.bind_vertices)  # (V,) smoothing-graph vertex of each vertex, (U,) copies
        wfaces = weld[self.faces]
        src, dst = mesh_edges(wfaces, count.shape[0])
        keep = src != dst  # a face squeezed by the weld gives no self edge
        src, dst = src[keep], dst[keep]
        self.register_buffer("weld", weld)
        self.register_buffer("weld_count", count)
        self.register_buffer("welded_faces", wfaces)
        self.register_buffer("edge_src", src)
        self.register_buffer("edge_dst", dst)
        crow, col, vals = smoothing_step_operator(src, dst, count.shape[0], self.step)
        self.register_buffer("step_crow", crow)
        self.register_buffer("step_col", col)
        self.register_buffer("step_values", vals)
        crow, col, vals = face_incidence(wfaces, count.shape[0])
        self.register_buffer("incidence_crow", crow)
        self.register_buffer("incidence_col", col)
        self.register_buffer("incidence_values", vals)
        # rest mesh R, its smoothing S0 and frames; the tangent neighbour is the most tangential edge
        rest = self.blend(self.skin_transforms(self.skeleton.rest_pose(1)))[0]
        smooth = self.smooth(rest)  # (U, 3)
        n = vertex_normals(smooth, wfaces)
        e = smooth[dst] - smooth[src]
        score = torch.linalg.norm(e - (e * n[src]).sum(-1, keepdim=True) * n[src], dim=-1)
        V = count.shape[0]
        best = torch.full((V,), -1.0, dtype=score.dtype).scatter_reduce(0, src, score, "amax")
        edge_id = torch.arange(len(src))
        chosen = torch.where(score >= best[src], edge_id, len(src))
        first = torch.full((V,), len(src), dtype=torch.long).scatter_reduce(0, src, chosen, "amin")
        neighbour = torch.where(first < len(src), dst[first.clamp(max=max(len(src) - 1, 0))], torch.arange(V))
        self.register_buffer("neighbour", neighbour)
        frames = vertex_frames(smooth, wfaces, neighbour)[weld]  # (V, 3, 3): each copy takes its vertex's frame
        self.register_buffer("deltas", (frames.transpose(-1, -2) @ (rest - smooth[weld])[..., None])[..., 0])

    def smooth(self, vertices: Tensor) -> Tensor:
        """The rig's smoothing of meshes ``(..., V, 3)``: split copies averaged into one vertex of the graph,
        then ``iterations`` umbrella steps of size ``step``; returns ``(..., U, 3)`` (``U`` welded vertices)."""
        lead = vertices.shape[:-2]
        rows = self._smooth_rows(vertices.reshape(-1, *vertices.shape[-2:]))
        return rows.permute(1, 0, 2).reshape(*lead, rows.shape[0], 3)

    def _smooth_rows(self, vertices: Tensor) -> Tensor:
        """:meth:`smooth` of ``(N, V, 3)`` meshes, vertex-major: ``(U, N, 3)`` (every later step gathers and
        scatters whole rows of ``N`` poses, and each umbrella step is one sparse product)."""
        U, N = self.weld_count.shape[0], vertices.shape[0]
        x = vertices.permute(1, 0, 2)  # (V, N, 3)
        total = torch.zeros(U, N, 3, dtype=x.dtype, device=x.device).index_add(0, self.weld, x)
        y = (total / self.weld_count.to(x.dtype)[:, None, None]).reshape(U, N * 3)
        if self.iterations:
            B = _csr(self.step_crow, self.step_col, self.step_values.to(x.dtype), (U, U))
            for _ in range(self.iterations):
                y = B @ y
        return y.reshape(U, N, 3)

    def _frames_rows(self, s: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:func:`vertex_frames` of vertex-major meshes ``s (U, N, 3)``: tangents, bitangents, normals, each
        ``(U, N, 3)``."""
        U, N = s.shape[0], s.shape[1]
        f = self.welded_faces
        a, b, c = (s.index_select(0, f[:, k]) for k in range(3))  # (F, N, 3)
        fn = torch.cross(b - a, c - a, dim=-1)  # |fn| = 2 * area
        S = _csr(self.incidence_crow, self.incidence_col, self.incidence_values.to(s.dtype), (U, f.shape[0]))
        n = _unit((S @ fn.reshape(f.shape[0], N * 3)).reshape(U, N, 3))
        e = s.index_select(0, self.neighbour) - s
        t = _unit(e - (e * n).sum(-1, keepdim=True) * n)
        return t, torch.cross(n, t, dim=-1), n

    def _deform(self, rotations: Tensor) -> Tensor:
        lbs = self.blend(self.skin_transforms(rotations))  # (..., V, 3)
        lead, V = lbs.shape[:-2], lbs.shape[-2]
        s = self._smooth_rows(lbs.reshape(-1, V, 3))  # (U, N, 3)
        t, b, n = (x.index_select(0, self.weld) for x in self._frames_rows(s))  # each copy takes its vertex's frame
        d = self.deltas.to(s.dtype)[:, None, :]  # (V, 1, 3): the detail in the frame (t, b, n)
        out = s.index_select(0, self.weld) + t * d[..., 0:1] + b * d[..., 1:2] + n * d[..., 2:3]  # (V, N, 3)
        return out.permute(1, 0, 2).reshape(*lead, V, 3)


def welded_ids(vertices: Tensor) -> tuple[Tensor, Tensor]:
    """Group vertices ``(V, 3)`` of equal position: ``(ids (V,), counts (U,))``, ids numbered by first occurrence
    (so a mesh without duplicates gets ``ids = arange(V)``)."""
    _, inv = torch.unique(vertices, dim=0, return_inverse=True)
    U, V = int(inv.max()) + 1 if inv.numel() else 0, vertices.shape[0]
    first = torch.full((U,), V, dtype=torch.long).scatter_reduce(0, inv, torch.arange(V), "amin")
    rank = torch.empty(U, dtype=torch.long)
    rank[torch.argsort(first)] = torch.arange(U)
    ids = rank[inv]
    return ids, torch.bincount(ids, minlength=U)
