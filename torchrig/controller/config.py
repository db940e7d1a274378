"""The ``controller`` section of a run's config: every setting of the LASSO controller, with its one default."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torchrig.configtools import check_fields, is_int, is_number
from torchrig.controller.features import INTERACTIONS

__all__ = ["ControllerConfig"]


@dataclass
class ControllerConfig:
    """Settings of the LASSO controller (the ``controller`` section of a run's config); every field has a default.

    alpha: L1 penalty in standardised units (one for all targets), or ``"cv"`` (default): K-fold
        cross-validation over a log-spaced path with warm starts (:func:`torchrig.controller.lasso.lasso_cv`).
    degree: polynomial degree of the pose features (default 2, as in the paper; at most 4).
    interactions: ``"joint"`` (products within a joint, default), ``"parent"`` (also joint x parent),
        ``"all"``, or ``"none"`` (no products) (:mod:`torchrig.controller.features`).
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
