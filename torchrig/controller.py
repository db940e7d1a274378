"""The sparse linear controller: helper-bone local TRS as a LASSO-selected linear function of pose features.

Model (features and targets are defined in :mod:`torchrig.features`; the solver is :mod:`torchrig.lasso`)::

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

import copy
import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Literal

import torch
from torch import Tensor, nn

from torchrig.configtools import check_fields, is_int, is_number
from torchrig.features import (
    INTERACTIONS,
    TARGETS_PER_HELPER,
    decode_targets,
    encode_targets,
    evaluate_monomials,
    feature_joints,
    feature_names,
    monomials,
    relative_vector,
    target_names,
)
from torchrig.lasso import lasso, lasso_cv
from torchrig.skeleton import Skeleton

__all__ = ["ControllerConfig", "ControllerModule", "LassoController"]

_CONST_STD = 1e-10  # a column with std <= this (relative to 1 + its max |value|) is constant: std set to 1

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
        monomials: ``(P, d)`` long, feature monomials (:func:`torchrig.features.monomials`).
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
                raise ValueError(f"ControllerModule.{name}: expected shape {shape}, got {tuple(x.shape)}")
            x = x.detach().long() if name == "monomials" else x.detach().to(dt)
            self.register_buffer(name, x.clone())
        if monomials.dim() != 2 or (P and not 0 <= int(monomials.min()) <= int(monomials.max()) <= 3 * J):
            raise ValueError(f"ControllerModule.monomials: expected (P, d) indices in [0, {3 * J}], got {monomials}")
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
            raise ValueError(f"ControllerModule: rotations must have shape (N, {J}, 4), got {tuple(rotations.shape)}")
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


def _std(x: Tensor) -> Tensor:
    """Population std per column ``(P,)`` with constant columns set to 1."""
    if x.shape[1] == 0:
        return x.new_ones(0)
    std = x.std(0, correction=0)
    const = std <= _CONST_STD * (1.0 + x.abs().amax(0))
    return torch.where(const, torch.ones_like(std), std)


@dataclass
class ControllerConfig:
    """Settings of the LASSO controller (the ``controller`` section of a run's config); every field has a default.

    alpha: L1 penalty in standardised units (one for all targets), or ``"cv"`` (default): K-fold
        cross-validation over a log-spaced path with warm starts (:func:`torchrig.lasso.lasso_cv`).
    degree: polynomial degree of the pose features (default 2, as in the paper; at most 4).
    interactions: ``"joint"`` (products within a joint, default), ``"parent"`` (also joint x parent),
        ``"all"``, or ``"none"`` (no products) (:mod:`torchrig.features`).
    fit_intercept: center features and targets (scikit-learn's default) instead of anchoring the fit at
        rest. Default False: anchored, the rest pose gives exactly the rest mesh (refine keeps it so), and
        real animation clips, which stay near rest, fit far better (RiggedSimple's clip: 0.17% -> 0.03%
        RMSE of the bbox diagonal) for a small cost on extreme random poses.
    max_iter, tol: coordinate-descent sweeps and duality-gap tolerance, relative (defaults 5000, 1e-6).
    n_alphas, alpha_min_ratio: the CV path, ``alpha_max`` down to ``alpha_min_ratio * alpha_max``
        (defaults 30, 1e-3).
    cv_folds, cv_seed: K (default 5) and the seed of the (deterministic) fold permutation (default 0).
    cv_rule: ``"1se"`` (default): the largest alpha within one standard error of the least CV error;
        ``"min"``: the least CV error.
    cv_per_target: choose an alpha per target (default) rather than one for all; ``alpha_`` is then a
        ``(T,)`` tensor.
    cv_patience: stop the path after this many alphas without a new CV minimum (default 5; None: never).
    """

    alpha: float | str = "cv"
    degree: int = 2
    interactions: Literal["none", "joint", "parent", "all"] = "joint"
    fit_intercept: bool = False
    max_iter: int = 5000
    tol: float = 1e-6
    n_alphas: int = 30
    alpha_min_ratio: float = 1e-3
    cv_folds: int = 5
    cv_rule: Literal["1se", "min"] = "1se"
    cv_per_target: bool = True
    cv_patience: int | None = 5
    cv_seed: int = 0

    def validate(self, key: str = "ControllerConfig") -> None:
        """Raise :class:`~torchrig.configtools.ConfigError` naming ``<key>.<field>``, expected and actual value."""
        check_fields(key, self, [
            ("alpha", self.alpha == "cv" or is_number(self.alpha, 0), "a finite number >= 0 or 'cv'"),
            ("degree", is_int(self.degree, 1, 4), "an integer in [1, 4]"),
            ("interactions", self.interactions in INTERACTIONS, f"one of {INTERACTIONS}"),
            ("max_iter", is_int(self.max_iter, 1, 10_000_000), "an integer in [1, 1e7]"),
            ("tol", is_number(self.tol, 0, lo_open=True), "a finite number > 0"),
            ("n_alphas", is_int(self.n_alphas, 1, 1000), "an integer in [1, 1000]"),
            ("alpha_min_ratio", is_number(self.alpha_min_ratio, 0, 1, lo_open=True) and self.alpha_min_ratio < 1,
             "in (0, 1)"),
            ("cv_folds", is_int(self.cv_folds, 2, 100), "an integer in [2, 100]"),
            ("cv_rule", self.cv_rule in ("1se", "min"), "'1se' or 'min'"),
            ("cv_patience", self.cv_patience is None or is_int(self.cv_patience, 1), "null or an integer >= 1"),
            ("cv_seed", is_int(self.cv_seed, 0, 2**63 - 1), "an integer in [0, 2^63)"),
        ])  # fmt: skip


class LassoController:
    """LASSO controller with a scikit-learn-style API (see the module docstring for the model).

    Args:
        config: a :class:`ControllerConfig` (its fields are the settings; default ``ControllerConfig()``).
        **overrides: fields of the config to replace, e.g. ``LassoController(alpha=0.1, degree=1)``.
            The settings are also attributes: ``self.alpha``, ``self.degree``, ...

    Why the CV defaults: on synthetic rigs (J=20, H=20, each helper driven by one joint, 300-500
    poses, noisy targets), one shared alpha at the least CV error kept 16-18 of the 20 joints as
    drivers of every helper; the shared 1-SE rule 8-11; per-target 1-SE 1.5-2.4, with held-out
    errors of the same order (translation even lower, since noise-free and noisy targets no longer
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
            raise ValueError(f"LassoController.fit: rotations must have shape (Q, J, 4), got {tuple(rotations.shape)}")
        Q = rotations.shape[0]
        if Q < 2:
            raise ValueError(f"LassoController.fit: need at least 2 training poses, got {Q}")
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
                raise ValueError(f"LassoController.fit: {name} has non-finite values")
        f64 = torch.float64
        sk = skeleton.to(f64)
        rot = rotations.to(f64)
        rest = (rest_translation.to(f64), rest_rotation.to(f64), rest_scale.to(f64))
        Y = encode_targets(helper_translation.to(f64), helper_rotation.to(f64), helper_scale.to(f64), *rest)
        if Y.shape[0] != Q:
            raise ValueError(f"LassoController.fit: {Q} poses but helper targets for {Y.shape[0]}")
        H = Y.shape[1]
        Y = Y.reshape(Q, TARGETS_PER_HELPER * H)
        if not bool(torch.isfinite(Y).all()):
            raise ValueError("LassoController.fit: the helper targets are non-finite")
        self.joint_names_ = list(sk.names)
        self.parents_ = sk.parents.tolist()
        self.helper_names_ = list(helper_names) if helper_names is not None else [f"helper_{h}" for h in range(H)]
        if len(self.helper_names_) != H:
            raise ValueError(f"LassoController.fit: expected {H} helper names, got {len(self.helper_names_)}")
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
