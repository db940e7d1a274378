"""torchrig.evaluate.config.EvaluateConfig: defaults, and the run config's evaluate section builds it."""

from torchrig.config import load_config
from torchrig.evaluate.config import EvaluateConfig


def test_defaults_and_validate():
    cfg = EvaluateConfig()
    assert (cfg.baseline, cfg.image, cfg.poses) == (True, True, None)
    cfg.validate()
    EvaluateConfig(baseline=False, image=False, poses="extra.npz").validate("evaluate")


def test_the_run_config_section_is_an_evaluate_config():
    cfg = load_config(None, ["evaluate.baseline=false", "evaluate.image=false"])
    assert type(cfg.evaluate) is EvaluateConfig
    assert cfg.evaluate.baseline is False and cfg.evaluate.image is False and cfg.evaluate.poses is None
