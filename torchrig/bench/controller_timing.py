"""Controller-stage timing on a character-sized synthetic case, against scikit-learn and a baseline commit.

    python -m torchrig.bench.controller_timing [--poses 700] [--helpers 8] [--noise 0.05]
                                               [--sklearn-targets 72] [--baseline-commit REV]

The case (:func:`character_case`): a 24-joint biped skeleton (pelvis, 3 spine joints, neck, head,
jaw, two 4-joint arms from the upper spine, two 4-joint legs and a tail from the pelvis), ``Q``
poses uniformly random within the joint limits (swing cone 70 degrees, twist +-40 degrees), and
``H`` helpers whose 9 targets each are a sparse linear function of the controller's degree-2 pose
features (3 features of each of 2 random joints) plus Gaussian noise of ``noise`` times the
target's std (``--offset``: minus its mean over the poses), decoded to helper TRS. Features
``P = 216``, targets ``T = 9H``.

Timed in one process, one thread (CPU seconds of the process; wall seconds beside them):

- ``controller``: :meth:`torchrig.controller.LassoController.fit` with the pipeline's settings
  (``alpha="cv"``, anchored fit, 5 folds, 30 alphas, per-target 1-SE rule): the pipeline stage;
- ``lasso_cv``: :func:`torchrig.controller.lasso.lasso_cv` on the controller's standardised data (the solver alone);
- ``baseline``: the same call of ``torchrig/lasso.py`` of ``--baseline-commit`` (loaded with ``git show``);
- ``sklearn``: ``sklearn.linear_model.LassoCV`` per target with the same alphas, folds, tolerance and
  ``precompute=True`` (its Gram solver), on ``--sklearn-targets`` targets, scaled to all ``T``.

Agreement is printed too: the baseline's and the new selected alphas and coefficients, and per target
the least-CV-error alpha of ``lasso_cv(rule="min")`` against sklearn's ``alpha_`` (sklearn has no 1-SE
rule), with the largest relative difference of the CV error paths.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from torchrig.controller import LassoController
from torchrig.controller.features import evaluate_monomials, monomials, relative_vector
from torchrig.controller.lasso import lasso_cv
from torchrig.rotations import rotvec_to_quat
from torchrig.sampling.grid import random_poses
from torchrig.skeleton import JointLimits, Skeleton

__all__ = ["BIPED_NAMES", "BIPED_PARENTS", "character_case", "load_baseline", "main"]

BIPED_NAMES = [
    "pelvis", "spine1", "spine2", "spine3", "neck", "head", "jaw",
    "l_clavicle", "l_upperarm", "l_forearm", "l_hand", "r_clavicle", "r_upperarm", "r_forearm", "r_hand",
    "l_thigh", "l_shin", "l_foot", "l_toe", "r_thigh", "r_shin", "r_foot", "r_toe", "tail",
]  # fmt: skip
BIPED_PARENTS = [-1, 0, 1, 2, 3, 4, 5, 3, 7, 8, 9, 3, 11, 12, 13, 0, 15, 16, 17, 0, 19, 20, 21, 0]


def character_case(poses: int = 700, helpers: int = 8, noise: float = 0.05, seed: int = 0, offset: bool = False):
    """The synthetic case (module docstring): ``(skeleton, rotations (Q, J, 4), (t, q, s) (Q, H, 3|4|3), rest TRS)``.

    ``offset``: subtract each target's mean over the poses, so targets are no longer 0 at rest and the
    anchored controller (no intercept) is misspecified, as real helpers often are: denser, slower fits.
    """
    f64 = torch.float64
    g = torch.Generator().manual_seed(seed)
    J = len(BIPED_NAMES)
    offsets = 0.05 + 0.2 * torch.rand(J, 3, generator=g, dtype=f64)
    sk = Skeleton(list(BIPED_NAMES), BIPED_PARENTS, offsets, torch.tensor([[0.0, 0.0, 0.0, 1.0]] * J, dtype=f64))
    deg = math.pi / 180
    sk.limits = JointLimits(
        sk.limits.twist_axis, torch.full((J,), 70 * deg, dtype=f64), torch.full((J,), -40 * deg, dtype=f64),
        torch.full((J,), 40 * deg, dtype=f64),
    )  # fmt: skip
    rot = random_poses(sk, poses, seed)
    F = evaluate_monomials(relative_vector(rot, sk.rest_rotations).flatten(1), monomials(J, 2, "joint"))
    T = 9 * helpers
    W = torch.zeros(F.shape[1], T, dtype=f64)
    for t in range(T):
        for j in torch.randint(0, J, (2,), generator=g).tolist():
            W[9 * j + torch.randperm(9, generator=g)[:3], t] = 0.3 * torch.randn(3, generator=g, dtype=f64)
    Y = F @ W
    Y = Y - Y.mean(0) if offset else Y
    Y = Y + noise * Y.std(0) * torch.randn(poses, T, generator=g, dtype=f64)
    Y = Y.reshape(poses, helpers, 9)
    rest = (torch.zeros(helpers, 3, dtype=f64), rotvec_to_quat(torch.zeros(helpers, 3, dtype=f64)),
            torch.ones(helpers, 3, dtype=f64))  # fmt: skip
    trs = (Y[..., :3], rotvec_to_quat(Y[..., 3:6].clamp(-2.0, 2.0)), torch.exp(Y[..., 6:9].clamp(-1.0, 1.0)))
    return sk, rot, trs, rest


def _timed(f):
    c0, w0 = time.process_time(), time.perf_counter()
    out = f()
    return out, time.process_time() - c0, time.perf_counter() - w0


def load_baseline(commit: str):
    """``torchrig/lasso.py`` of ``commit`` (with its ``torchrig/lasso_newton.py``, where that commit has one) as
    stand-alone modules (they import only torch and each other); returns the ``lasso`` one."""
    root = Path(__file__).resolve().parents[2]
    tmp = Path(tempfile.mkdtemp())
    mod = None
    for name in ("lasso_newton", "lasso"):
        src = subprocess.run(["git", "show", f"{commit}:torchrig/{name}.py"], capture_output=True, text=True, cwd=root)
        if src.returncode != 0:
            if name == "lasso_newton":
                continue  # older commits: one file
            raise RuntimeError(f"git show {commit}:torchrig/{name}.py failed: {src.stderr.strip()}")
        path = tmp / f"{name}_baseline.py"
        path.write_text(
            src.stdout.replace("from torchrig.controller.lasso_newton import", "from lasso_newton_baseline import")
        )
        spec = importlib.util.spec_from_file_location(f"{name}_baseline", path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[f"{name}_baseline"] = mod  # dataclasses and the lasso -> lasso_newton import look it up
        spec.loader.exec_module(mod)
    return mod


def main(argv: list[str] | None = None) -> int:
    from sklearn.linear_model import LassoCV  # lazy: scikit-learn is heavy; only the reference this command times

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--poses", type=int, default=700)
    p.add_argument("--helpers", type=int, default=8)
    p.add_argument("--noise", type=float, default=0.05, help="target noise, times each target's std")
    p.add_argument("--offset", action="store_true", help="targets not 0 at rest (see character_case)")
    p.add_argument("--sklearn-targets", type=int, default=None, help="targets timed with sklearn (default all)")
    p.add_argument("--baseline-commit", default=None, help="also time torchrig/lasso.py of this git revision")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(1)
    print("command: python -m torchrig.bench.controller_timing " + " ".join(sys.argv[1:] if argv is None else argv))
    sk, rot, trs, rest = character_case(args.poses, args.helpers, args.noise, offset=args.offset)
    kw = dict(alpha="cv", fit_intercept=False, max_iter=5000, tol=1e-6)  # the pipeline's controller settings
    ctrl, cpu, wall = _timed(lambda: LassoController(**kw).fit(rot, sk, *trs, *rest))
    Z, Y = ctrl.transform(rot), ctrl.transform_targets(*trs)
    N, P = Z.shape
    T = Y.shape[1]
    print(f"case: J={sk.num_joints} Q={N} P={P} T={T} noise={args.noise} offset={args.offset}; "
          f"5 folds, {ctrl.cv_alphas_.numel()} alphas")  # fmt: skip
    rows = [("controller (LassoController.fit)", cpu, wall)]
    cv = dict(fit_intercept=False, rule="1se", per_target=True, max_iter=5000, tol=1e-6)
    new, cpu, wall = _timed(lambda: lasso_cv(Z, Y, **cv))
    rows.append(("lasso_cv (this commit)", cpu, wall))
    if args.baseline_commit:
        base = load_baseline(args.baseline_commit)
        old, cpu, wall = _timed(lambda: base.lasso_cv(Z, Y, **cv))
        rows.append((f"lasso_cv ({args.baseline_commit})", cpu, wall))
        same = torch.equal(old.index, new.index)
        dz = torch.equal(old.coef == 0, new.coef == 0)
        print(f"baseline vs new: same alphas for all {T} targets: {same}; same zero pattern: {dz}; "
              f"max |coef diff| {float((old.coef - new.coef).abs().max()):.2e}")  # fmt: skip
    # sklearn on the same alphas and folds (the full path: no early stop), least-CV-error rule
    alphas = ctrl.cv_alphas_
    full = lasso_cv(Z, Y, alphas=alphas, patience=None, fit_intercept=False, rule="min", per_target=True,
                    max_iter=5000, tol=1e-6)  # fmt: skip
    perm = torch.randperm(N, generator=torch.Generator().manual_seed(0))
    vals = list(torch.tensor_split(perm, 5))
    folds = [(torch.cat(vals[:k] + vals[k + 1 :]).numpy(), v.numpy()) for k, v in enumerate(vals)]
    n_sk = T if args.sklearn_targets is None else min(T, args.sklearn_targets)
    Zn, Yn = Z.numpy(), Y.numpy()
    agree, worst = 0, 0.0
    c0, w0 = time.process_time(), time.perf_counter()
    for t in range(n_sk):
        m = LassoCV(alphas=alphas.numpy(), cv=folds, fit_intercept=False, precompute=True, max_iter=5000, tol=1e-6)
        m.fit(Zn, Yn[:, t])
        agree += int(math.isclose(m.alpha_, float(full.alpha[t]), rel_tol=1e-9))
        ours = full.mse[:, :, t].T.numpy()  # (A, K), as sklearn's mse_path_
        worst = max(worst, float(abs(m.mse_path_ - ours).max() / abs(ours).max()))
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    rows.append((f"sklearn LassoCV x {T} targets" + ("" if n_sk == T else f" (timed {n_sk}, scaled)"),
                 cpu * T / n_sk, wall * T / n_sk))  # fmt: skip
    print(
        f"sklearn vs lasso_cv(rule='min'): same alpha for {agree}/{n_sk} targets; "
        f"max relative CV-error difference {worst:.1e}"
    )
    print("| solve | CPU s | wall s |\n|---|---|---|")
    for name, cpu, wall in rows:
        print(f"| {name} | {cpu:.2f} | {wall:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
