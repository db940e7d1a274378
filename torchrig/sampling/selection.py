"""The two-step pose selection (step 2 of the sampling stage).

Pose selection (:func:`select_poses`)
-------------------------------------
- *Features.* Each vertex ``i`` gets a home joint ``h(i) = argmax_j dep_ij``; a pose's feature at ``i`` is
  its **local non-rigid displacement** ``u_qi = A_(q,h)^-1 v_qi - x_i``, ``A_(q,h) = M_qh M_0h^-1``: the
  deformation seen from the vertex's own bone. It is zero for whatever LBS on a single bone reproduces,
  so rigidly swinging a whole limb does not count as "different", while blend zones, bulges and
  correctives do. ``global_weight > 0`` appends that multiple of the displacement ``v_qi - x_i``; a
  rig with no non-rigid deformation at all falls back to the displacement alone. Features use a
  seeded random subset of ``feature_vertices`` vertices, so a 16k-vertex mesh costs as much as 1k.
- *Interactions.* A vertex depends on ``j`` when ``dep_ij > tau`` or when its local non-rigid
  displacement under ``j`` exceeds ``tau`` times the largest one ``j`` causes (this catches muscles and
  correctives that bulge one bone when another rotates). Joints ``j, k`` interact when at least
  ``min_shared`` feature vertices depend on both. Groups: every pair of interacting joints, plus (with
  ``max_group_size >= 3``) each connected component of the interaction graph of at most that size.
- *Candidates.* Structured ones: for every active joint (one that displaces something by more than 1e-5 of
  the bbox diagonal) its extreme poses (the cone rim in 4 directions with twist 0 and with both twist
  limits; the twist limits without swing), the per-joint samples not in the base, and its grid continued
  past them (the next points of the same sequence, which fill the gaps between the earlier ones); for
  every group a seeded ``3m``-dimensional low-discrepancy set over the group's limits (all other joints at
  rest) and, for pairs, 12 combined extremes (both cone rims in the same and in opposite directions at 4
  azimuths, both twists at their 2 x 2 limits). And the **bulk**: stratified uniform poses of all active
  joints together (:func:`~torchrig.sampling.grid.stratified_poses`: every joint's range evenly covered,
  the joints combined at random), the distribution held-out poses are drawn from. Each part holds about
  ``oversample`` candidates per pose it is to supply.
- *Selection.* The rest pose and the first ``n_base = min(n_per_joint, base_share (budget - 1) / J_active)``
  per-joint samples of each active joint are always kept: a uniform base that isolates every joint
  (clean data for the weight and helper fits). Then a share ``farthest_share`` of the remaining budget
  is taken from the structured candidates by **farthest-point** selection (repeatedly the candidate
  farthest from every pose chosen so far: the extremes and strongest pairwise combinations, where the
  deformation changes most), and the rest from all candidates by greedy **max-coverage** (facility
  location) of the bulk: repeatedly the candidate that most lowers the mean distance from the bulk
  poses to their nearest chosen pose, evaluated lazily. Max-coverage picks representatives of the
  uniform pose distribution, as dense where deformations vary quickly as where they vary slowly
  only as far as they matter for covering, so the training set follows the distribution of held-out
  poses (with less variance than i.i.d. draws) instead of over-sampling the boundary as pure
  farthest-point selection does; a structured candidate is taken whenever it covers the bulk better.

Why this balance: the fitted rig is a least-squares compromise; trained on extremes and one-joint-at-a-
time poses alone it fits those well and uniform poses worse (seen in held-out error on the demos),
while i.i.d. random poses waste samples on near-duplicates and miss extremes. With one active joint
the whole remaining budget goes to farthest-point selection over that joint's candidates.

Deformations are computed in chunks (``deformer.deform``), at most once per pose for the per-joint
samples; candidates are kept whole only while they fit ``cache_bytes`` (otherwise the chosen ones are
deformed again). A baked source (``deformer.evaluable == False``) cannot be sampled: :func:`select_poses`
and :func:`random_sampling` raise :class:`~torchrig.deformers.base.NotEvaluableError`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from torchrig.deformers.base import Deformer, NotEvaluableError, pose_chunks
from torchrig.errors import InputError
from torchrig.rotations import transform_points
from torchrig.sampling.grid import (
    _group_candidates,
    _Limits,
    _poses_from_relative,
    halton,
    per_joint_samples,
    random_poses,
    stratified_poses,
)
from torchrig.sampling.measures import _Measures, joint_interactions, stable_argmax
from torchrig.skeleton import Skeleton

__all__ = ["SamplingResult", "select_poses", "random_sampling"]


def _check_evaluable(deformer: Deformer, what: str) -> None:
    if not getattr(deformer, "evaluable", True):
        stored = getattr(deformer, "poses", None)
        n = f"{stored.shape[0]} " if isinstance(stored, Tensor) else ""
        raise NotEvaluableError(
            f"{what}: source rig {deformer.name!r} ({type(deformer).__name__}) is baked: it can only replay its "
            f"{n}stored poses, so no new pose can be sampled; use its stored poses (deformer.poses, "
            f"deformer.vertices) as the training set instead"
        )


@dataclass
class SamplingResult:
    """Training poses and their deformations.

    Attributes:
        poses: ``(Q, J, 4)`` local rotations.
        vertices: ``(Q, V, 3)`` the source rig's deformation of each pose.
        displacement, dependency: ``(V, J)`` measures of step 1 (None for random sampling).
        groups: joint groups candidates were drawn for: singletons ``(j,)`` of the active joints, then
            interacting pairs, then components, then all active joints together (the bulk); empty for
            random sampling.
        kind: ``"two_step"`` or ``"random"``.
        origin: ``(Q,)`` long: index into ``groups`` of the group each pose varies, -1 for the rest pose
            and for random poses.
    """

    poses: Tensor
    vertices: Tensor
    displacement: Tensor | None
    dependency: Tensor | None
    groups: list[tuple[int, ...]]
    kind: str
    origin: Tensor | None = field(default=None)

    def __post_init__(self) -> None:
        if self.origin is None:
            self.origin = torch.full((self.poses.shape[0],), -1, dtype=torch.long)


def random_sampling(deformer: Deformer, budget: int, seed: int) -> SamplingResult:
    """The baseline: ``budget`` uniformly random in-limit poses (:func:`random_poses`) and their deformations."""
    _check_evaluable(deformer, "random_sampling")
    if budget < 1:
        raise InputError(f"random_sampling: budget must be >= 1, got {budget}")
    poses = random_poses(deformer.skeleton, budget, seed).to(deformer.bind_vertices)
    with torch.no_grad():
        vertices = deformer.deform(poses)
    return SamplingResult(poses, vertices, None, None, [], "random")


class _Pool:
    """Poses deformed in chunks: vertices at the feature vertices, skinning matrices, and whole meshes
    while they fit a byte limit."""

    def __init__(self, deformer: Deformer, sub: Tensor, keep_bytes: int) -> None:
        self.deformer, self.sub, self.keep_bytes = deformer, sub, keep_bytes

    def deform(self, poses: Tensor, on_chunk=None) -> tuple[Tensor, Tensor, Tensor | None]:
        """``(Q, S, 3)`` feature vertices, ``(Q, J, 4, 4)`` skinning matrices, ``(Q, V, 3)`` meshes (or None)."""
        V = self.deformer.num_vertices
        keep = poses.shape[0] * V * 3 * poses.element_size() <= self.keep_bytes
        subs, mats, full = [], [], []
        for sl in pose_chunks(poses.shape[0], V):
            v = self.deformer.deform(poses[sl])
            m = self.deformer.skin_transforms(poses[sl])
            if on_chunk is not None:
                on_chunk(sl, m, v)
            subs.append(v[:, self.sub])
            mats.append(m)
            if keep:
                full.append(v)
        if not subs:
            return poses.new_zeros(0, self.sub.shape[0], 3), poses.new_zeros(0, poses.shape[1], 4, 4), None
        return torch.cat(subs), torch.cat(mats), (torch.cat(full) if keep else None)


def _local_nonrigid(m: Tensor, v_sub: Tensor, home: Tensor, acc: _Measures, sub: Tensor) -> Tensor:
    """``u_qi = A_(q,h(i))^-1 v_qi - x_i``, ``A = M_qh M_0h^-1`` (identity where ``h = -1``): ``(Q, S, 3)`` float64.

    ``m (Q, J, 4, 4)`` skinning matrices, ``v_sub (Q, S, 3)`` the vertices ``sub`` with home joints ``home (S,)``.
    """
    out = []
    h = home.clamp(min=0)
    m0 = torch.linalg.inv(acc.m0_inv)
    rest = acc.rest[sub].double()
    for sl in pose_chunks(m.shape[0], 16 * max(1, sub.shape[0])):
        a_inv = m0 @ torch.linalg.inv(m[sl].double())  # A^-1 = M_0 M_q^-1  (Qc, J, 4, 4)
        vs = v_sub[sl].double()
        x = transform_points(a_inv[:, h], vs)  # (Qc, S, 3)
        out.append(torch.where((home < 0)[:, None], vs, x) - rest)
    return torch.cat(out) if out else v_sub.new_zeros(v_sub.shape, dtype=torch.float64)


#: greedy ties: values within this fraction of the largest pairwise distance count as equal (lowest index
#: wins); far above the rounding of float32 sources (~1e-7 of the distances), far below real differences
_TIE = 1e-5


def _farthest_points(dist: Tensor, cur: Tensor, k: int, tol: float = 0.0) -> Tensor:
    """Greedy farthest-point selection of ``k`` candidates.

    ``dist (P, P)`` are the candidates' pairwise distances, ``cur (P,)`` each one's distance to the poses
    already chosen; each step takes the candidate farthest from every choice so far (ties within ``tol``:
    the lowest index, :func:`~torchrig.sampling.measures.stable_argmax`).
    """
    cur = cur.clone()
    picked = []
    for _ in range(k):
        i = stable_argmax(cur, tol)
        picked.append(i)
        cur = torch.minimum(cur, dist[i])
        cur[i] = -1.0  # never again, even among exact duplicates
    return torch.tensor(picked, dtype=torch.long)


def _max_coverage(dist: Tensor, cur: Tensor, k: int, exclude: Tensor, tol: float = 0.0) -> Tensor:
    """Greedy max-coverage (facility location) of ``k`` candidates, lazily evaluated (Minoux 1978).

    ``dist (B, P)`` are distances from ``B`` demand points to the ``P`` candidates, ``cur (B,)`` each
    demand point's distance to its nearest choice so far. Each step takes the candidate that most lowers
    ``sum_b cur_b``: ``gain(c) = sum_b max(0, cur_b - d(b, c))``. Gains only shrink as choices accumulate
    (submodularity), so stale gains are upper bounds and only candidates whose bound comes within ``tol``
    of the best exact gain need re-evaluating; among the exact gains within ``tol`` of the best, the
    lowest index wins (rounding-independent ties).
    """
    cur = cur.clone()
    bound = (cur[:, None] - dist).clamp(min=0).sum(0)
    bound[exclude] = -math.inf
    picked = []
    P = bound.shape[0]
    for _ in range(k):
        fresh = torch.zeros(P, dtype=torch.bool, device=bound.device)
        while True:
            best = float(bound[fresh].max()) if bool(fresh.any()) else -math.inf
            stale = (~fresh) & (bound >= best - tol) & (bound > -math.inf)
            if not bool(stale.any()):
                break
            i = int(torch.where(stale, bound, torch.full_like(bound, -math.inf)).argmax())
            bound[i] = float((cur - dist[:, i]).clamp(min=0).sum())
            fresh[i] = True
        i = stable_argmax(torch.where(fresh, bound, torch.full_like(bound, -math.inf)), tol)
        picked.append(i)
        bound[i] = -math.inf
        cur = torch.minimum(cur, dist[:, i])
    return torch.tensor(picked, dtype=torch.long)


def _select(cand: Tensor, demand: Tensor, kept: Tensor, n_far: int, n_cov: int) -> Tensor:
    """Indices of ``n_far`` farthest-point then ``n_cov`` max-coverage choices among ``cand (P, D)``.

    ``demand (B,)`` indexes the candidates whose coverage counts (the stratified all-joint poses); the
    farthest-point choices come from the other candidates; ``kept (C, D)`` are chosen already.
    """
    cand, kept = cand.double(), kept.double()  # float64 distances whatever the source's dtype
    dist = torch.cdist(cand, cand)
    cur = torch.cdist(cand, kept).min(1).values
    tol = _TIE * float(dist.max()) if dist.numel() else 0.0
    structured = torch.ones(cand.shape[0], dtype=torch.bool)
    structured[demand] = False
    far_cur = torch.where(structured.to(cur.device), cur, torch.full_like(cur, -1.0))
    chosen = _farthest_points(dist, far_cur, n_far, tol)
    if n_cov > 0:
        cur = torch.minimum(cur, dist[:, chosen].min(1).values) if n_far else cur
        cov = _max_coverage(dist[demand], cur[demand], n_cov, exclude=chosen, tol=tol * demand.numel())
        chosen = torch.cat([chosen, cov])
    return chosen


def _components(nodes: list[int], pairs: list[tuple[int, int]]) -> list[tuple[int, ...]]:
    root = {j: j for j in nodes}

    def find(j: int) -> int:
        while root[j] != j:
            j = root[j]
        return j

    for a, b in pairs:
        root[find(a)] = find(b)
    comps: dict[int, list[int]] = {}
    for j in nodes:
        comps.setdefault(find(j), []).append(j)
    return [tuple(sorted(c)) for c in comps.values()]


def _deform_all(deformer: Deformer, poses: Tensor) -> Tensor:
    """``deformer.deform`` in chunks of bounded size: ``(Q, V, 3)``."""
    out = [deformer.deform(poses[sl]) for sl in pose_chunks(poses.shape[0], deformer.num_vertices)]
    return torch.cat(out) if out else poses.new_zeros(0, deformer.num_vertices, 3)


_RIMS = [(1.0, 0.5), (0.5, 1.0), (0.0, 0.5), (0.5, 0.0)]  # unit points of the cone rim at 0, 90, 180, 270 deg
# pair extremes in unit coordinates (twist -1 = "twist 0 of that joint"): both rims in the same and in
# opposite directions (the strongest curl and S-bend of the pair), then both twists at their limits
_PAIR_EXTREME_UNITS = [[(*_RIMS[i], -1.0), (*_RIMS[(i + o) % 4], -1.0)] for o in (0, 2) for i in range(4)] + [
    [(0.5, 0.5, ta), (0.5, 0.5, tb)] for ta in (0.0, 1.0) for tb in (0.0, 1.0)
]
_PAIR_EXTREMES = len(_PAIR_EXTREME_UNITS)
_MIN_SEQUENCE = 4  # low-discrepancy candidates per group at least


def _candidates(
    sk: Skeleton,
    lim: _Limits,
    active: list[int],
    pairs: list,
    multi: list,
    gid: dict,
    n_per_joint: int,
    n_seq: int,
    n_bulk: int,
    gen: torch.Generator,
) -> tuple[Tensor, list[int]]:
    """Candidate poses ``(N, J, 4)`` and the group index of each (see the module docstring)."""
    poses, origin = [], []
    for j in active:  # extremes of each joint
        ext = lim.extreme_units(j)
        poses.append(_poses_from_relative(sk, [j], lim.relative(ext[:, None], torch.tensor([j]))))
        origin += [gid[(j,)]] * ext.shape[0]
    for a, b in pairs:  # both cone rims (same / opposite azimuths, twist 0), both twists at their limits
        u = torch.tensor(_PAIR_EXTREME_UNITS, dtype=torch.float64)
        u[..., 2] = torch.where(
            u[..., 2] < 0, torch.tensor([lim.zero_twist_unit(a), lim.zero_twist_unit(b)]), u[..., 2]
        )
        poses.append(_poses_from_relative(sk, [a, b], lim.relative(u, torch.tensor([a, b]))))
        origin += [gid[(a, b)]] * u.shape[0]
    for j in active:  # each joint's grid continued past the step-1 samples: it fills their gaps
        rel = lim.relative(halton(n_seq, 3, start=n_per_joint)[:, None], torch.tensor([j]))
        poses.append(_poses_from_relative(sk, [j], rel))
        origin += [gid[(j,)]] * n_seq
    for g in multi:  # seeded low-discrepancy sets over each group's limits
        shift = torch.rand(3 * len(g), generator=gen, dtype=torch.float64)
        poses.append(_group_candidates(sk, lim, g, n_seq, shift))
        origin += [gid[g]] * n_seq
    if n_bulk:  # the demand: stratified uniform poses of all active joints together
        poses.append(stratified_poses(sk, n_bulk, gen, active))
        origin += [gid[tuple(active)]] * n_bulk
    return torch.cat(poses), origin


def select_poses(
    deformer: Deformer,
    budget: int,
    seed: int = 0,
    n_per_joint: int = 24,
    *,
    tau: float = 0.1,
    min_shared: int = 1,
    max_group_size: int = 2,
    base_share: float = 0.25,
    oversample: float = 2.0,
    feature_vertices: int = 1024,
    global_weight: float = 0.0,
    farthest_share: float = 0.15,
    cache_bytes: int = 256 * 2**20,
) -> SamplingResult:
    """Two-step sampling: per-joint samples, measures, interacting groups, greedy selection (module docstring).

    Args:
        deformer: an evaluable source rig (a baked one raises :class:`NotEvaluableError`).
        budget: number of poses returned, exactly (>= 1).
        seed: seeds the feature vertices and the multi-joint candidates; the result is deterministic for a seed.
        n_per_joint: step-1 samples per joint (the measures use all of them).
        tau: dependency threshold of the interaction test.
        min_shared: joints interact when at least this many feature vertices depend on both.
        max_group_size: 2 for pairs only; larger adds connected components up to that size as groups.
        base_share: at most this share of the budget goes to the per-joint base.
        oversample: candidates per pose to choose, for the structured part and for the bulk.
        feature_vertices: vertices of the feature space (a seeded random subset when the mesh is larger).
        global_weight: weight of the global displacement next to the local non-rigid one in the features.
        farthest_share: share of the poses after the base chosen by farthest-point among the structured
            candidates (the rest by max-coverage of the bulk).
        cache_bytes: whole candidate meshes are kept up to this size; past it the chosen ones are re-deformed.

    Returns:
        :class:`SamplingResult` with ``budget`` poses: the rest pose, the per-joint base, then the
        selected candidates in selection order; ``kind="two_step"``.
    """
    _check_evaluable(deformer, "select_poses")
    if int(budget) != budget or budget < 1:
        raise InputError(f"select_poses: budget must be an integer >= 1, got {budget}")
    checks = {
        "n_per_joint >= 1": n_per_joint >= 1,
        "0 <= base_share <= 1": 0.0 <= base_share <= 1.0,
        "0 <= farthest_share <= 1": 0.0 <= farthest_share <= 1.0,
        "oversample >= 1": oversample >= 1.0,
        "0 < tau < 1": 0.0 < tau < 1.0,
        "feature_vertices >= 1": feature_vertices >= 1,
        "global_weight >= 0": global_weight >= 0.0,
    }
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise InputError(
            f"select_poses: need {', '.join(bad)}; got n_per_joint={n_per_joint}, base_share={base_share}, "
            f"farthest_share={farthest_share}, oversample={oversample}, tau={tau}, "
            f"feature_vertices={feature_vertices}, global_weight={global_weight}"
        )
    budget = int(budget)
    sk, V, J = deformer.skeleton, deformer.num_vertices, deformer.num_joints
    ref = deformer.bind_vertices
    gen = torch.Generator().manual_seed(int(seed))
    sub = torch.randperm(V, generator=gen)[:feature_vertices].sort().values if V > feature_vertices else torch.arange(V)
    sub = sub.to(ref.device)
    lim = _Limits.of(sk)
    with torch.no_grad():
        # step 1: per-joint samples -> measures (one pass), features at the feature vertices
        pj_poses, pj_ids = per_joint_samples(sk, n_per_joint)
        pj_poses = pj_poses.to(ref)
        acc = _Measures(deformer)
        pool = _Pool(deformer, sub, cache_bytes)
        pj_sub, pj_m, pj_full = pool.deform(pj_poses, lambda sl, m, v: acc.add(m, pj_ids[sl], v))
        displacement, dependency = acc.finish(sk.parents, dtype=torch.float64)
        peak = displacement.max(0).values
        active = [j for j in range(J) if float(peak[j]) > 1e-5 * acc.diag] or list(range(J))
        dep_sub = dependency[sub]
        top = dep_sub.max(1).values  # home joint: the first within 1e-6 of the largest dependency (stable ties)
        first = (dep_sub >= top[:, None] - 1e-6).to(torch.uint8).argmax(1)
        home = torch.where(top > 0, first, torch.full_like(sub, -1))
        pj_u = _local_nonrigid(pj_m, pj_sub, home, acc, sub)
        onehot = torch.nn.functional.one_hot(pj_ids.to(ref.device), J).T.double()
        nonrigid = torch.sqrt(onehot @ (pj_u.double() ** 2).sum(-1) / acc.count.clamp(min=1)[:, None]).T  # (S, J) RMS
        nonrigid = torch.where(nonrigid.max(0, keepdim=True).values > 1e-4 * acc.diag, nonrigid, 0.0)

        # interacting joints -> groups
        shared = joint_interactions(dep_sub, tau, nonrigid.to(dep_sub.dtype))
        pairs = [(a, b) for i, a in enumerate(active) for b in active[i + 1 :] if int(shared[a, b]) >= min_shared]
        comps = [c for c in _components(active, pairs) if 3 <= len(c) <= max_group_size]
        groups: list[tuple[int, ...]] = [(j,) for j in active] + pairs + comps
        multi = pairs + comps
        if len(active) > 1 and tuple(active) not in groups:
            groups.append(tuple(active))  # the label of the stratified all-joint poses
        gid = {g: i for i, g in enumerate(groups)}

        # the base (rest pose + the first n_base per-joint samples of each active joint) and the pool sizes
        n_base = min(n_per_joint, int(base_share * (budget - 1)) // len(active))
        base = [j * n_per_joint + t for j in active for t in range(n_base)]
        leftover = [j * n_per_joint + t for j in active for t in range(n_base, n_per_joint)]
        remaining = budget - 1 - len(base)
        n_far = round(farthest_share * remaining) if len(active) > 1 else remaining
        n_cov = remaining - n_far
        n_bulk = math.ceil(oversample * n_cov)
        n_ext = sum(lim.extreme_units(j).shape[0] for j in active) + len(pairs) * _PAIR_EXTREMES
        short = math.ceil(oversample * n_far) - len(leftover) - n_ext
        n_seq = max(_MIN_SEQUENCE, math.ceil(short / (len(active) + len(multi))))

        def features(v_sub: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
            scale = math.sqrt(max(1, sub.shape[0]))
            g = v_sub.double() - acc.rest[sub].double()
            return u.reshape(u.shape[0], -1) / scale, g.reshape(u.shape[0], -1) / scale

        # step 2: candidates, then greedy selection after the rest pose and the base
        chosen = torch.zeros(0, dtype=torch.long)
        new_poses, new_origin, new_full = pj_poses[:0], [], None
        if remaining > 0:
            new_poses, new_origin = _candidates(sk, lim, active, pairs, multi, gid, n_per_joint, n_seq, n_bulk, gen)
            new_poses = new_poses.to(ref)
            new_sub, new_m, new_full = pool.deform(new_poses)
            new_u = _local_nonrigid(new_m, new_sub, home, acc, sub)
            (pj_fu, pj_fg), (new_fu, new_fg) = features(pj_sub, pj_u), features(new_sub, new_u)
            fu, fg = torch.cat([pj_fu[leftover], new_fu]), torch.cat([pj_fg[leftover], new_fg])
            ku, kg = pj_fu[base], pj_fg[base]
            if float(fu.abs().max()) * math.sqrt(max(1, sub.shape[0])) < 1e-6 * acc.diag:
                cand, kept = fg, kg  # nothing non-rigid anywhere (a rigid rig): spread the displacement
            elif global_weight > 0:
                cand, kept = torch.cat([fu, global_weight * fg], 1), torch.cat([ku, global_weight * kg], 1)
            else:
                cand, kept = fu, ku
            kept = torch.cat([torch.zeros_like(cand[:1]), kept])  # the rest pose: zero displacement
            if cand.shape[0] < remaining:  # the pool sizing above rules this out
                raise RuntimeError(f"select_poses: {cand.shape[0]} candidates for {remaining} poses")
            demand = torch.arange(cand.shape[0] - n_bulk, cand.shape[0])  # the stratified all-joint poses
            chosen = _select(cand, demand, kept, n_far, n_cov)

        # assemble: rest, base, selection in order; whole meshes from the caches or deformed again
        L = len(leftover)
        pick_pj = base + [leftover[i] for i in chosen.tolist() if i < L]
        pick_new = torch.tensor([i - L for i in chosen.tolist() if i >= L], dtype=torch.long)
        sel_pj = torch.tensor(pick_pj, dtype=torch.long)
        v_pj = pj_full[sel_pj] if pj_full is not None else _deform_all(deformer, pj_poses[sel_pj])
        v_new = new_full[pick_new] if new_full is not None else _deform_all(deformer, new_poses[pick_new])
        # position of each selected pose in cat([v_pj[len(base):], v_new])
        is_new = chosen >= L
        pos = torch.where(
            is_new,
            (len(pick_pj) - len(base)) + torch.cumsum(is_new.long(), 0) - 1,
            torch.cumsum((~is_new).long(), 0) - 1,
        )
        sel_v = torch.cat([v_pj[len(base) :], v_new])[pos]
        sel_p = torch.cat([pj_poses[sel_pj[len(base) :]], new_poses[pick_new]])[pos]
        origin_pj = [gid[(int(pj_ids[k]),)] for k in pick_pj]
        sel_o = torch.tensor(origin_pj[len(base) :] + [new_origin[int(i)] for i in pick_new], dtype=torch.long)[pos]
        poses = torch.cat([sk.rest_pose(1).to(ref), pj_poses[sel_pj[: len(base)]], sel_p])
        vertices = torch.cat([acc.rest[None], v_pj[: len(base)], sel_v])
        origin = torch.cat([torch.tensor([-1] + origin_pj[: len(base)], dtype=torch.long), sel_o])
    dt = ref.dtype
    return SamplingResult(poses, vertices, displacement.to(dt), dependency.to(dt), groups, "two_step", origin)
