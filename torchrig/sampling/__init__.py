"""Pose sampling: uniform SO(3) grids, in-limit joint rotations, and the two-step pose selection.

This is the sampling stage of Mukai 2018 (docs/design.md section 1, "Sampling"):

1. **Per-joint uniform sampling** (:func:`per_joint_samples`): for each joint ``n`` rotations drawn
   uniformly from its range of motion, every other joint at rest: ``J n`` poses, linear in ``J``.
2. **Pose selection** (:func:`select_poses`): from the per-joint deformations, a displacement and a
   dependency measure per vertex and joint (:func:`displacement_dependency`); joints whose dependent
   vertices overlap interact; multi-joint candidate poses are drawn for interacting joints (and for all
   joints together) and a subset is chosen, up to the sample budget, by farthest-point and max-coverage
   selection in a displacement feature space.

:func:`random_sampling` is the baseline of equal budget (uniformly random in-limit poses).

Three modules, whose docstrings give the algorithms: :mod:`torchrig.sampling.grid` (the SO(3) grid, the
low-discrepancy sequences and their measure-preserving map onto joint limits; per-joint, random and
stratified poses), :mod:`torchrig.sampling.measures` (displacement and dependency) and
:mod:`torchrig.sampling.selection` (interactions, candidates, selection).
"""

from torchrig.sampling import grid
from torchrig.sampling.grid import (  # noqa: F401 - re-exported through grid.__all__
    halton,
    kronecker,
    per_joint_samples,
    random_poses,
    sample_joint_rotations,
    so3_grid,
    stratified_poses,
)
from torchrig.sampling.measures import displacement_dependency, joint_interactions
from torchrig.sampling.selection import SamplingResult, random_sampling, select_poses

__all__ = [
    *grid.__all__,
    "displacement_dependency",
    "joint_interactions",
    "SamplingResult",
    "select_poses",
    "random_sampling",
]
