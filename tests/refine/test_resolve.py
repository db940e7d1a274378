"""``refine.resolve``: the weights re-solved by NNLS against the controller's predictions, around refine."""

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torchrig.config import RefineConfig
from torchrig.controller import LassoController
from torchrig.fit.ssds import SSDSConfig, SSDSFitter
from torchrig.io.gltf import load_gltf
from torchrig.refine import refine
from torchrig.refine.resolve import resolve_through_controller
from torchrig.sampling import random_poses

pytestmark = pytest.mark.numeric  # rerun under MKL_CBWR=COMPATIBLE by .ci/run

ASSET = Path(__file__).parents[1] / "assets" / "RiggedSimple.glb"  # 160 vertices, 96 distinct positions (seams)


@pytest.fixture(scope="module")
def fitted():
    torch.manual_seed(0)
    src = load_gltf(ASSET, deformer="dqs")
    poses = random_poses(src.skeleton, 120, seed=3)
    with torch.no_grad():
        targets = src.deform(poses)
    fitter = SSDSFitter(SSDSConfig(max_helpers=1, max_rounds=6, max_rounds_per_helper=3)).fit(src, poses, targets)
    rig = fitter.rig_
    ctrl = LassoController(alpha=0.05).fit(
        poses, src.skeleton, fitter.helper_translation_, fitter.helper_rotation_, fitter.helper_scale_,
        rig.helper_rest_translation, rig.helper_rest_rotation, rig.helper_rest_scale,
    )  # fmt: skip
    return rig, ctrl.to_module(), poses, targets


def _per_vertex_sse(rig, module, poses, targets):
    with torch.no_grad():
        return ((rig.deform(poses, *module(poses)) - targets).double() ** 2).sum(-1).sum(0)


def test_the_resolve_never_raises_a_vertex_error_and_lowers_the_total(fitted):
    rig, module, poses, targets = fitted
    new = resolve_through_controller(rig, module, poses, targets)
    before, after = _per_vertex_sse(rig, module, poses, targets), _per_vertex_sse(new, module, poses, targets)
    # the rig deforms in float32: a vertex's SSE over the poses is known only to about Q * 3 * (eps * size)^2
    # (measured: vertices at ~4e-11 differ by 2e-11 between CPUs); above that floor no vertex may get worse
    size = float((rig.bind_vertices.amax(0) - rig.bind_vertices.amin(0)).norm())
    floor = poses.shape[0] * 3 * (4 * torch.finfo(torch.float32).eps * size) ** 2
    assert int((before > 100 * floor).sum()) > 10  # the check below is about vertices with a real error
    assert bool((after <= before * (1 + 1e-4) + floor).all())
    assert float(after.sum()) < 0.99 * float(before.sum())
    assert new.weight_indices.shape == rig.weight_indices.shape
    torch.testing.assert_close(new.weight_values.sum(1), torch.ones(rig.bind_vertices.shape[0]), atol=1e-5, rtol=0)
    assert bool((new.weight_values >= 0).all())


def test_coincident_copies_keep_identical_weights(fitted):
    rig, module, poses, targets = fitted
    new = resolve_through_controller(rig, module, poses, targets)
    v = rig.bind_vertices
    same = (v[:, None] == v[None]).all(-1) & (rig.weight_values[:, None] == rig.weight_values[None]).all(-1)
    a, b = torch.nonzero(torch.triu(same, 1), as_tuple=True)
    assert a.numel() > 0  # the asset has seams
    dense = torch.zeros(v.shape[0], rig.num_bones).scatter_add_(1, new.weight_indices, new.weight_values)
    torch.testing.assert_close(dense[a], dense[b])


def test_copies_whose_targets_disagree_keep_their_weights(fitted):
    rig, module, poses, targets = fitted
    v = rig.bind_vertices
    same = (v[:, None] == v[None]).all(-1) & (rig.weight_values[:, None] == rig.weight_values[None]).all(-1)
    a, b = (int(x[0]) for x in torch.nonzero(torch.triu(same, 1), as_tuple=True))
    moved = targets.clone()
    moved[:, b] += 0.05 * (v.amax(0) - v.amin(0)).norm()  # copy b's targets now differ from copy a's
    new = resolve_through_controller(rig, module, poses, moved)
    for i in (a, b):
        assert torch.equal(new.weight_indices[i], rig.weight_indices[i])
        assert torch.equal(new.weight_values[i], rig.weight_values[i])


def test_refine_resolves_before_and_after_and_never_ends_worse_on_the_training_poses(fitted):
    rig, module, poses, targets = fitted
    cfg = RefineConfig(iterations=20, lr=1e-2)
    assert cfg.resolve == "both"
    plain = refine(rig, module, poses, targets, replace(cfg, resolve="none"))
    both = refine(rig, module, poses, targets, cfg)
    after = refine(rig, module, poses, targets, replace(cfg, resolve="after"))
    sse = {k: float(_per_vertex_sse(*r, poses, targets).sum()) for k, r in [("none", plain), ("both", both),
                                                                            ("after", after)]}  # fmt: skip
    assert sse["after"] <= sse["none"] * (1 + 1e-6)  # the last re-solve never raises the training error
    assert sse["both"] < sse["none"]
    with pytest.raises(ValueError, match="resolve"):
        RefineConfig(resolve="sometimes").validate()
    # iterations=0 still returns the input untouched
    same, _ = refine(rig, module, poses, targets, replace(cfg, iterations=0))
    assert torch.equal(same.weight_indices, rig.weight_indices)
