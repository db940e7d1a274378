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

from torchrig.fit.steps import FitDivergedError, cpu_threads
from torchrig.rotations import quat_multiply, quat_normalize, quat_to_matrix, rotvec_to_quat

__all__ = ["helper_step_lm"]

_F64 = torch.float64


def _skew_columns(D: Tensor) -> Tensor:
    """``[e_k]_x D`` for ``k = 0, 1, 2``: ``(..., 3, n) -> (..., 3, n, 3)`` (cross products of e_k with D's columns)."""
    z = torch.zeros_like(D[..., 0, :])
    x, y, w = D[..., 0, :], D[..., 1, :], D[..., 2, :]
    e0 = torch.stack([z, -w, y], -2)  # e_0 x (x, y, w) = (0, -w, y)
    e1 = torch.stack([w, z, -x], -2)
    e2 = torch.stack([-y, x, z], -2)
    return torch.stack([e0, e1, e2], -1)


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
    translation: Tensor,
    rotation: Tensor,
    log_scale: Tensor,
    left: Tensor,
    right: Tensor,
    SH: Tensor,
    R: Tensor,
    energy: float,
    rigid: bool,
    iterations: int,
    tolerance: float = 1e-10,
) -> tuple[Tensor, Tensor, Tensor, float]:
    """The helper step by a per-pose Levenberg-Marquardt (Gauss-Newton) solve with analytic Jacobians.

    Same objective and arguments as :func:`helper_step`. The loss is a sum over poses of
    ``l_q = sum_{c} p_qc S p_qc^T - 2 sum_h X_qh . R_qh``, exactly quadratic in the skinning rows
    ``X_qh = (left_qh (T R S)_qh right_h)[:3]``, so with the Jacobian ``J_qh = dX_qh / d theta_qh``
    (``theta`` = translation, a rotation increment ``omega`` with ``R <- R exp([omega]_x)``, log-scale:
    9 per helper, 6 if ``rigid``) the Gauss-Newton matrix ``2 J^T (I_3 x S) J`` is the loss's Hessian
    up to the curvature of the TRS map. Each pose solves its own damped ``(9H, 9H)`` system (batched),
    accepts the step only where its loss drops and adapts its own damping; a pose's loss never rises.
    Typically converges in 3-8 iterations where LBFGS on the same loss needed ~30 with ~37 evaluations.
    Helpers that share no vertex (``S^H_hg = 0``) are independent problems: each connected group of
    helpers is solved on its own, so the cost is ``O(Q sum_groups (9 m)^3)``, not ``O(Q (9H)^3)``.

    Returns:
        ``translation (Q, H, 3)``, unit ``rotation (Q, H, 4)``, ``log_scale (Q, H, 3)``, final relative loss.
    """
    Q, H = translation.shape[:2]
    groups = _coupled_groups(SH)
    if len(groups) > 1:
        out_t, out_q, out_ls = translation.to(_F64).clone(), rotation.to(_F64).clone(), log_scale.to(_F64).clone()
        total = 0.0
        for g in groups:
            gi = torch.tensor(g, device=translation.device)
            tg, qg, lg, lossg = helper_step_lm(
                translation[:, gi], rotation[:, gi], log_scale[:, gi], left[:, gi], right[gi],
                SH[gi][:, gi], R[:, gi], 0.0, rigid, iterations, tolerance * max(float(energy), 1e-300),
            )  # fmt: skip
            out_t[:, gi], out_q[:, gi], out_ls[:, gi] = tg, qg, lg
            total += lossg  # with energy 0 the returned value is the group's absolute loss
        scale = max(float(energy), 1e-300)
        return out_t, out_q, out_ls, (total + energy) / scale
    t = translation.detach().to(_F64).clone()
    q = quat_normalize(rotation.detach().to(_F64))
    ls = torch.zeros_like(t) if rigid else log_scale.detach().to(_F64).clone()
    left, right = left.to(_F64), right.to(_F64)
    SH, R = SH.to(_F64), R.to(_F64)
    Lm, lt = left[..., :3, :3], left[..., :3, 3]  # (Q, H, 3, 3), (Q, H, 3)
    r3, r4 = right[:, :3, :], right[:, 3, :]  # (H, 3, 4), (H, 4)
    scale = max(float(energy), 1e-300)
    if energy <= 0:  # a group of a split problem: absolute losses, absolute tolerance
        scale = 1.0
    P = 6 if rigid else 9

    def rows(t_, q_, ls_):
        B = Lm @ quat_to_matrix(q_)  # left's linear part times the rotation
        s = torch.exp(ls_)
        X = (B * s[..., None, :]) @ r3 + (Lm @ t_[..., None] + lt[..., None]) * r4[:, None, :]  # (Q, H, 3, 4)
        return X, B, s

    Sbig = SH.permute(0, 2, 1, 3).reshape(4 * H, 4 * H)  # [S^H_hg] (4H, 4H), symmetric
    S3 = Sbig.reshape(4 * H, H, 4).permute(1, 0, 2)  # (H_g, 4H, 4): the columns of helper g

    def pose_loss(X):  # l_q (Q,) and S X as (Q, H, 3, 4)
        Pm = X.permute(0, 2, 1, 3).reshape(Q, 3, 4 * H)  # rows p_qc = (X_q1[c], ..., X_qH[c])
        SX = (Pm @ Sbig).reshape(Q, 3, H, 4).permute(0, 2, 1, 3)
        return (X * SX).sum((1, 2, 3)) - 2.0 * (X * R).sum((1, 2, 3)), SX

    X, B, s = rows(t, q, ls)
    lq, SX = pose_loss(X)
    start = float(lq.sum())
    lam = torch.full((Q,), 1e-4, dtype=_F64, device=t.device)
    with torch.no_grad(), cpu_threads(1, t.device):
        for _ in range(int(iterations)):
            # Jacobian (Q, H, 3, 4, P): translation, rotation increment, log-scale
            Jt = Lm[..., :, None, :] * r4[None, :, None, :, None]  # d/dt_k = (Lm e_k) r4^T
            D = s[..., :, None] * r3  # diag(s) right[:3]  (Q, H, 3, 4)
            Jw = (B[:, :, None] @ _skew_columns(D).permute(0, 1, 4, 2, 3)).permute(0, 1, 3, 4, 2)  # B [e_k]x D
            parts = [Jt, Jw]
            if not rigid:  # d/dls_k = s_k B[:, k] right[k, :]
                parts.append((B * s[..., None, :])[..., :, None, :] * r3.transpose(1, 2)[None, :, None, :, :])
            Jm = torch.cat(parts, -1)
            # the helpers' Jacobians are block-diagonal: K_(ha),(gr) = sum_b S^H_hg[a, b] J_g[b, r] per row c
            # (H GEMMs (4H, 4) @ (4, 3QP)), then per pose and helper A_(hp),(gr) = sum_(c,a) J_h[ca, p] K_(hca),(gr)
            Jg = Jm.permute(1, 3, 0, 2, 4).reshape(H, 4, Q * 3 * P)  # (g, b, (q, c, r))
            K = (S3 @ Jg).reshape(H, H, 4, Q, 3, P)  # (g, h, a, q, c, r)
            K = K.permute(3, 1, 4, 2, 0, 5).reshape(Q, H, 12, H * P)  # (q, h, (c, a), (g, r))
            Jh = Jm.reshape(Q, H, 12, P)  # (q, h, (c, a), p)
            A = 2.0 * (Jh.transpose(-1, -2) @ K).reshape(Q, H * P, H * P)  # Gauss-Newton (Q, HP, HP)
            G = 2.0 * (SX - R)  # dl/dX  (Q, H, 3, 4)
            g = (Jm * G[..., None]).sum((2, 3)).reshape(Q, H * P)
            dA = torch.diagonal(A, dim1=1, dim2=2)
            floor = 1e-12 * dA.amax(1, keepdim=True).clamp(min=1e-300)
            M = A + torch.diag_embed(lam[:, None] * dA + floor)
            L, info = torch.linalg.cholesky_ex(M)
            step = -torch.cholesky_solve(g[..., None], L)[..., 0]
            step = torch.where((info == 0)[:, None], step, torch.zeros_like(step)).reshape(Q, H, P)
            t_n = t + step[..., 0:3]
            q_n = quat_normalize(quat_multiply(q, rotvec_to_quat(step[..., 3:6])))
            ls_n = ls if rigid else ls + step[..., 6:9]
            X_n, B_n, s_n = rows(t_n, q_n, ls_n)
            lq_n, SX_n = pose_loss(X_n)
            ok = torch.isfinite(lq_n) & (lq_n < lq)
            gain = float(torch.where(ok, lq - lq_n, torch.zeros_like(lq)).sum())
            k3, k4 = ok[:, None, None], ok[:, None, None, None]
            t, q, ls, s = (
                torch.where(k3, t_n, t),
                torch.where(k3, q_n, q),
                torch.where(k3, ls_n, ls),
                torch.where(k3, s_n, s),
            )
            X, B, SX = torch.where(k4, X_n, X), torch.where(k4, B_n, B), torch.where(k4, SX_n, SX)
            lq = torch.where(ok, lq_n, lq)
            lam = torch.where(ok, (lam / 3.0).clamp(min=1e-9), (lam * 4.0).clamp(max=1e12))
            if gain < tolerance * scale:
                break
    final = float(lq.sum())
    if not math.isfinite(final):
        raise FitDivergedError(f"the Levenberg-Marquardt helper step took the loss from {start:.6g} to {final:.6g}")
    return t, quat_normalize(q), (torch.zeros_like(t) if rigid else ls), (final + energy) / scale
