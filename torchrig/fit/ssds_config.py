"""Settings of the SSDS fit: :class:`SSDSConfig` (the ``fit`` section of a run's config).

Kept apart from :mod:`torchrig.fit.ssds` (the fitter) only for size; the fitter owns it and validates it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torchrig.configtools import check_device, check_fields, is_int, is_number
from torchrig.threads import THREADS_HELP, Threads, is_threads

__all__ = ["SSDSConfig"]


@dataclass
class SSDSConfig:
    """Settings of the SSDS fit (every field has a default).

    max_helpers: helper-bone budget ``H`` (default 4; 0 fits skin weights only), or ``"auto"``: insert helpers
        while the helpers lower the held-back RMSE through a stand-in controller by at least ``auto_min_gain``
        (relative) each, up to ``auto_max_helpers``; after two helpers that gain less, both are removed again
        (:class:`torchrig.fit.heldback.AutoHelperBudget`; each converged helper count's ``heldback_rmse_pct``
        and ``heldback_gain`` are in the history).
    auto_max_helpers: the cap of ``max_helpers: "auto"`` (default 16).
    auto_min_gain: the relative held-back gain per helper required under ``"auto"`` (default 0.01: 1 % of the
        held-back RMSE of the last accepted count, per helper added since; 0.02 stopped biped_dqs at 6 and
        quadruped_dqs at 2 helpers, both worse than 8 on held-out poses, docs/benchmarks.md).
    max_influences: ``K``, non-zero weights per vertex (default 4).
    candidates: ``C``, candidate bones per vertex (default 0: ``min(J + max_helpers, 2 K)``).
    init_weights: ``"auto"`` (default: the source's skin weights if it has them, else the
        dependency matrix if given, else proximity to the bones), ``"source"``, ``"dependency"``
        or ``"proximity"``.
    weights_optimizer: ``"qp"`` (default: the exact per-vertex QP on the simplex, the paper's
        closed-form step), ``"lbfgs"`` or ``"adam"`` (autograd on softmax logits).
    weights_iterations: iterations per stage of the LBFGS/Adam weights step (default 100).
    weights_lr: learning rate of that optimiser (default None: 1.0 for LBFGS, 0.05 for Adam).
    helper_optimizer: ``"lm"`` (default: per-pose Levenberg-Marquardt with analytic Jacobians),
        ``"lbfgs"`` or ``"adam"`` (autograd) for the per-pose helper transforms.
    helper_iterations: iterations of the helper step (default 30; ``"lm"`` stops a pose once it has converged).
    helper_lr: its learning rate (default None: 1.0 for LBFGS, 0.005 for Adam).
    helper_prior: weight ``nu`` of the helpers' displacement prior, added to the helper step's objective:
        ``nu sum_q sum_h sum_{i: w_ih > 0} ||(X_qh - M_{q,p(h)}) v~_i||^2``, how far each helper would move its
        vertices away from its parent's rigid motion at full weight (default 3e-3; 0: the plain objective).
        Without it a helper can trade weight for amplitude (weights ~0.001, transforms hundreds of bbox
        diagonals) that the controller cannot predict (:func:`torchrig.fit.quadratic.add_displacement_prior`).
    controller_pull: weight ``mu`` of the pull of each helper's per-pose transforms toward what a controller
        reproduces of them, added to the helper step like ``helper_prior`` with the target ``X^_qh`` instead of the
        parent's matrix: ``mu sum_q sum_h sum_{i: w_ih > 0} ||(X_qh - X^_qh) v~_i||^2``, ``X^`` the ridge stand-in
        controller's prediction from the pose, refitted at every helper step
        (:func:`torchrig.fit.heldback.controller_skin_transforms`; default 0.0: off).
    replace_min_gain: a helper whose relative held-back gain through the stand-in controller stays below this once
        the fit has converged with it is removed again and another region tried, away from its parent joint
        (:class:`torchrig.fit.replacement.HelperReplacement`); after ``replace_retries`` rejections in a row the
        fit stops with the helpers that paid (``stop: "helper_gain"``). Default -0.02: a helper that makes the
        held-back RMSE worse by more than 2 % (a margin for the stand-in's noise) is replaced. Measured on every
        config: the quadruped DQS (its eighth helper at -2.7 %) goes from 0.1317 to 0.1130 % held-out at H = 8 and
        from 0.0812 to 0.0734 % at 16, RiggedSimple DQS from 0.0407 to 0.0337 %, every other case at H = 8 is
        unchanged. Tighter margins cost CesiumMan DQS: -0.005 stopped its H = 16 fit at 8 helpers (0.4204 against
        0.4116 % with all 16: its helpers at -0.6 to -1.8 % on the held-back poses still pay held out), 0 replaced a
        helper at -0.06 % at H = 8 and made it 1.8 % worse (docs/benchmarks.md, "Measurements behind the defaults").
        None: every helper of the budget is kept. Ignored under ``max_helpers: "auto"``, which has its own rule.
    replace_retries: rejections in a row that end the fit under ``replace_min_gain`` (default 2).
    replace_min_poses_per_feature: helpers are replaced only when the stand-in controller has at least this many
        training poses (those not held back) per pose feature (9 per joint; default 2.0: 430 poses for 24 joints).
        With fewer, its held-back gain means little: on CesiumMan DQS (19 joints) with 200 training poses, 1.05 per
        feature, it measured -18 % and -34 % for helpers that lower the held-out error; on psd_arm with 30 poses
        (1.0 per feature) -34 %. The character configs' 700 poses give 2.7-3.7, RiggedSimple's 120 give 6.
    tol: relative loss improvement per round below which a round counts as stalled (default 5e-3).
    patience: stalled rounds in a row that mean "converged" at the current helper count (default 2).
    max_rounds: total rounds (block-coordinate iterations), a hard stop (default 0: ``(max_helpers + 1) x
        max_rounds_per_helper``, enough for every helper of the budget, plus ``max_rounds_per_helper`` for each
        helper replaced under ``replace_min_gain``; a smaller value that ends the fit
        before the budget is reached is warned about and recorded as ``stop: "max_rounds"``).
    max_rounds_per_helper: rounds at one helper count before inserting the next regardless (default 10).
    target_rmse: stop once the training RMSE falls to this fraction of the bbox diagonal
        (default 0.0: never stop early).
    rigid_helpers: fix every helper's scale to 1 (I3D 2015 rigid helpers; default False).
    max_log_scale: each per-pose helper log-scale stays within ``+-max_log_scale`` in the helper step and at
        insertion (default 1.5: scales 0.22 to 4.5). A direction the training poses barely constrain (a helper's
        scale along the normal of a flat region) otherwise runs to extremes (CesiumMan DQS: 0.002 to 4.7) that
        the controller cannot predict from the pose. Held-out RMSE with the earlier bound of 6 / with 1.5:
        CesiumMan DQS 0.4392 / 0.4204 %, biped DQS 0.0696 / 0.0681 %, quadruped Delta Mush 0.1269 / 0.1238 %, no
        measured case worse (docs/benchmarks.md, "Measurements behind the defaults").
    region_vertices: minimum size of an insertion region, grown ring by ring around the worst
        vertex (default 20).
    region_error_ratio: beyond that size, rings are added while their mean error is at least this
        fraction of the worst vertex's error (default 0.2), so regions follow the error, not the
        mesh resolution.
    region_max_fraction: a region never exceeds this fraction of the mesh (default 0.25).
    insertion_candidates: candidate regions tried per insertion, picked over the whole body (one per
        joint region) and scored by a one-step helper fit (:func:`torchrig.fit.insertion.choose_insertion`);
        1 = the worst vertex's region (default 1; the Delta Mush character configs use 6: there the worst vertex
        keeps seeding helpers on the thighs that gain little, docs/benchmarks.md).
    insertion_clusters: also try this many regions from a k-means clustering of the worst vertices' residual
        trajectories (:func:`torchrig.fit.clusters.residual_clusters`; default 0: none). Used with
        ``insertion_candidates > 1`` or alone.
    insertion_score: how :func:`~torchrig.fit.insertion.choose_insertion` scores a candidate region: ``"fit"``
        (default: the squared error a one-step helper fit removes on the training poses) or ``"heldback"`` (the
        error it removes on the held-back training poses with its motion predicted by a ridge stand-in
        controller from the other poses, :func:`torchrig.fit.heldback.candidate_heldback_gain`).
    insertion_mirror: also try each candidate region's mirror image across the mesh's plane of symmetry (a
        left/right counterpart; :func:`torchrig.fit.insertion.mirror_map`; default False; no effect on a mesh
        without one or with ``insertion_candidates: 1``).
    insertion_pairs: after a helper whose region lies on one side of the mesh's plane of symmetry, the next helper
        goes to the mirror image of that region, under the counterpart joint, when that joint has fewer helpers
        (:func:`torchrig.fit.insertion.mirror_pair`; default False; no effect on a mesh without symmetry). Measured
        on the character configs at H = 8: biped DQS 10 % and CesiumMan Delta Mush 2 % better, CesiumMan DQS the
        same, the quadruped DQS 17 % and the procedural Delta Mush characters 1-8 % worse (docs/benchmarks.md,
        "Placement options").
    helper_reach: vertices within ``helper_reach`` x the region's radius of its centroid may use the
        new helper at first (default 1.0).
    helper_growth: mesh rings by which each helper's reach grows per round, around the vertices it weights at
        the start of the round's weights step (default 2; 0: the reach stays fixed). A helper starts local and
        spreads only where the weights step gives it weight, as Dem Bones' support grows through its smoothed
        weights; a wide fixed reach instead lets a new helper's first steps spread it thin (biped_dqs, H = 8,
        per-pose training RMSE: reach 2 fixed 0.136 %, reach 1000 0.146 %, reach 1 growing by 2 rings 0.073 %;
        docs/benchmarks.md, "Measurements behind the defaults").
    helper_init_weight: the new helper's initial weight on the region's vertices (default 0.5).
    smoothness: Laplacian smoothness ``lambda`` of the weights, in the objective as
        ``lambda Q d^2 sum_edges ||w_a - w_b||^2`` (default 0.0: off).
    smoothness_sweeps: proximal-Jacobi sweeps of the QP weights step when smoothness > 0 (default 8).
    dtype: ``"float32"`` (default) or ``"float64"`` for the stored state (the quadratic forms are
        always accumulated in float64). In a run's config this is ``run.dtype`` (``fit.dtype`` is
        accepted as its old name): :meth:`torchrig.config.TrainConfig.fit_config` fills it in.
    device: ``"cpu"`` (default), ``"cuda"`` or ``"cuda:<index>"``; every tensor of the fit lives there.
        In a run's config this is ``run.device`` (``fit.device`` is accepted as its old name).
    num_threads: torch intra-op CPU threads during :meth:`SSDSFitter.fit`: ``"auto"`` (default: every idle core
        the process may use, :func:`torchrig.threads.resolve_threads`), a count, or 0 (leave torch's setting).
        The steps whose tensors are ``(Q, H)``-sized run on one thread whatever this says. Restored when the
        fit returns.
    seed: seeds torch at the start of :meth:`SSDSFitter.fit` (default 0).
    weld: fit coincident vertices whose targets agree as one (default True; :mod:`torchrig.fit.weld`).
    """

    max_helpers: int | Literal["auto"] = 4
    auto_max_helpers: int = 16
    auto_min_gain: float = 0.01
    max_influences: int = 4
    candidates: int = 0
    init_weights: Literal["auto", "source", "dependency", "proximity"] = "auto"
    weights_optimizer: Literal["qp", "lbfgs", "adam"] = "qp"
    weights_iterations: int = 100
    weights_lr: float | None = None
    helper_optimizer: Literal["lm", "lbfgs", "adam"] = "lm"
    helper_iterations: int = 30
    helper_lr: float | None = None
    helper_prior: float = 3e-3
    controller_pull: float = 0.0
    replace_min_gain: float | None = -0.02
    replace_retries: int = 2
    replace_min_poses_per_feature: float = 2.0
    tol: float = 5e-3
    patience: int = 2
    max_rounds: int = 0
    max_rounds_per_helper: int = 10
    target_rmse: float = 0.0
    rigid_helpers: bool = False
    max_log_scale: float = 1.5
    region_vertices: int = 20
    region_error_ratio: float = 0.2
    region_max_fraction: float = 0.25
    insertion_candidates: int = 1
    insertion_clusters: int = 0
    insertion_score: Literal["fit", "heldback"] = "fit"
    insertion_mirror: bool = False
    insertion_pairs: bool = False
    helper_reach: float = 1.0
    helper_init_weight: float = 0.5
    helper_growth: int = 2
    smoothness: float = 0.0
    smoothness_sweeps: int = 8
    dtype: Literal["float32", "float64"] = "float32"
    device: str = "cpu"
    num_threads: Threads = "auto"
    seed: int = 0
    weld: bool = True

    def validate(self, key: str = "SSDSConfig") -> None:
        """Raise :class:`~torchrig.configtools.ConfigError` naming ``<key>.<field>``, expected and actual value."""
        n, i = is_number, is_int
        check_fields(key, self, [
            ("max_helpers", self.max_helpers == "auto" or i(self.max_helpers, 0, 1024),
             "an integer in [0, 1024] or 'auto'"),
            ("auto_max_helpers", i(self.auto_max_helpers, 1, 1024), "an integer in [1, 1024]"),
            ("auto_min_gain", n(self.auto_min_gain, 0, 1), "a number in [0, 1]"),
            ("max_influences", i(self.max_influences, 1, 64), "an integer in [1, 64]"),
            ("candidates", self.candidates == 0 or i(self.candidates, self.max_influences, 1024),
             "0 or an integer in [max_influences, 1024]"),
            ("weights_iterations", i(self.weights_iterations, 1, 1_000_000), "an integer in [1, 1e6]"),
            ("helper_iterations", i(self.helper_iterations, 1, 1_000_000), "an integer in [1, 1e6]"),
            ("replace_min_gain", self.replace_min_gain is None or n(self.replace_min_gain, -1, 1),
             "null or a number in [-1, 1]"),
            ("replace_retries", i(self.replace_retries, 0, 1024), "an integer in [0, 1024]"),
            ("replace_min_poses_per_feature", n(self.replace_min_poses_per_feature, 0), "a finite number >= 0"),
            ("tol", n(self.tol, 0), "a finite number >= 0"),
            ("patience", i(self.patience, 1), "an integer >= 1"),
            ("max_rounds", i(self.max_rounds, 0, 100_000), "an integer in [0, 1e5] (0: automatic)"),
            ("max_rounds_per_helper", i(self.max_rounds_per_helper, 1), "an integer >= 1"),
            ("target_rmse", n(self.target_rmse, 0), "a finite number >= 0"),
            ("region_vertices", i(self.region_vertices, 1), "an integer >= 1"),
            ("region_error_ratio", n(self.region_error_ratio, 0, 1), "in [0, 1]"),
            ("region_max_fraction", n(self.region_max_fraction, 0, 1, lo_open=True), "in (0, 1]"),
            ("insertion_candidates", i(self.insertion_candidates, 1, 1024), "an integer in [1, 1024]"),
            ("insertion_clusters", i(self.insertion_clusters, 0, 1024), "an integer in [0, 1024]"),
            ("insertion_score", self.insertion_score in ("fit", "heldback"), "'fit' or 'heldback'"),
            ("insertion_mirror", isinstance(self.insertion_mirror, bool), "true or false"),
            ("insertion_pairs", isinstance(self.insertion_pairs, bool), "true or false"),
            ("helper_growth", i(self.helper_growth, 0, 1024), "an integer in [0, 1024]"),
            ("helper_reach", n(self.helper_reach, 0, lo_open=True), "a finite number > 0"),
            ("helper_init_weight", n(self.helper_init_weight, 0, 1, lo_open=True) and self.helper_init_weight < 1,
             "in (0, 1)"),
            ("helper_prior", n(self.helper_prior, 0), "a finite number >= 0"),
            ("max_log_scale", n(self.max_log_scale, 0, 6, lo_open=True), "a number in (0, 6]"),
            ("controller_pull", n(self.controller_pull, 0), "a finite number >= 0"),
            ("smoothness", n(self.smoothness, 0), "a finite number >= 0"),
            ("smoothness_sweeps", i(self.smoothness_sweeps, 1, 10_000), "an integer in [1, 1e4]"),
            ("init_weights", self.init_weights in ("auto", "source", "dependency", "proximity"),
             "'auto', 'source', 'dependency' or 'proximity'"),
            ("weights_optimizer", self.weights_optimizer in ("qp", "lbfgs", "adam"), "'qp', 'lbfgs' or 'adam'"),
            ("helper_optimizer", self.helper_optimizer in ("lm", "lbfgs", "adam"), "'lm', 'lbfgs' or 'adam'"),
            ("dtype", self.dtype in ("float32", "float64"), "'float32' or 'float64'"),
            ("num_threads", is_threads(self.num_threads), THREADS_HELP),
            ("seed", i(self.seed, 0, 2**63 - 1), "an integer in [0, 2^63)"),
            ("weights_lr", self.weights_lr is None or n(self.weights_lr, 0, lo_open=True), "null or a number > 0"),
            ("helper_lr", self.helper_lr is None or n(self.helper_lr, 0, lo_open=True), "null or a number > 0"),
        ])  # fmt: skip
        check_device(f"{key}.device", self.device)

    def helper_budget(self) -> int:
        """The most helpers the fit may insert: ``max_helpers``, or ``auto_max_helpers`` under ``"auto"``."""
        return self.auto_max_helpers if self.max_helpers == "auto" else int(self.max_helpers)

    def replaces_helpers(self, poses_per_feature: float) -> bool:
        """Whether a fit whose stand-in controller has ``poses_per_feature`` training poses per pose feature replaces
        helpers that do not pay: ``replace_min_gain`` set, a fixed ``max_helpers`` and ``poses_per_feature >=
        replace_min_poses_per_feature``."""
        fixed = self.max_helpers != "auto"
        enough = poses_per_feature >= self.replace_min_poses_per_feature
        return self.replace_min_gain is not None and fixed and enough

    def round_budget(self, replaced: int = 0) -> int:
        """The effective ``max_rounds``: as given, or when 0 ``(helper_budget() + 1 + replaced) x
        max_rounds_per_helper``, enough for every helper of the budget and for the ``replaced`` helpers taken out
        again so far (``replace_min_gain``)."""
        return self.max_rounds or (self.helper_budget() + 1 + int(replaced)) * self.max_rounds_per_helper

    def learning_rates(self) -> dict[str, float]:
        """Effective learning rates of the autograd blocks (no ``weights_lr`` for the exact ``qp`` step).

        ``None`` means 1.0 for LBFGS (its step is line-searched), 0.05 (weights) / 0.005 (helpers) for Adam.
        """
        out = {"helper_lr": self.helper_lr or (0.005 if self.helper_optimizer == "adam" else 1.0)}
        if self.weights_optimizer != "qp":
            out["weights_lr"] = self.weights_lr or (1.0 if self.weights_optimizer == "lbfgs" else 0.05)
        return out
