"""The ``sampling`` section of a run's config: training and held-out poses, with their one set of defaults."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from torchrig.configtools import ConfigError, check_fields, is_int, is_number
from torchrig.sampling.rom import RomConfig, RomMode

__all__ = ["SamplingConfig", "MAX_BUDGET", "MAX_TEST_POSES", "AUTO_BUDGET_MIN", "AUTO_BUDGET_PER_FEATURE"]

#: Largest ``sampling.budget`` accepted. Two-step selection grows about quadratically with the budget
#: (cylinder demo, 2050 vertices, one thread: 300 poses 0.7 s, 1000 poses 2.7 s, 3000 poses 19 s, 10000 poses
#: 239 s; docs/design.md section 5 has the command), and the training set ``(Q, V, 3)`` is held in memory and
#: in the checkpoint; the shipped configs use 60-400.
MAX_BUDGET = 10_000
#: ``sampling.budget: auto``: at least this many training poses ...
AUTO_BUDGET_MIN = 300
#: ... and at least this many per coefficient of a helper's controller (its ``P`` pose features + the intercept)
AUTO_BUDGET_PER_FEATURE = 1.5
#: Largest ``sampling.test_poses`` accepted (the held-out set ``(Q, V, 3)`` is kept in the checkpoint).
MAX_TEST_POSES = 20_000
_SEED = (0, 2**63 - 1)


@dataclass
class SamplingConfig:
    """Training and held-out poses.

    method: ``"two_step"`` (per-joint grid + selection, default) or ``"random"`` (baseline).
    budget: number of training poses (at most :data:`MAX_BUDGET`), or ``"auto"`` (default): enough poses for the
        controller, ``max(AUTO_BUDGET_MIN, ceil(AUTO_BUDGET_PER_FEATURE * (P + 1)))`` with ``P`` its pose features
        (``controller.degree``, ``controller.interactions``, the skeleton: ``9 J`` at the default degree 2), i.e.
        300 up to 22 joints and 663 for a 49-joint character (:meth:`resolve_budget`); an integer is used as
        given.
    per_joint: per-joint grid samples in step 1 (default 24; at most 1000).
    test_poses: random held-out poses inside the limits (default 200; at most :data:`MAX_TEST_POSES`).
    test_seed: seed of the held-out poses; must differ from ``run.seed`` (default 1234).
    baked_test_fraction: for baked sources, share of stored poses held out (default 0.2, in (0, 1)).
    rom: range of motion of training and test poses: ``"skeleton"`` (the source's limits, default) or
        ``"clips"`` (each joint's range in the animation clips plus ``limits.margin``); see
        :mod:`torchrig.sampling.rom`.
    limits: global cone, clip margin and per-joint limits in degrees (:class:`~torchrig.sampling.rom.RomConfig`).
    """

    method: Literal["two_step", "random"] = "two_step"
    budget: int | Literal["auto"] = "auto"
    per_joint: int = 24
    test_poses: int = 200
    test_seed: int = 1234
    baked_test_fraction: float = 0.2
    rom: RomMode = "skeleton"
    limits: RomConfig = field(default_factory=RomConfig)

    def validate(self, key: str = "sampling") -> None:
        check_fields(key, self, [
            ("budget", self.budget == "auto" or is_int(self.budget, 1, MAX_BUDGET),
             f"an integer in [1, {MAX_BUDGET}] (MAX_BUDGET: selection time grows ~quadratically) "
             "or 'auto'"),
            ("per_joint", is_int(self.per_joint, 1, 1000), "an integer in [1, 1000]"),
            ("test_poses", is_int(self.test_poses, 1, MAX_TEST_POSES), f"an integer in [1, {MAX_TEST_POSES}]"),
            ("test_seed", is_int(self.test_seed, *_SEED), "an integer in [0, 2^63)"),
            ("baked_test_fraction", is_number(self.baked_test_fraction, 0, 1, lo_open=True)
             and self.baked_test_fraction < 1, "in (0, 1)"),
        ])  # fmt: skip
        try:  # the range of motion checks its own degrees (torchrig.sampling.rom)
            self.limits.validate()
            for entry in self.limits.joints:
                entry.validate()
        except ValueError as e:
            raise ConfigError(f"{key}.{e}") from None

    def resolve_budget(self, num_features: int) -> int:
        """The number of training poses: ``budget`` as given, or under ``"auto"`` enough for a controller of
        ``num_features`` pose features (``P``): ``max(AUTO_BUDGET_MIN, ceil(AUTO_BUDGET_PER_FEATURE * (P + 1)))``,
        at most :data:`MAX_BUDGET`."""
        if self.budget != "auto":
            return int(self.budget)
        return min(MAX_BUDGET, max(AUTO_BUDGET_MIN, math.ceil(AUTO_BUDGET_PER_FEATURE * (int(num_features) + 1))))
