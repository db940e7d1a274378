"""Welding coincident vertices before the SSDS fit: same rig as the unsplit mesh, identical copies."""

import logging

import pytest
import torch

from torchrig import demos
from torchrig.deformers.base import Deformer
from torchrig.fit import SSDSConfig, SSDSFitter
from torchrig.fit.weld import WeldMap, weld
from torchrig.rotations import axis_angle_to_quat
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.weights import mesh_edges

D = torch.float64


pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.numeric]  # numeric: rerun under MKL_CBWR


class _Split(Deformer):
    """``base`` with vertices ``dup`` copied to new indices (``V..``) and every other face using the copies.

    ``tear``: added to the copies' deformation (a source whose seam opens when posed).
    """

    def __init__(self, base: Deformer, dup: torch.Tensor, tear: float = 0.0) -> None:
        V = base.num_vertices
        self.index = torch.cat([torch.arange(V), dup])  # new vertex -> base vertex
        copy_of = torch.full((V,), -1, dtype=torch.long)
        copy_of[dup] = V + torch.arange(dup.numel())
        f = base.faces.clone()
        odd = torch.arange(f.shape[0]) % 2 == 1
        f_odd = f[odd]
        f[odd] = torch.where(copy_of[f_odd] >= 0, copy_of[f_odd], f_odd)  # the face now uses the copies
        wi = None if base.weight_indices is None else base.weight_indices[self.index]
        wv = None if base.weight_values is None else base.weight_values[self.index]
        mesh = SkinnedMesh(skeleton=base.skeleton, bind_vertices=base.bind_vertices[self.index], faces=f,
                           inverse_bind=base.inverse_bind, mesh_transform=base.mesh_transform,
                           weight_indices=wi, weight_values=wv)  # fmt: skip
        super().__init__(mesh, name="split")
        self.base, self.tear, self.V0 = base, tear, V

    def _deform(self, rotations):
        y = self.base(rotations)[:, self.index]
        if self.tear:
            bend = (rotations[:, :, :3] ** 2).sum((1, 2)).sqrt()  # zero at rest: the rest mesh is unchanged
            y = y.clone()
            y[:, self.V0 :, 1] += self.tear * bend[:, None]
        return y


def _poses(src, Q, seed=0):
    g = torch.Generator().manual_seed(seed)
    J = src.num_joints
    rel = axis_angle_to_quat(torch.randn(Q, J, 3, generator=g, dtype=D), 0.8 * torch.rand(Q, J, generator=g, dtype=D))
    return src.skeleton.from_relative(rel)


def _third(V, seed=3):
    g = torch.Generator().manual_seed(seed)
    return torch.randperm(V, generator=g)[: V // 3].sort().values


def _cfg(**kw):
    return SSDSConfig(**{"dtype": "float64", "max_helpers": 2, "max_rounds": 9, "max_rounds_per_helper": 3, **kw})


def test_weld_map_groups_copies_and_expands_back():
    rest = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=D)
    wm = weld(rest, rest[None].repeat(3, 1, 1))
    assert wm.unique.tolist() == [0, 1, 3] and wm.inverse.tolist() == [0, 1, 0, 2, 1, 0] and wm.kept_apart == 0
    x = torch.tensor([10.0, 11.0, 13.0])
    assert wm.expand(x).tolist() == [10.0, 11.0, 10.0, 13.0, 11.0, 10.0]
    faces = torch.tensor([[0, 1, 3], [2, 4, 3], [0, 2, 1]])  # the last one collapses
    assert wm.remap_faces(faces).tolist() == [[0, 1, 2], [0, 1, 2]]
    back = WeldMap.from_inverse(wm.inverse)
    assert torch.equal(back.unique, wm.unique)
    # within the rest tolerance (1e-6 of the bbox diagonal): welded; beyond it: not
    near = rest.clone()
    near[2] += 1e-9
    near[5] += 1e-3
    assert weld(near).inverse.tolist() == [0, 1, 0, 2, 1, 3]
    # locked and unlocked copies stay apart
    lock = torch.tensor([False, False, True, False, False, False])
    assert weld(rest, lock=lock).inverse.tolist() == [0, 1, 2, 3, 1, 0]


def test_copies_whose_targets_disagree_are_kept_apart_and_logged(caplog):
    rest = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0], [0, 1, 0]], dtype=D)
    y = rest[None].repeat(4, 1, 1)
    y[1, 2, 0] += 0.1  # vertex 2 tears away from 0 in pose 1; vertex 3 follows vertex 0
    with caplog.at_level(logging.WARNING, logger="torchrig.fit.weld"):
        wm = weld(rest, y, context="test")
    assert wm.inverse.tolist() == [0, 1, 2, 0, 3] and wm.kept_apart == 1
    assert "1 vertices share a rest position" in caplog.text and "kept apart" in caplog.text
    # two pairs: {0, 3} and {2, 5} agree within the pair but not across
    rest6 = torch.cat([rest, rest[:1]])
    y6 = rest6[None].repeat(4, 1, 1)
    y6[1, [2, 5], 0] += 0.1
    assert weld(rest6, y6).inverse.tolist() == [0, 1, 2, 0, 3, 2]


@pytest.mark.parametrize("name", ["cylinder", "branched"])
def test_welded_fit_of_a_split_mesh_is_the_fit_of_the_unsplit_mesh(name):
    base = demos.make_demo(name, dtype=D)
    V = base.num_vertices
    split = _Split(base, _third(V))
    assert mesh_edges(split.faces).shape[0] > mesh_edges(base.faces).shape[0]  # the seam really is cut
    P = _poses(base, 24)
    Y0, Y1 = base.deform(P), split.deform(P)
    ref = SSDSFitter(_cfg()).fit(base, P, Y0)
    got = SSDSFitter(_cfg()).fit(split, P, Y1)
    assert got._d.V == V and got.rig_.bind_vertices.shape[0] == split.num_vertices
    # the fit runs on the welded SkinnedMesh (the seam closed again), the rig keeps the split one
    d = got._d
    assert isinstance(d.mesh, SkinnedMesh) and d.mesh.num_vertices == V and not d.mesh.has_weights
    assert torch.equal(d.v, d.rig_v[d.weld.unique]) and torch.equal(d.faces, d.weld.remap_faces(split.faces))
    assert mesh_edges(d.faces).shape == mesh_edges(base.faces).shape
    assert torch.equal(d.rig_mesh.bind_vertices, split.bind_vertices) and torch.equal(d.rig_faces, split.faces)
    assert d.skeleton is d.mesh.skeleton and torch.equal(d.mesh_inv, torch.linalg.inv(split.mesh_transform))
    assert ref.rig_.num_helpers == got.rig_.num_helpers >= 1
    # the fitted rig on the split vertex list: every vertex as its base vertex, copies identical
    for a, b in ((ref.rig_.weight_indices, got.rig_.weight_indices), (ref.rig_.weight_values, got.rig_.weight_values)):
        if a.dtype == torch.long:
            assert torch.equal(a[split.index], b)
        else:
            torch.testing.assert_close(a[split.index], b, atol=1e-6, rtol=0)
    assert torch.equal(ref.rig_.helper_parents, got.rig_.helper_parents)
    torch.testing.assert_close(ref.rig_.helper_rest_translation, got.rig_.helper_rest_translation, atol=1e-6, rtol=0)
    torch.testing.assert_close(ref.helper_translation_, got.helper_translation_, atol=1e-6, rtol=0)
    assert len(ref.history_) == len(got.history_)
    assert got.history_[-1]["rmse"] == pytest.approx(ref.history_[-1]["rmse"], rel=1e-6)
    # copies: identical weights, and the reconstruction of the split mesh is the base's one, copied
    copies = torch.arange(V, split.num_vertices)
    assert torch.equal(got.rig_.weight_values[copies], got.rig_.weight_values[split.index[copies]])
    torch.testing.assert_close(got.reconstruct(), ref.reconstruct()[:, split.index], atol=1e-9, rtol=0)
    assert got.vertex_rmse().shape == (split.num_vertices,)
    # the unwelded fit of the split mesh is a different (larger) problem
    raw = SSDSFitter(_cfg(weld=False, max_helpers=0, max_rounds=2)).fit(split, P, Y1)
    assert raw._d.V == split.num_vertices


def test_copies_of_a_tearing_source_are_fitted_apart():
    base = demos.make_demo("branched", dtype=D)
    split = _Split(base, _third(base.num_vertices), tear=0.05)
    P = _poses(base, 12)
    fitter = SSDSFitter(_cfg(max_helpers=0, max_rounds=3)).fit(split, P, split.deform(P))
    assert fitter._d.V == split.num_vertices and fitter._d.weld.kept_apart == base.num_vertices // 3


def test_resume_and_reload_keep_the_weld():
    base = demos.make_demo("branched", dtype=D)
    split = _Split(base, _third(base.num_vertices))
    P = _poses(base, 12)
    Y = split.deform(P)
    full = SSDSFitter(_cfg(max_helpers=1, max_rounds=5)).fit(split, P, Y)
    states = []
    SSDSFitter(_cfg(max_helpers=1, max_rounds=2), callbacks=[lambda f, i: states.append(f.state_dict())]).fit(
        split, P, Y
    )
    resumed = SSDSFitter(_cfg(max_helpers=1, max_rounds=5)).fit(split, P, Y, resume_state=states[-1])
    torch.testing.assert_close(resumed.rig_.weight_values, full.rig_.weight_values)
    loaded = SSDSFitter(_cfg(max_helpers=1, max_rounds=5))
    loaded.load_state_dict(full.state_dict())
    assert torch.equal(loaded.rig_.weight_indices, full.rig_.weight_indices)
    assert loaded.rig_.bind_vertices.shape == (split.num_vertices, 3)
    assert torch.equal(loaded.rig_.faces, split.faces)
