"""torchrig.refine.config.RefineConfig: the bounds of every field and the key its errors name."""

import pytest

from torchrig.configtools import ConfigError
from torchrig.refine.config import RefineConfig


def test_the_defaults_and_the_edges_are_valid():
    RefineConfig().validate()
    RefineConfig(iterations=0, batch_poses=0, num_threads=0, l1=0.0, phases=100, candidates_extra=64,
                 candidate_rings=16, method="masked", resolve="none").validate()  # fmt: skip


@pytest.mark.parametrize(
    ("field", "bad"),
    [
        ("iterations", -1), ("iterations", 10_000_001), ("iterations", 1.5), ("lr", 0.0), ("lr", float("inf")),
        ("batch_poses", -1), ("num_threads", 4097), ("method", "adam"), ("l1", -1e-3), ("phases", 0),
        ("phases", 101), ("candidates_extra", 65), ("candidate_rings", 0), ("resolve", "always"),
        ("iterations", True),
    ],
)  # fmt: skip
def test_each_bad_field_is_refused_naming_the_key(field, bad):
    with pytest.raises(ConfigError, match=rf"^refine\.{field} must be .*, got"):
        RefineConfig(**{field: bad}).validate("refine")
