"""torchrig.export.config.ExportConfig: the fps bounds and the key its errors name."""

import pytest

from torchrig.configtools import ConfigError
from torchrig.export.config import ExportConfig


def test_the_defaults_and_the_edges_are_valid():
    ExportConfig().validate()
    assert (ExportConfig().bake_animations, ExportConfig().fps) == (True, 30.0)
    ExportConfig(fps=10_000).validate()
    ExportConfig(fps=1e-3, bake_animations=False).validate()


@pytest.mark.parametrize("bad", [0, -1.0, 10_000.5, float("nan"), float("inf"), "30", True])
def test_bad_fps_is_refused_naming_the_key(bad):
    with pytest.raises(ConfigError, match=r"^run\.export\.fps must be a number in \(0, 10000\], got"):
        ExportConfig(fps=bad).validate("run.export")
