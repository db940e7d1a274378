"""The runtime controller: local joint rotations -> each helper's local TRS, as buffers (docs/design.md).

:class:`ControllerModule` holds the model of :mod:`torchrig.controller.estimator` as buffers only;
``set_trainable`` turns ``coef`` and ``intercept`` into parameters for the end-to-end refine stage, with
the L1 sparsity pattern kept by the mask. It exports to ONNX (:mod:`torchrig.export.onnx`).
"""

from __future__ import annotations

import copy
import math

import torch
from torch import Tensor, nn

from torchrig.controller.features import (
    TARGETS_PER_HELPER,
    decode_targets,
    evaluate_monomials,
    relative_vector,
)
from torchrig.errors import InputError

__all__ = ["ControllerModule"]

_BUFFERS = (
    "rest_rotations",
    "monomials",
    "feature_mean",
    "feature_std",
    "coef",
    "intercept",
    "target_std",
    "mask",
    "helper_rest_translation",
    "helper_rest_rotation",
    "helper_rest_scale",
    "feature_min",
    "feature_max",
)


class ControllerModule(nn.Module):
    """Runtime controller: local joint rotations -> helper local TRS (buffers only, see module docstring).

    Args:
        rest_rotations: ``(J, 4)`` joints' rest rotations.
        monomials: ``(P, d)`` long, feature monomials (:func:`torchrig.controller.features.monomials`).
        feature_mean, feature_std: ``(P,)``.
        coef: ``(T, P)``; intercept: ``(T,)``; target_std: ``(T,)``, ``T = 9H``.
        helper_rest_translation, helper_rest_rotation, helper_rest_scale: ``(H, 3)``, ``(H, 4)``, ``(H, 3)``.
        mask: ``(T, P)`` sparsity pattern (default: ``coef != 0``), 1 where a coefficient may be nonzero.
        info: names and options kept in the state dict (``get_extra_state``): ``joint_names``,
            ``helper_names``, ``parents``, ``degree``, ``interactions``, ``fit_intercept``, ``alpha``.
    """

    def __init__(
        self,
        rest_rotations: Tensor,
        monomials: Tensor,
        feature_mean: Tensor,
        feature_std: Tensor,
        coef: Tensor,
        intercept: Tensor,
        target_std: Tensor,
        helper_rest_translation: Tensor,
        helper_rest_rotation: Tensor,
        helper_rest_scale: Tensor,
        mask: Tensor | None = None,
        info: dict | None = None,
        feature_min: Tensor | None = None,
        feature_max: Tensor | None = None,
    ) -> None:
        super().__init__()
        dt = coef.dtype if coef.is_floating_point() else torch.get_default_dtype()
        J, P, H = rest_rotations.shape[0], monomials.shape[0], helper_rest_translation.shape[0]
        T = TARGETS_PER_HELPER * H
        mask = (coef != 0) if mask is None else mask
        feature_min = torch.full((P,), -math.inf) if feature_min is None else feature_min
        feature_max = torch.full((P,), math.inf) if feature_max is None else feature_max
        values = (rest_rotations, monomials, feature_mean, feature_std, coef, intercept, target_std, mask,
                  helper_rest_translation, helper_rest_rotation, helper_rest_scale,
                  feature_min, feature_max)  # fmt: skip
        shapes = ((J, 4), (P, monomials.shape[-1]), (P,), (P,), (T, P), (T,), (T,), (T, P), (H, 3), (H, 4), (H, 3),
                  (P,), (P,))  # fmt: skip
        for name, x, shape in zip(_BUFFERS, values, shapes, strict=True):
            if tuple(x.shape) != shape:
                raise InputError(f"ControllerModule.{name}: expected shape {shape}, got {tuple(x.shape)}")
            x = x.detach().long() if name == "monomials" else x.detach().to(dt)
            self.register_buffer(name, x.clone())
        if monomials.dim() != 2 or (P and not 0 <= int(monomials.min()) <= int(monomials.max()) <= 3 * J):
            raise InputError(f"ControllerModule.monomials: expected (P, d) indices in [0, {3 * J}], got {monomials}")
        self.info = dict(info or {})

    @property
    def num_joints(self) -> int:
        return int(self.rest_rotations.shape[0])

    @property
    def num_helpers(self) -> int:
        return int(self.helper_rest_translation.shape[0])

    @property
    def num_features(self) -> int:
        return int(self.monomials.shape[0])

    def get_extra_state(self) -> dict:
        return copy.deepcopy(self.info)

    def set_extra_state(self, state: dict) -> None:
        self.info = dict(state or {})

    def set_trainable(self, trainable: bool = True) -> ControllerModule:
        """Make ``coef`` and ``intercept`` ``nn.Parameter``s (or buffers again); state-dict keys are unchanged.

        Zero coefficients stay exactly zero: the forward uses ``coef * mask``, whose gradient is 0
        outside the mask.
        """
        for name in ("coef", "intercept"):
            value = getattr(self, name).detach().clone()
            delattr(self, name)
            if trainable:
                self.register_parameter(name, nn.Parameter(value))
            else:
                self.register_buffer(name, value)
        return self

    def effective_coef(self) -> Tensor:
        """``coef * mask`` ``(T, P)``: the coefficients the forward uses."""
        return self.coef * self.mask

    def features(self, rotations: Tensor) -> Tensor:
        """Raw pose features ``(N, P)`` of local rotations ``(N, J, 4)``."""
        u = relative_vector(rotations, self.rest_rotations)  # (N, J, 3)
        return evaluate_monomials(u.flatten(1), self.monomials)

    def forward(self, rotations: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Helper local TRS for local joint rotations ``(N, J, 4)`` xyzw.

        Returns:
            ``helper_translation (N, H, 3)``, ``helper_rotation (N, H, 4)`` (unit xyzw),
            ``helper_scale (N, H, 3)`` (positive).
        """
        J = self.num_joints
        if rotations.dim() != 3 or tuple(rotations.shape[1:]) != (J, 4):
            raise InputError(f"ControllerModule: rotations must have shape (N, {J}, 4), got {tuple(rotations.shape)}")
        rotations = rotations.to(self.rest_rotations.dtype)
        H = self.num_helpers
        if H == 0:  # (N, 0, .) outputs, still data-dependent in N (no reshape of an empty tensor)
            return rotations[:, :0, :3], rotations[:, :0, :], rotations[:, :0, :3]
        # features clamped to the training range: a pose beyond it (outside the joint limits, say) is
        # extrapolated no further than the most extreme training pose, so outputs stay finite and bounded
        f = torch.clamp(self.features(rotations), self.feature_min, self.feature_max)
        z = (f - self.feature_mean) / self.feature_std
        y = (z @ self.effective_coef().T + self.intercept) * self.target_std  # (N, T)
        return decode_targets(
            y.reshape(-1, H, TARGETS_PER_HELPER),
            self.helper_rest_translation,
            self.helper_rest_rotation,
            self.helper_rest_scale,
        )

    @classmethod
    def from_state_dict(cls, state: dict) -> ControllerModule:
        """A module rebuilt from ``module.state_dict()`` (shapes, values and ``info``)."""
        missing = [k for k in _BUFFERS if k not in state]
        if missing:
            raise KeyError(f"ControllerModule.from_state_dict: missing keys {missing}")
        m = cls(**{k: state[k] for k in _BUFFERS})
        m.load_state_dict(state)
        return m
