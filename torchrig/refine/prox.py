"""Proximal L1 step for autograd-trained sparse coefficients (the controller of the joint refine).

The objective is ``f(C) + l1 * sum |C|`` with ``f`` smooth. After each optimiser step on ``f`` alone,
the proximal operator of the L1 term in the optimiser's metric sets every coefficient to

    C <- sign(C) * max(|C| - tau, 0)        (soft threshold)

so zeros are exact and a coefficient becomes (or stays) non-zero only while its gradient outweighs
``l1``. For plain gradient descent ``tau = lr * l1``; for Adam, whose step is the gradient divided by
``D = sqrt(v_hat) + eps`` (``v_hat`` the bias-corrected second moment), the step is a gradient step in
the metric ``D / lr``, whose proximal threshold is ``tau = lr * l1 / D`` per coordinate.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchrig.errors import InputError

__all__ = ["soft_threshold", "adam_prox_l1_"]


def soft_threshold(x: Tensor, tau: Tensor | float) -> Tensor:
    """``sign(x) * max(|x| - tau, 0)`` elementwise (``tau`` broadcast against ``x``, ``>= 0``)."""
    return torch.sign(x) * torch.clamp(x.abs() - tau, min=0.0)


@torch.no_grad()
def adam_prox_l1_(param: Tensor, optimizer: torch.optim.Adam, l1: float) -> None:
    """Apply the L1 proximal step to ``param`` in place, in the metric of ``optimizer``'s last Adam step.

    Call right after ``optimizer.step()``. ``l1 = 0`` leaves ``param`` unchanged; before the first step
    (no Adam state yet) the plain threshold ``lr * l1`` is used.
    """
    if l1 < 0:
        raise InputError(f"adam_prox_l1_: l1 must be >= 0, got {l1}")
    if l1 == 0:
        return
    group = next(g for g in optimizer.param_groups if any(p is param for p in g["params"]))
    lr, (_, beta2), eps = float(group["lr"]), group["betas"], group["eps"]
    state = optimizer.state.get(param, {})
    if "exp_avg_sq" in state:
        step = float(state["step"])
        denom = (state["exp_avg_sq"] / (1.0 - beta2**step)).sqrt() + eps  # D of Adam's update
        tau = lr * l1 / denom
    else:
        tau = lr * l1
    param.copy_(soft_threshold(param, tau))
