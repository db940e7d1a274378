"""The sparse linear controller: helper-bone local TRS as a LASSO-selected linear function of pose features.

Model (features and targets are defined in :mod:`torchrig.controller.features`; the solver is
:mod:`torchrig.controller.lasso`)::

    f = features(q)                   (N, P)  polynomial in the vector parts of conj(rest_j) q_j
    f = clamp(f, feature_min, feature_max)      the training range (bounded extrapolation)
    z = (f - feature_mean) / feature_std        standardised features
    y = (z @ (coef * mask)^T + intercept) * target_std     (N, T = 9H) targets
    (t, q, s) = decode(y)             t0 + y_t, q0 * rotvec_to_quat(y_r), s0 * exp(y_s)

``coef_`` ``(T, P)`` and ``intercept_`` ``(T,)`` are therefore in standardised units (features by their
std, targets by their std), which makes ``alpha`` unit-free; the fit is scikit-learn's ``Lasso`` on
``(z, y / target_std)`` (``fit_intercept=True``: features centered, so the intercept is the mean of
the scaled targets). With ``fit_intercept=False`` nothing is centered and the intercept is 0, so the
prediction at the rest pose (all features 0) is exactly the rest TRS.

``fit`` takes **local** joint rotations plus the :class:`~torchrig.skeleton.Skeleton` (the pipeline
has both, and the controller must store the rest rotations anyway: the runtime input, like the
ONNX input, is local rotations).

:class:`ControllerModule` is the runtime form (buffers only; ``set_trainable`` turns ``coef`` and
``intercept`` into parameters for the end-to-end refine stage, with the L1 sparsity pattern kept
by the mask) and exports to ONNX (:mod:`torchrig.export.onnx`).

:class:`ControllerConfig` (the ``controller`` section of a run's config) holds every setting of
:class:`LassoController` and its defaults, the only ones: ``LassoController(cfg)`` or
``LassoController(alpha=0.1, ...)`` (keywords override the defaults' fields).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import fields, replace

import torch
from torch import Tensor

from torchrig.controller.config import ControllerConfig
from torchrig.controller.features import (
    TARGETS_PER_HELPER,
    encode_targets,
    evaluate_monomials,
    feature_joints,
    feature_names,
    monomials,
    relative_vector,
    target_names,
)
from torchrig.controller.lasso import lasso, lasso_cv
from torchrig.controller.module import ControllerModule
from torchrig.errors import InputError
from torchrig.skeleton import Skeleton

__all__ = ["LassoController"]

_CONST_STD = 1e-10  # a column with std <= this (relative to 1 + its max |value|) is constant: std set to 1


def _std(x: Tensor) -> Tensor:
    """Population std per column ``(P,)`` with constant columns set to 1."""
    if x.shape[1] == 0:
        return x.new_ones(0)
    std = x.std(0, correction=0)
    const = std <= _CONST_STD * (1.0 + x.abs().amax(0))
    return torch.where(const, torch.ones_like(std), std)


class LassoController:
    """LASSO controller with a scikit-learn-style API (see the module docstring for the model).

    Args:
        config: a :class:`ControllerConfig` (its fields are the settings; default ``ControllerConfig()``).
        **overrides: fields of the config to replace, e.g. ``LassoController(alpha=0.1, degree=1)``.
            The settings are also attributes: ``self.alpha``, ``self.degree``, ...

    Why the CV defaults: on synthetic rigs (J=20, H=20, each helper driven by one joint, 300-500
    poses, noisy targets), one shared alpha at the least CV error kept 16-18 of the 20 joints as
    drivers of every helper; the shared 1-SE rule 8-11; per-target 1-SE 1.5-2.4, with held-out
    errors of the same order (translation even lower, since noise-free and noisy targets then do not
    share one alpha). Few drivers is the point of the paper's controller, and the refine stage
    re-fits the coefficients inside the selected pattern, removing most of the L1 shrinkage.

    Fitted attributes: ``coef_ (T, P)``, ``intercept_ (T,)``, ``mask_ (T, P)`` bool, ``alpha_``, ``feature_mean_``,
    ``feature_std_ (P,)``, ``target_std_ (T,)``, ``monomials_ (P, d)``, ``feature_names_``,
    ``target_names_``, ``joint_names_``, ``helper_names_``, ``cv_alphas_ (A,)`` and ``cv_mse_ (K, A, T)``
    (None unless ``alpha="cv"``). ``alpha_`` is a float, or a ``(T,)`` tensor with ``cv_per_target``.
    Tensors are float64.
    """

    def __init__(self, config: ControllerConfig | None = None, **overrides) -> None:
        cfg = ControllerConfig() if config is None else config
        unknown = sorted(set(overrides) - {f.name for f in fields(ControllerConfig)})
        if unknown:
            raise TypeError(f"LassoController: unknown settings {unknown}; valid: {[f.name for f in fields(cfg)]}")
        cfg = replace(cfg, **overrides)
        cfg.validate("LassoController")
        self.config = cfg
        self.alpha, self.degree, self.interactions = cfg.alpha, cfg.degree, cfg.interactions
        self.fit_intercept, self.max_iter, self.tol = cfg.fit_intercept, cfg.max_iter, cfg.tol
        self.n_alphas, self.alpha_min_ratio = cfg.n_alphas, cfg.alpha_min_ratio
        self.cv_folds, self.cv_rule, self.cv_seed = cfg.cv_folds, cfg.cv_rule, cfg.cv_seed
        self.cv_per_target, self.cv_patience = bool(cfg.cv_per_target), cfg.cv_patience
        self._module: ControllerModule | None = None

    # ----------------------------------------------------------------------------------------- fit
    def fit(
        self,
        rotations: Tensor,
        skeleton: Skeleton,
        helper_translation: Tensor,
        helper_rotation: Tensor,
        helper_scale: Tensor,
        rest_translation: Tensor,
        rest_rotation: Tensor,
        rest_scale: Tensor,
        helper_names: Sequence[str] | None = None,
    ) -> LassoController:
        """Fit the controller.

        Args:
            rotations: ``(Q, J, 4)`` local joint rotations of the training poses.
            skeleton: the skeleton (rest rotations, parents, joint names).
            helper_translation, helper_rotation, helper_scale: ``(Q, H, 3)``, ``(Q, H, 4)``, ``(Q, H, 3)``
                per-pose helper local TRS (e.g. from the SSDS fit).
            rest_translation, rest_rotation, rest_scale: ``(H, 3)``, ``(H, 4)``, ``(H, 3)`` helper rest TRS.
            helper_names: ``H`` names (default ``helper_<h>``).

        Raises:
            ValueError: fewer than 2 poses, bad shapes, non-finite inputs, non-positive scales.
        """
        skeleton.check_pose(rotations, "LassoController.fit: rotations")
        if rotations.dim() != 3:
            raise InputError(f"LassoController.fit: rotations must have shape (Q, J, 4), got {tuple(rotations.shape)}")
        Q = rotations.shape[0]
        if Q < 2:
            raise InputError(f"LassoController.fit: need at least 2 training poses, got {Q}")
        for name, x in [
            ("rotations", rotations),
            ("helper_translation", helper_translation),
            ("helper_rotation", helper_rotation),
            ("helper_scale", helper_scale),
            ("rest_translation", rest_translation),
            ("rest_rotation", rest_rotation),
            ("rest_scale", rest_scale),
        ]:
            if not bool(torch.isfinite(x).all()):
                raise InputError(f"LassoController.fit: {name} has non-finite values")
        f64 = torch.float64
        sk = skeleton.to(f64)
        rot = rotations.to(f64)
        rest = (rest_translation.to(f64), rest_rotation.to(f64), rest_scale.to(f64))
        Y = encode_targets(helper_translation.to(f64), helper_rotation.to(f64), helper_scale.to(f64), *rest)
        if Y.shape[0] != Q:
            raise InputError(f"LassoController.fit: {Q} poses but helper targets for {Y.shape[0]}")
        H = Y.shape[1]
        Y = Y.reshape(Q, TARGETS_PER_HELPER * H)
        if not bool(torch.isfinite(Y).all()):
            raise InputError("LassoController.fit: the helper targets are non-finite")
        self.joint_names_ = list(sk.names)
        self.parents_ = sk.parents.tolist()
        self.helper_names_ = list(helper_names) if helper_names is not None else [f"helper_{h}" for h in range(H)]
        if len(self.helper_names_) != H:
            raise InputError(f"LassoController.fit: expected {H} helper names, got {len(self.helper_names_)}")
        self.rest_rotations_ = sk.rest_rotations.clone()
        self.helper_rest_ = tuple(x.clone() for x in rest)
        self.monomials_ = monomials(sk.num_joints, self.degree, self.interactions, self.parents_)
        P = self.monomials_.shape[0]
        if Q < P and H > 0:
            warnings.warn(
                f"LassoController.fit: {Q} training poses for {P} features (degree={self.degree}, "
                f"interactions={self.interactions!r}); LASSO still selects a sparse model, but consider more "
                "poses, a lower degree or fewer interactions",
                UserWarning,
                stacklevel=2,
            )
        F = evaluate_monomials(relative_vector(rot, self.rest_rotations_).flatten(1), self.monomials_)
        self.feature_mean_ = F.mean(0) if self.fit_intercept else torch.zeros(P, dtype=f64)
        self.feature_std_ = _std(F)
        # the training range, rest pose (all features 0) included, for the module's clamp
        self.feature_min_, self.feature_max_ = F.amin(0).clamp(max=0.0), F.amax(0).clamp(min=0.0)
        self.target_std_ = _std(Y)
        Z = (F - self.feature_mean_) / self.feature_std_
        Ys = Y / self.target_std_
        kw = dict(fit_intercept=self.fit_intercept, max_iter=self.max_iter, tol=self.tol)
        if self.alpha == "cv":
            r = lasso_cv(
                Z,
                Ys,
                n_alphas=self.n_alphas,
                alpha_min_ratio=self.alpha_min_ratio,
                folds=self.cv_folds,
                rule=self.cv_rule,
                per_target=self.cv_per_target,
                patience=self.cv_patience,
                seed=self.cv_seed,
                **kw,
            )
            self.alpha_, self.coef_, self.intercept_ = r.alpha, r.coef, r.intercept
            self.cv_alphas_, self.cv_mse_ = r.alphas, r.mse
        else:
            self.alpha_ = float(self.alpha)
            self.coef_, self.intercept_ = lasso(Z, Ys, self.alpha_, **kw)
            self.cv_alphas_ = self.cv_mse_ = None
        self.mask_ = self.coef_ != 0
        self._module = self.to_module(dtype=f64)
        return self

    # ------------------------------------------------------------------------------------- queries
    def _check_fitted(self) -> None:
        if self._module is None:
            raise RuntimeError("LassoController: call fit() (or from_module()) first")

    @property
    def feature_names_(self) -> list[str]:
        self._check_fitted()
        return feature_names(self.monomials_, self.joint_names_)

    @property
    def target_names_(self) -> list[str]:
        self._check_fitted()
        return target_names(self.helper_names_)

    def features(self, rotations: Tensor) -> Tensor:
        """Raw pose features ``(N, P)`` of local rotations ``(N, J, 4)`` (float64)."""
        self._check_fitted()
        return self._module.features(rotations.to(torch.float64))

    def transform(self, rotations: Tensor) -> Tensor:
        """Standardised features ``z (N, P)`` (the LASSO design matrix), float64."""
        return (self.features(rotations) - self.feature_mean_) / self.feature_std_

    def transform_targets(self, translation: Tensor, rotation: Tensor, scale: Tensor) -> Tensor:
        """Scaled targets ``(N, T)`` (the LASSO responses) of helper local TRS ``(N, H, 3 | 4 | 3)``, float64."""
        self._check_fitted()
        f64 = torch.float64
        y = encode_targets(translation.to(f64), rotation.to(f64), scale.to(f64), *self.helper_rest_)
        return y.flatten(1) / self.target_std_

    def predict(self, rotations: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Helper local TRS ``t (N, H, 3)``, ``q (N, H, 4)`` unit, ``s (N, H, 3)`` for local rotations ``(N, J, 4)``.

        Computed in float64 and returned in the dtype of ``rotations``.
        """
        self._check_fitted()
        with torch.no_grad():
            out = self._module(rotations.to(torch.float64))
        return tuple(x.to(rotations.dtype) for x in out)

    def drivers(self, h: int, threshold: float = 0.0) -> list[int]:
        """Sorted indices of the joints with a nonzero coefficient for helper ``h`` (any of its 9 targets).

        With ``threshold > 0`` only joints with a standardised coefficient above ``threshold`` times
        the helper's largest one count (LASSO keeps tiny noise-fitting coefficients at small alphas).
        """
        self._check_fitted()
        H = len(self.helper_names_)
        if not 0 <= h < H:
            raise IndexError(f"LassoController.drivers: helper index {h} out of range [0, {H})")
        rows = self.coef_[TARGETS_PER_HELPER * h : TARGETS_PER_HELPER * (h + 1)].abs().amax(0)  # (P,)
        keep = (rows > threshold * float(rows.max())) & (rows != 0) if rows.numel() else rows != 0
        fj = feature_joints(self.monomials_, len(self.joint_names_))
        return sorted(set().union(*(fj[p] for p in torch.nonzero(keep)[:, 0].tolist())))

    def driver_names(self, h: int, threshold: float = 0.0) -> list[str]:
        """Names of :meth:`drivers`."""
        return [self.joint_names_[j] for j in self.drivers(h, threshold)]

    # ------------------------------------------------------------------------------ module round trip
    def to_module(self, dtype: torch.dtype = torch.float32, trainable: bool = False) -> ControllerModule:
        """A new :class:`ControllerModule` holding this controller (coefficients copied)."""
        if not hasattr(self, "coef_"):
            raise RuntimeError("LassoController: call fit() (or from_module()) first")
        info = {
            "joint_names": list(self.joint_names_),
            "helper_names": list(self.helper_names_),
            "parents": list(self.parents_),
            "degree": int(self.degree),
            "interactions": str(self.interactions),
            "fit_intercept": bool(self.fit_intercept),
            "alpha": self.alpha_.tolist() if isinstance(self.alpha_, Tensor) else float(self.alpha_),
        }
        t0, q0, s0 = self.helper_rest_
        m = ControllerModule(
            self.rest_rotations_,
            self.monomials_,
            self.feature_mean_,
            self.feature_std_,
            self.coef_,
            self.intercept_,
            self.target_std_,
            t0,
            q0,
            s0,
            mask=self.mask_,
            info=info,
            feature_min=self.feature_min_,
            feature_max=self.feature_max_,
        ).to(dtype)
        return m.set_trainable(True) if trainable else m

    @classmethod
    def from_module(cls, module: ControllerModule) -> LassoController:
        """A fitted controller from a (possibly refined) module: coefficients ``coef * mask``."""
        info = module.info
        J, H = module.num_joints, module.num_helpers
        alpha = info.get("alpha", 0.0)
        c = cls(
            alpha=0.0 if isinstance(alpha, list) else float(alpha),
            degree=int(info.get("degree", module.monomials.shape[1])),
            interactions=str(info.get("interactions", "joint")),
            fit_intercept=bool(info.get("fit_intercept", True)),
        )
        f64 = torch.float64
        with torch.no_grad():
            c.joint_names_ = list(info.get("joint_names", [f"joint_{j}" for j in range(J)]))
            c.helper_names_ = list(info.get("helper_names", [f"helper_{h}" for h in range(H)]))
            c.parents_ = list(info.get("parents", [-1] * J))
            c.rest_rotations_ = module.rest_rotations.detach().to(f64).clone()
            c.monomials_ = module.monomials.detach().clone()
            c.feature_mean_ = module.feature_mean.detach().to(f64).clone()
            c.feature_std_ = module.feature_std.detach().to(f64).clone()
            c.feature_min_ = module.feature_min.detach().to(f64).clone()
            c.feature_max_ = module.feature_max.detach().to(f64).clone()
            c.target_std_ = module.target_std.detach().to(f64).clone()
            c.coef_ = module.effective_coef().detach().to(f64).clone()
            c.intercept_ = module.intercept.detach().to(f64).clone()
            c.mask_ = module.mask.detach() != 0
            c.helper_rest_ = tuple(
                x.detach().to(f64).clone()
                for x in (module.helper_rest_translation, module.helper_rest_rotation, module.helper_rest_scale)
            )
        c.alpha_ = torch.tensor(alpha, dtype=f64) if isinstance(alpha, list) else float(alpha)
        c.cv_alphas_ = c.cv_mse_ = None
        c._module = c.to_module(dtype=f64)
        return c
