"""The ``refine`` section of a run's config: every setting of :func:`torchrig.refine.refine`, with its one default."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torchrig.configtools import check_fields, is_int, is_number
from torchrig.threads import THREADS_HELP, Threads, is_threads

__all__ = ["RefineConfig"]


@dataclass
class RefineConfig:
    """Settings of :func:`refine` (the ``refine`` section of a run's config); every field has a default.

    enabled: run it in the pipeline (default True; :func:`refine` itself ignores it).
    iterations: optimiser steps (default 500; 0 returns the input).
    lr: Adam learning rate (default 1e-2).
    batch_poses: training poses per step, a seeded random minibatch (default 64; 0 = all poses).
    num_threads: torch CPU threads while refining: ``"auto"`` (default: every idle core the process may use,
        :func:`torchrig.threads.resolve_threads`), a count, or 0 (torch's setting).
    patience: stop once the held-back error (every 10th training pose, checked every 10 steps) has not fallen by
        ``min_improvement`` for this share of the iterations (default 0.2; 0: run every iteration). Measured,
        held-out RMSE against every iteration: CesiumMan DQS and the 1,728-vertex quadruped (500 iterations)
        within 0.03 %, the biped DQS (1500 iterations) equal; a fixed 100 steps cost the biped 1.5 %.
    min_improvement: the relative fall of the held-back RMSE that counts as progress for ``patience`` (default
        1e-3).
    method: ``"masked"`` (weights on the fixed supports, coefficients inside the LASSO pattern) or
        ``"joint"`` (:mod:`torchrig.refine.end_to_end`: supports re-selected between phases, helper binds
        trained, and with ``learn_pattern`` every coefficient trained with an L1 proximal step) (default
        ``"joint"``: held-out RMSE 0.88-0.99x ``"masked"``'s on cylinder, psd_arm and muscle_leg,
        1.004x on big_arm, docs/benchmarks.md).
    l1: joint: L1 weight of the controller coefficients, relative to the starting training loss (default 1e-3).
    phases: joint: phases, each a wide stage (softmax over the candidates) then a top-K stage (default 1;
        3 was worse on cylinder: each phase restarts the learning-rate schedule).
    candidates_extra: joint: candidate bones per vertex beyond its K, from its mesh neighbours' supports
        (default 0: the supports stay fixed; 4 gained 0.7-2 % held-out RMSE on muscle_leg and cylinder but
        lost 11 % on the small RiggedSimple/DQS run, docs/benchmarks.md).
    candidate_rings: joint: mesh rings searched for those candidates (default 2).
    train_bind: joint: train the helpers' bind (rest) transforms (default True).
    learn_pattern: joint: learn the controller's sparsity pattern by the L1 proximal step (default False:
        keep the LASSO pattern and train the coefficients inside it; learning it over-fitted muscle_leg).
    debias: joint: the last stage re-fits the learned coefficient pattern without L1 (default True).
    resolve: re-solve every vertex's weights by top-K NNLS against the controller's predicted helper transforms
        on the training poses (:mod:`torchrig.refine.resolve`): ``"before"`` refine, ``"after"`` it, ``"both"``
        (default: held-out RMSE 0.1548 -> 0.1509 % on biped_dqs and 0.1864 -> 0.1833 % on quadruped_dqs, every
        clip as good or better, docs/benchmarks.md, "Measurements behind the defaults") or ``"none"`` (no re-solve).
    """

    enabled: bool = True
    iterations: int = 500
    lr: float = 1e-2
    batch_poses: int = 64
    num_threads: Threads = "auto"
    patience: float = 0.2
    min_improvement: float = 1e-3
    method: Literal["masked", "joint"] = "joint"
    l1: float = 1e-3
    phases: int = 1
    candidates_extra: int = 0
    candidate_rings: int = 2
    train_bind: bool = True
    learn_pattern: bool = False
    debias: bool = True
    resolve: Literal["none", "before", "after", "both"] = "both"

    def validate(self, key: str = "RefineConfig") -> None:
        """Raise :class:`~torchrig.configtools.ConfigError` naming ``<key>.<field>``, expected and actual value."""
        check_fields(key, self, [
            ("iterations", is_int(self.iterations, 0, 10_000_000), "an integer in [0, 1e7]"),
            ("lr", is_number(self.lr, 0, lo_open=True), "a finite number > 0"),
            ("batch_poses", is_int(self.batch_poses, 0), "an integer >= 0 (0: all poses)"),
            ("num_threads", is_threads(self.num_threads), THREADS_HELP),
            ("patience", is_number(self.patience, 0, 1), "a number in [0, 1] (a share of the iterations; 0: off)"),
            ("min_improvement", is_number(self.min_improvement, 0, 0.5), "a number in [0, 0.5]"),
            ("method", self.method in ("masked", "joint"), "'masked' or 'joint'"),
            ("l1", is_number(self.l1, 0), "a finite number >= 0"),
            ("phases", is_int(self.phases, 1, 100), "an integer in [1, 100]"),
            ("candidates_extra", is_int(self.candidates_extra, 0, 64), "an integer in [0, 64]"),
            ("candidate_rings", is_int(self.candidate_rings, 1, 16), "an integer in [1, 16]"),
            ("resolve", self.resolve in ("none", "before", "after", "both"), "'none', 'before', 'after' or 'both'"),
        ])  # fmt: skip
