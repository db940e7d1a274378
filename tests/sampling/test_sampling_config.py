"""torchrig.sampling.config.SamplingConfig: bounds of every field and the key its errors name."""

import pytest

from torchrig.configtools import ConfigError
from torchrig.sampling.config import MAX_BUDGET, MAX_TEST_POSES, SamplingConfig
from torchrig.sampling.rom import JointRom, RomConfig

pytestmark = pytest.mark.numeric  # numeric: rerun under MKL_CBWR=COMPATIBLE (.ci/run)


def test_the_defaults_and_the_bounds_are_valid():
    SamplingConfig().validate()
    SamplingConfig(budget=MAX_BUDGET, per_joint=1000, test_poses=MAX_TEST_POSES, test_seed=2**63 - 1,
                   baked_test_fraction=0.999).validate()  # fmt: skip
    SamplingConfig(budget=1, per_joint=1, test_poses=1, test_seed=0, baked_test_fraction=1e-6).validate()


@pytest.mark.parametrize(
    ("field", "bad", "says"),
    [
        ("budget", MAX_BUDGET + 1, rf"an integer in \[1, {MAX_BUDGET}\]"),
        ("budget", 2.0, "an integer"),
        ("per_joint", 1001, r"an integer in \[1, 1000\]"),
        ("test_poses", 0, rf"an integer in \[1, {MAX_TEST_POSES}\]"),
        ("test_poses", MAX_TEST_POSES + 1, "an integer"),
        ("test_seed", -1, r"an integer in \[0, 2\^63\)"),
        ("baked_test_fraction", 0.0, r"in \(0, 1\)"),
        ("baked_test_fraction", 1.0, r"in \(0, 1\)"),
        ("baked_test_fraction", float("nan"), r"in \(0, 1\)"),
    ],
)
def test_each_bad_field_is_refused_naming_the_key(field, bad, says):
    with pytest.raises(ConfigError, match=rf"^train\.sampling\.{field} must be {says}"):
        SamplingConfig(**{field: bad}).validate("train.sampling")


def test_range_of_motion_errors_are_prefixed_with_the_key():
    with pytest.raises(ConfigError, match=r"^mine\.limits\.swing must be in \[0, 180\] degrees, got 200"):
        SamplingConfig(limits=RomConfig(swing=200.0)).validate("mine")
    with pytest.raises(ConfigError, match=r"^sampling\.joints\['arm\*'\]\.twist must be in \[0, 180\] degrees"):
        SamplingConfig(limits=RomConfig(joints=[JointRom(name="arm*", twist=-5.0)])).validate()
    SamplingConfig(limits=RomConfig(swing=30.0, joints=[JointRom(name="leg", swing=10.0)])).validate()
