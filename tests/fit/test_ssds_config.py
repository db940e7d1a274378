"""torchrig.fit.ssds_config.SSDSConfig: validation of every field, and the derived budgets and learning rates."""

import pytest

from torchrig.configtools import ConfigError
from torchrig.fit.ssds_config import SSDSConfig


def test_the_defaults_are_valid():
    SSDSConfig().validate()
    SSDSConfig(max_helpers="auto").validate()


@pytest.mark.parametrize(
    ("field", "bad"),
    [
        ("max_helpers", -1), ("max_helpers", "many"), ("max_helpers", 2.5), ("auto_max_helpers", 0),
        ("auto_min_gain", 1.5), ("max_influences", 0), ("max_influences", True), ("candidates", 2),
        ("weights_iterations", 0), ("helper_iterations", 0), ("tol", -1e-3), ("tol", float("nan")),
        ("patience", 0), ("max_rounds", -1), ("max_rounds_per_helper", 0), ("target_rmse", float("inf")),
        ("region_vertices", 0), ("region_error_ratio", 1.1), ("region_max_fraction", 0.0),
        ("insertion_candidates", 0), ("insertion_mirror", "yes"), ("insertion_pairs", 1), ("helper_growth", -1),
        ("helper_reach", 0.0), ("helper_init_weight", 1.0),
        ("helper_init_weight", 0.0), ("helper_prior", -1.0), ("smoothness", -0.1), ("smoothness_sweeps", 0),
        ("dtype", "float16"), ("num_threads", -1), ("seed", -1), ("weights_lr", 0.0), ("helper_lr", -1.0),
        ("device", "tpu"), ("device", 3),
    ],
)  # fmt: skip
def test_each_bad_field_is_refused_by_name(field, bad):
    with pytest.raises(ConfigError, match=rf"fit\.{field} "):
        SSDSConfig(**{field: bad}).validate("fit")


def test_candidates_must_be_zero_or_at_least_the_influence_count():
    SSDSConfig(max_influences=3, candidates=3).validate()
    SSDSConfig(max_influences=3, candidates=0).validate()
    with pytest.raises(ConfigError, match=r"SSDSConfig\.candidates must be 0 or an integer in \[max_influences"):
        SSDSConfig(max_influences=3, candidates=2).validate()


def test_helper_and_round_budgets():
    assert SSDSConfig(max_helpers=3).helper_budget() == 3
    assert SSDSConfig(max_helpers="auto", auto_max_helpers=7).helper_budget() == 7
    assert SSDSConfig(max_helpers=3, max_rounds_per_helper=5).round_budget() == 20
    assert SSDSConfig(max_helpers=0, max_rounds_per_helper=5).round_budget() == 5
    assert SSDSConfig(max_helpers="auto", auto_max_helpers=2, max_rounds_per_helper=4).round_budget() == 12
    assert SSDSConfig(max_helpers=3, max_rounds=9).round_budget() == 9


def test_learning_rates_fill_the_per_optimiser_defaults():
    assert SSDSConfig().learning_rates() == {"helper_lr": 1.0}  # qp weights step: no learning rate
    assert SSDSConfig(helper_optimizer="adam").learning_rates() == {"helper_lr": 0.005}
    assert SSDSConfig(weights_optimizer="lbfgs").learning_rates() == {"helper_lr": 1.0, "weights_lr": 1.0}
    assert SSDSConfig(weights_optimizer="adam", weights_lr=0.2, helper_lr=0.3).learning_rates() == {
        "helper_lr": 0.3,
        "weights_lr": 0.2,
    }
    assert SSDSConfig(weights_optimizer="adam").learning_rates()["weights_lr"] == 0.05
