"""torchrig.controller.config.ControllerConfig: the bounds of every field and the key its errors name."""

import pytest

from torchrig.configtools import ConfigError
from torchrig.controller.config import ControllerConfig

pytestmark = pytest.mark.numeric  # numeric: rerun under MKL_CBWR=COMPATIBLE (.ci/run)


def test_the_defaults_and_the_edges_are_valid():
    ControllerConfig().validate()
    ControllerConfig(alpha=0.0, degree=4, interactions="all", max_iter=1, n_alphas=1000, alpha_min_ratio=1e-9,
                     cv_folds=100, cv_rule="min", cv_patience=None, cv_seed=2**63 - 1).validate()  # fmt: skip
    ControllerConfig(alpha=0.5, degree=1, interactions="none", cv_folds=2, cv_patience=1).validate()


@pytest.mark.parametrize(
    ("field", "bad"),
    [
        ("alpha", -0.1), ("alpha", "auto"), ("alpha", float("nan")), ("degree", 0), ("degree", 5), ("degree", 2.0),
        ("interactions", "pairs"), ("max_iter", 0), ("tol", 0.0), ("n_alphas", 0), ("n_alphas", 1001),
        ("alpha_min_ratio", 0.0), ("alpha_min_ratio", 1.0), ("cv_folds", 1), ("cv_folds", 101), ("cv_rule", "max"),
        ("cv_patience", 0), ("cv_seed", -1),
    ],
)  # fmt: skip
def test_each_bad_field_is_refused_naming_the_key(field, bad):
    with pytest.raises(ConfigError, match=rf"^controller\.{field} must be .*, got"):
        ControllerConfig(**{field: bad}).validate("controller")
