"""torchrig.sanity: the two guards of a conversion, on small hand-made sources (no fit, no file).

tests/io/test_bind_rest.py checks that a real run stops on them (the CLI, exit 2); here: the limits themselves,
where they are measured, what passes and what each message names.
"""

from __future__ import annotations

import math

import pytest
import torch

from torchrig.deformers.base import Deformer, NotEvaluableError
from torchrig.deformers.skinned import DQSDeformer, LBSDeformer
from torchrig.errors import TorchrigError
from torchrig.rotations import quat_normalize
from torchrig.sanity import (
    LBS_REFIT_RATIO,
    LBS_REFIT_TOLERANCE,
    REST_TOLERANCE,
    InconsistentSourceError,
    check_lbs_refit,
    check_rest_pose,
)
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh

D = torch.float64


def _skeleton(seed: int = 0) -> Skeleton:
    g = torch.Generator().manual_seed(seed)
    return Skeleton(["a", "b", "c"], torch.tensor([-1, 0, 1]),
                    torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=D),
                    quat_normalize(torch.randn(3, 4, generator=g, dtype=D)))  # fmt: skip


def _mesh(weights: bool = True, inverse_bind: torch.Tensor | None = None, seed: int = 0) -> SkinnedMesh:
    g = torch.Generator().manual_seed(seed)
    V = 10
    v = torch.randn(V, 3, generator=g, dtype=D)
    kw = {}
    if weights:
        idx = torch.stack([torch.randperm(3, generator=g)[:2] for _ in range(V)])
        w = torch.rand(V, 2, generator=g, dtype=D) + 0.1
        kw = {"weight_indices": idx, "weight_values": w / w.sum(1, keepdim=True)}
    faces = torch.tensor([[0, 1, 2], [2, 3, 4]])
    return SkinnedMesh(skeleton=_skeleton(), bind_vertices=v, faces=faces, inverse_bind=inverse_bind, **kw)


class _Moved(LBSDeformer):
    """LBS with one vertex moved by ``offset`` (a rest mesh the bind mesh does not give)."""

    def __init__(self, mesh, offset: float, vertex: int = 3, **kw):
        super().__init__(mesh, **kw)
        self.offset, self.vertex = offset, vertex

    def _deform(self, rotations):
        out = super()._deform(rotations).clone()
        out[:, self.vertex, 0] += self.offset
        return out


class _Bind(Deformer):
    """A rig without skin weights that gives its bind mesh in every pose."""

    def _deform(self, rotations):
        return self.bind_vertices.expand(rotations.shape[0], -1, -1)


class _NotEvaluable(Deformer):
    def _deform(self, rotations):
        raise NotEvaluableError("cannot deform")


def _diag(d: Deformer) -> float:
    rest = d.rest_vertices()
    return float(torch.linalg.norm(rest.max(0).values - rest.min(0).values))


def test_the_error_is_a_torchrig_error_and_a_value_error():
    assert issubclass(InconsistentSourceError, TorchrigError) and issubclass(InconsistentSourceError, ValueError)


def test_a_consistent_skinned_source_passes():
    for cls in (LBSDeformer, DQSDeformer):  # DQS at rest: identity skinning matrices, the same mesh as LBS
        check_rest_pose(cls(_mesh(), name="src"))


def test_a_bind_pose_other_than_the_rest_pose_is_fine_when_the_rest_mesh_follows():
    sk = _skeleton()
    ibm = torch.linalg.inv(sk.rest_globals()) @ torch.diag(torch.tensor([1.1, 0.9, 1.0, 1.0], dtype=D))
    check_rest_pose(LBSDeformer(_mesh(inverse_bind=ibm)))  # LBS at rest is its rest mesh, whatever the IBMs


def test_the_rest_tolerance_is_a_fraction_of_the_diagonal():
    diag = _diag(LBSDeformer(_mesh()))
    check_rest_pose(_Moved(_mesh(), 0.9 * REST_TOLERANCE * diag))
    with pytest.raises(InconsistentSourceError, match=r"rest pose does not reproduce the source") as e:
        check_rest_pose(_Moved(_mesh(), 1.2 * REST_TOLERANCE * diag, vertex=7, name="Body"))
    msg = str(e.value)
    assert "source 'Body'" in msg and "(vertex 7;" in msg and "expected at most 0.1 %" in msg
    assert "up to 0.12 % of the bbox diagonal" in msg  # 1.2 x the tolerance, of the diagonal


def test_the_message_names_the_source_file():
    d = _Moved(_mesh(), 1.0, name="rig")
    d.source_info = {"path": "/assets/rig.glb"}
    with pytest.raises(InconsistentSourceError, match=r"source 'rig' \(/assets/rig\.glb\): the rest pose"):
        check_rest_pose(d)


def test_a_rig_without_weights_passes_when_its_rest_matrices_are_the_identity():
    check_rest_pose(_Bind(_mesh(weights=False)))


def test_a_rig_without_weights_whose_rest_matrices_are_not_the_identity_fails():
    ibm = torch.linalg.inv(_skeleton().rest_globals())
    ibm[1, 0, 3] += 0.5  # joint b's bind matrix is not its rest global's inverse
    with pytest.raises(InconsistentSourceError, match="are not the identity and it has no skin weights"):
        check_rest_pose(_Bind(_mesh(weights=False, inverse_bind=ibm), name="x"))


def test_a_rig_that_cannot_deform_is_not_checked():
    check_rest_pose(_NotEvaluable(_mesh(weights=False)))


def _source_and_targets(motion_pct: float, Q: int = 4):
    """An LBS source and Q targets moved from its rest mesh by ``motion_pct`` % of the diagonal (RMS)."""
    src = LBSDeformer(_mesh(), name="baked")
    rest = src.rest_vertices()
    shift = torch.tensor([1.0, 0, 0], dtype=D) * motion_pct / 100.0 * _diag(src)
    return src, (rest + shift).expand(Q, -1, -1).clone()


def test_a_refit_below_the_tolerance_passes_whatever_the_motion():
    src, targets = _source_and_targets(0.0)  # no motion at all
    check_lbs_refit([{"helpers": 0, "rmse_pct_bbox": LBS_REFIT_TOLERANCE}], src, targets)


def test_a_refit_above_the_tolerance_passes_when_it_explains_most_of_the_motion():
    src, targets = _source_and_targets(40.0)
    check_lbs_refit([{"helpers": 0, "rmse_pct_bbox": 0.9 * LBS_REFIT_RATIO * 40.0}], src, targets)
    with pytest.raises(InconsistentSourceError, match="LBS-only refit on the training poses") as e:
        check_lbs_refit([{"helpers": 0, "rmse_pct_bbox": 1.1 * LBS_REFIT_RATIO * 40.0}], src, targets)
    msg = str(e.value)
    assert "source 'baked'" in msg and "RMSE of 22 %" in msg and "0.55 of the training targets" in msg
    assert "(40 %;" in msg  # the motion, measured from the targets


def test_the_last_lbs_only_round_is_the_one_checked():
    src, targets = _source_and_targets(10.0)
    bad, good = {"helpers": 0, "rmse_pct_bbox": 9.0}, {"helpers": 0, "rmse_pct_bbox": 1.0}
    with_helpers = {"helpers": 2, "rmse_pct_bbox": 50.0}  # rounds with helpers are not the LBS-only refit
    check_lbs_refit([bad, good, with_helpers], src, targets)
    with pytest.raises(InconsistentSourceError):
        check_lbs_refit([good, bad, with_helpers], src, targets)
    check_lbs_refit([{"rmse_pct_bbox": 1.0}], src, targets)  # no "helpers": an LBS-only round


def test_a_history_without_lbs_only_rounds_is_not_checked():
    src, targets = _source_and_targets(0.0)
    check_lbs_refit([], src, targets)
    check_lbs_refit([{"helpers": 1, "rmse_pct_bbox": 99.0}], src, targets)


def test_a_nan_refit_fails():
    src, targets = _source_and_targets(40.0)
    with pytest.raises(InconsistentSourceError):
        check_lbs_refit([{"helpers": 0, "rmse_pct_bbox": math.nan}], src, targets)
