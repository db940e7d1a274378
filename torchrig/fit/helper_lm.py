"""The helper step by per-pose Levenberg-Marquardt with analytic Jacobians (``fit.helper_optimizer="lm"``).

The helper step's loss (:func:`torchrig.fit.quadratic.helper_loss`) is exactly quadratic in the helpers'
skinning rows and separable over poses, so a Gauss-Newton step per pose, with its own damping, converges
in a few iterations where LBFGS through autograd needed ~30 with ~37 evaluations each. Helpers that share
no vertex are independent problems and are solved apart (:func:`helper_step_lm`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchrig.fit.quadratic import helper_loss
from torchrig.fit.steps import FitDivergedError, HelperProblem, helper_step
from torchrig.rotations import quat_multiply, quat_normalize, quat_to_matrix, rotvec_to_quat, trs_to_matrix
from torchrig.threads import cpu_threads

__all__ = ["helper_step_lm", "LM_MAX_GROUP"]

#: the largest group of coupled helpers solved by Levenberg-Marquardt (larger ones: LBFGS)
LM_MAX_GROUP = 4

_F64 = torch.float64


def _skew_columns(D: Tensor) -> Tensor:
    """``[e_k]_x D`` for ``k = 0, 1, 2``: ``(..., 3, n) -> (..., 3, n, 3)`` (cross products of e_k with D's columns)."""
    z = torch.zeros_like(D[..., 0, :])
    x, y, w = D[..., 0, :], D[..., 1, :], D[..., 2, :]
    e0 = torch.stack([z, -w, y], -2)  # e_0 x (x, y, w) = (0, -w, y)
    e1 = torch.stack([w, z, -x], -2)
    e2 = torch.stack([-y, x, z], -2)
    return torch.stack([e0, e1, e2], -1)


def _skew(i: int) -> Tensor:
    e = torch.zeros(3, dtype=_F64)
    e[i] = 1.0
    return torch.linalg.cross(e.expand(3, 3), torch.eye(3, dtype=_F64)).T  # [e_i]_x (columns e_i x e_j)


_SK = torch.stack([_skew(i) for i in range(3)])  # (3, 3, 3): [e_i]_x, also e_i x e_k as (i, a, k)
#: K_ij = ([e_i]_x [e_j]_x + [e_j]_x [e_i]_x) / 2, the second derivative of exp([omega]_x) at 0
_KIJ = 0.5 * (torch.einsum("iab,jbc->ijac", _SK, _SK) + torch.einsum("jab,ibc->ijac", _SK, _SK))


def _coupled_groups(SH: Tensor) -> list[list[int]]:
    """Connected groups of helpers coupled by a non-zero ``S^H_hg (H, H, 4, 4)`` (shared vertices)."""
    H = SH.shape[0]
    linked = (SH.abs().amax((2, 3)) > 0).cpu()
    seen, groups = [False] * H, []
    for h0 in range(H):
        if seen[h0]:
            continue
        stack, group = [h0], []
        seen[h0] = True
        while stack:
            h = stack.pop()
            group.append(h)
            for g in torch.nonzero(linked[h])[:, 0].tolist():
                if not seen[g]:
                    seen[g] = True
                    stack.append(g)
        groups.append(sorted(group))
    return groups


def helper_step_lm(
    problem: HelperProblem,
    iterations: int,
    tolerance: float = 1e-7,
    reference: float | None = None,
) -> tuple[Tensor, Tensor, Tensor, float]:
    """The helper step by a per-pose Levenberg-Marquardt (Gauss-Newton) solve with analytic Jacobians.

    Same objective (a :class:`~torchrig.fit.steps.HelperProblem`) as :func:`helper_step`. The loss is a sum over
    poses of
    ``l_q = sum_{c} p_qc S p_qc^T - 2 sum_h X_qh . R_qh``, exactly quadratic in the skinning rows
    ``X_qh = (left_qh (T R S)_qh right_h)[:3]``, so with the Jacobian ``J_qh = dX_qh / d theta_qh``
    (``theta`` = translation, a rotation increment ``omega`` with ``R <- R exp([omega]_x)``, log-scale:
    9 per helper, 6 if ``rigid``) the Gauss-Newton matrix ``2 J^T (I_3 x S) J`` is the loss's Hessian
    up to the curvature of the TRS map. Each pose solves its own damped ``(9H, 9H)`` system (batched),
    accepts the step only where its loss drops and adapts its own damping; a pose's loss never rises.
    Typically converges in 3-8 iterations where LBFGS on the same loss needed ~30 with ~37 evaluations.
    Helpers that share no vertex (``S^H_hg = 0``) are independent problems: each connected group of
    helpers is solved on its own, so the cost is ``O(Q sum_groups (9 m)^3)``, not ``O(Q (9H)^3)``.

    Args:
        problem: the start, the quadratic form, ``energy``, ``rigid`` and ``unit`` (the length unit of
            the translations, used by the LBFGS fallback).
        iterations: the most Levenberg-Marquardt iterations.
        tolerance: a pose stops once its damped model predicts a decrease below ``tolerance`` x
            ``reference``; the step stops once all poses together do (or after ``iterations``).
        reference: the loss scale of ``tolerance`` (default: the starting loss plus ``energy`` and ``constant``).

    A coupled group of more than :data:`LM_MAX_GROUP` helpers is handed to :func:`helper_step`'s LBFGS:
    its ``(9m, 9m)`` systems per pose cost more than LBFGS' ``O(m^2)`` iterations (measured on the
    muscle_leg demo: 4 coupled helpers 1.3x faster by LM, 8 coupled helpers 2x slower).

    Returns:
        ``translation (Q, H, 3)``, unit ``rotation (Q, H, 4)``, ``log_scale (Q, H, 3)``, final relative loss.
    """
    translation, rotation, log_scale = problem.translation, problem.rotation, problem.log_scale
    left, right, SH, R = problem.left, problem.right, problem.SH, problem.R
    energy, rigid = float(problem.energy), problem.rigid
    offset = energy + float(problem.constant)  # helper_loss + offset: the step's whole objective
    Q, H = translation.shape[:2]
    groups = _coupled_groups(SH)
    if len(groups) > 1 or len(groups[0]) > LM_MAX_GROUP:
        if reference is None:  # the starting total loss, shared by the groups' tolerances
            with torch.no_grad():
                t0, q0, s0 = (x.detach().to(_F64) for x in (translation, rotation, log_scale.exp()))
                X0 = left.to(_F64) @ trs_to_matrix(t0, q0, s0) @ right.to(_F64)
                reference = float(helper_loss(X0, SH.to(_F64), R.to(_F64))) + offset
        out_t, out_q, out_ls = translation.to(_F64).clone(), rotation.to(_F64).clone(), log_scale.to(_F64).clone()
        total = 0.0
        for g in groups:
            gi = torch.tensor(g, device=translation.device)
            if len(g) > LM_MAX_GROUP:  # a large coupled group: (9m)^3 per pose costs more than LBFGS' O(m^2)
                tg, qg, lg, rel = helper_step(problem.select(g, reference), "lbfgs", iterations, None)
                out_t[:, gi], out_q[:, gi], out_ls[:, gi] = tg.to(_F64), qg.to(_F64), lg.to(_F64)
                total += (rel - 1.0) * reference  # helper_step's loss is (l + reference) / reference
                continue
            tg, qg, lg, lossg = helper_step_lm(problem.select(g, 0.0), iterations, tolerance, reference)
            out_t[:, gi], out_q[:, gi], out_ls[:, gi] = tg, qg, lg
            total += lossg  # with energy 0 the returned value is the group's absolute loss
        scale = max(float(energy), 1e-300)
        return out_t, out_q, out_ls, (total + offset) / scale
    t = translation.detach().to(_F64).clone()
    q = quat_normalize(rotation.detach().to(_F64))
    ls = torch.zeros_like(t) if rigid else log_scale.detach().to(_F64).clone()
    left, right = left.to(_F64), right.to(_F64)
    SH, R = SH.to(_F64), R.to(_F64)
    Lm, lt = left[..., :3, :3], left[..., :3, 3]  # (Q, H, 3, 3), (Q, H, 3)
    r3, r4 = right[:, :3, :], right[:, 3, :]  # (H, 3, 4), (H, 4)
    scale = max(float(energy), 1e-300)
    if energy <= 0:  # a group of a split problem: absolute losses
        scale = 1.0
    P = 6 if rigid else 9
    bound = float(problem.max_log_scale)  # a direction without curvature cannot send a scale to 0 or infinity

    def rows(a, t_, q_, ls_):  # skinning rows X (n, H, 3, 4) of the poses a (n,)
        B = Lm[a] @ quat_to_matrix(q_)  # left's linear part times the rotation
        s = torch.exp(ls_)
        X = (B * s[..., None, :]) @ r3 + (Lm[a] @ t_[..., None] + lt[a][..., None]) * r4[:, None, :]
        return X, B, s

    Sbig = SH.permute(0, 2, 1, 3).reshape(4 * H, 4 * H)  # [S^H_hg] (4H, 4H), symmetric
    S3 = Sbig.reshape(4 * H, H, 4).permute(1, 0, 2)  # (H_g, 4H, 4): the columns of helper g

    def pose_loss(a, X):  # l_q (n,) and S X as (n, H, 3, 4)
        n = X.shape[0]
        Pm = X.permute(0, 2, 1, 3).reshape(n, 3, 4 * H)  # rows p_qc = (X_q1[c], ..., X_qH[c])
        SX = (Pm @ Sbig).reshape(n, 3, H, 4).permute(0, 2, 1, 3)
        return (X * SX).sum((1, 2, 3)) - 2.0 * (X * R[a]).sum((1, 2, 3)), SX

    every = torch.arange(Q, device=t.device)
    X, B, s = rows(every, t, q, ls)
    lq, SX = pose_loss(every, X)
    start = float(lq.sum())
    lam = torch.full((Q,), 1e-4, dtype=_F64, device=t.device)
    # a pose stops once its model predicts a decrease below `tolerance` x the current total loss (the
    # helper step's loss plus the skeleton-residual energy, i.e. the affected vertices' remaining error)
    ref = start + offset if reference is None else reference
    tol_q = tolerance * max(abs(ref), 1e-300)
    act = every  # poses still iterating; each iteration works on these only
    with torch.no_grad(), cpu_threads(1, t.device):
        for _ in range(int(iterations)):
            if act.numel() == 0:
                break
            n = act.numel()
            Xa, Ba, sa, SXa, ta, qa, lsa = X[act], B[act], s[act], SX[act], t[act], q[act], ls[act]
            # Jacobian (n, H, 3, 4, P): translation, rotation increment, log-scale
            Jt = Lm[act][..., :, None, :] * r4[None, :, None, :, None]  # d/dt_k = (Lm e_k) r4^T
            D = sa[..., :, None] * r3  # diag(s) right[:3]  (n, H, 3, 4)
            Jw = (Ba[:, :, None] @ _skew_columns(D).permute(0, 1, 4, 2, 3)).permute(0, 1, 3, 4, 2)  # B [e_k]x D
            parts = [Jt, Jw]
            if not rigid:  # d/dls_k = s_k B[:, k] right[k, :]
                parts.append((Ba * sa[..., None, :])[..., :, None, :] * r3.transpose(1, 2)[None, :, None, :, :])
            Jm = torch.cat(parts, -1)
            G = 2.0 * (SXa - R[act])  # dl/dX  (n, H, 3, 4)
            g = (Jm * G[..., None]).sum((2, 3)).reshape(n, H * P)
            # block-diagonal Jacobians: K_(ha),(gr) = sum_b S^H_hg[a, b] J_g[b, r] per row c (H GEMMs
            # (4H, 4) @ (4, 3nP)), then per pose and helper A_(hp),(gr) = sum_(c,a) J_h[ca, p] K_(hca),(gr)
            Jg = Jm.permute(1, 3, 0, 2, 4).reshape(H, 4, n * 3 * P)  # (g, b, (q, c, r))
            K = (S3 @ Jg).reshape(H, H, 4, n, 3, P)  # (g, h, a, q, c, r)
            K = K.permute(3, 1, 4, 2, 0, 5).reshape(n, H, 12, H * P)  # (q, h, (c, a), (g, r))
            A = 2.0 * (Jm.reshape(n, H, 12, P).transpose(-1, -2) @ K).reshape(n, H * P, H * P)
            A_gn = A
            # Newton: add the curvature of the TRS map, l-part f = <Gam, E(omega) diag(s)> per helper with
            # Gam = B^T (dl/dX) right[:3]^T (3, 3): d2f/domega_i domega_j = <Gam, K_ij diag(s)>,
            # d2f/domega_i dls_k = s_k Gam[:, k] . (e_i x e_k), d2f/dls_k^2 = s_k Gam[k, k]
            Gam = Ba.transpose(-1, -2) @ G @ r3.transpose(1, 2)  # (n, H, 3, 3)
            C = torch.zeros(n, H, P, P, dtype=_F64, device=t.device)
            C[..., 3:6, 3:6] = torch.einsum("nhab,ijab,nhb->nhij", Gam, _KIJ.to(t.device), sa)
            if not rigid:
                C[..., 3:6, 6:9] = torch.einsum("nhak,iak,nhk->nhik", Gam, _SK.to(t.device), sa)
                C[..., 6:9, 3:6] = C[..., 3:6, 6:9].transpose(-1, -2)
                C[..., 6:9, 6:9] = torch.diag_embed(sa * torch.diagonal(Gam, dim1=-2, dim2=-1))
            A = A.clone()
            for h in range(H):  # Newton: the TRS curvature, where the matrix stays positive definite
                A[:, h * P : (h + 1) * P, h * P : (h + 1) * P] += C[:, h]
            dA = torch.diagonal(A_gn, dim1=1, dim2=2)
            # Marquardt damping lam diag(A), plus lam 1e-3 mean(diag A) so that directions without curvature
            # (a helper's scale along the normal of a flat region) are damped too, not left to the floor
            mean = dA.mean(1, keepdim=True).clamp(min=1e-300)
            M = A + torch.diag_embed(lam[act][:, None] * (dA + 1e-3 * mean) + 1e-12 * mean)
            L, info = torch.linalg.cholesky_ex(M)
            bad = info != 0  # Newton matrix indefinite here: the Gauss-Newton one (positive semi-definite)
            if bool(bad.any()):
                M_gn = A_gn + (M - A)
                L2, info2 = torch.linalg.cholesky_ex(M_gn[bad])
                L[bad], info[bad] = L2, info2
            step = -torch.cholesky_solve(g[..., None], L)[..., 0]
            step = torch.where((info == 0)[:, None], step, torch.zeros_like(step))
            predicted = -0.5 * (g * step).sum(1)  # the damped model's decrease (>= 0)
            step = step.reshape(n, H, P)
            t_n = ta + step[..., 0:3]
            q_n = quat_normalize(quat_multiply(qa, rotvec_to_quat(step[..., 3:6])))
            ls_n = lsa if rigid else (lsa + step[..., 6:9]).clamp(-bound, bound)
            X_n, B_n, s_n = rows(act, t_n, q_n, ls_n)
            lq_n, SX_n = pose_loss(act, X_n)
            ok = torch.isfinite(lq_n) & (lq_n < lq[act])
            k3, k4 = ok[:, None, None], ok[:, None, None, None]
            t[act], q[act], s[act] = torch.where(k3, t_n, ta), torch.where(k3, q_n, qa), torch.where(k3, s_n, sa)
            ls[act] = torch.where(k3, ls_n, lsa)
            X[act], B[act], SX[act] = torch.where(k4, X_n, Xa), torch.where(k4, B_n, Ba), torch.where(k4, SX_n, SXa)
            lq[act] = torch.where(ok, lq_n, lq[act])
            la = lam[act]
            lam[act] = torch.where(ok, (la / 3.0).clamp(min=1e-9), (la * 4.0).clamp(max=1e12))
            done = (predicted < tol_q) | (lam[act] >= 1e12)
            if float(predicted.sum()) < tol_q:  # nothing left to gain anywhere
                break
            act = act[~done]
    final = float(lq.sum())
    if not math.isfinite(final):
        raise FitDivergedError(f"the Levenberg-Marquardt helper step took the loss from {start:.6g} to {final:.6g}")
    return t, quat_normalize(q), (torch.zeros_like(t) if rigid else ls), (final + offset) / scale
