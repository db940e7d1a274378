"""torchrig.io._blender_data: Blender data to arrays, on stand-ins for Blender's objects.

The module imports no Blender module (its functions take objects already loaded), so these tests need no bpy and
never skip; tests/deformers/test_blender.py reads real .blend files through it when bpy is installed.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace as NS

import numpy as np
import pytest
import torch

from torchrig.errors import TorchrigError
from torchrig.io._blender_data import animates_bones, matrix, orthonormal, qconj, qmul, quat_of, vertex_weights
from torchrig.rotations import quat_to_matrix, random_quat


def _rotations(n: int, seed: int = 0) -> np.ndarray:
    g = torch.Generator().manual_seed(seed)
    return quat_to_matrix(random_quat(n, generator=g, dtype=torch.float64)).numpy()


def test_matrix_of_rows_is_float64_4x4():
    rows = [(1, 2, 3, 4), (5, 6, 7, 8), (9, 10, 11, 12), (0, 0, 0, 1)]
    m = matrix(iter([iter(r) for r in rows]))  # a mathutils.Matrix iterates its rows
    assert m.dtype == np.float64 and m.shape == (4, 4)
    np.testing.assert_array_equal(m, np.array(rows, dtype=np.float64))


def test_quat_of_inverts_quat_to_matrix_with_w_nonnegative():
    r = _rotations(64)
    q = quat_of(r)
    assert q.shape == (64, 4) and q.dtype == np.float64
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(torch.from_numpy(q)).numpy(), r, atol=1e-12)


def test_quat_of_known_rotations():
    np.testing.assert_allclose(quat_of(np.eye(3)), [0, 0, 0, 1], atol=1e-15)
    z90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    s = math.sqrt(0.5)
    np.testing.assert_allclose(quat_of(z90), [0, 0, s, s], atol=1e-12)
    x180 = np.diag([1.0, -1, -1])
    np.testing.assert_allclose(np.abs(quat_of(x180)), [1, 0, 0, 0], atol=1e-12)


def test_quat_of_takes_float32_and_lists():
    r = _rotations(3, seed=1)
    np.testing.assert_allclose(quat_of(r.astype(np.float32)), quat_of(r), atol=1e-6)
    np.testing.assert_allclose(quat_of(r[0].tolist()), quat_of(r[0]), atol=1e-15)


def test_qmul_and_qconj_compose_rotations():
    ra, rb = _rotations(16, seed=2), _rotations(16, seed=3)
    qa, qb = quat_of(ra), quat_of(rb)
    np.testing.assert_allclose(quat_to_matrix(torch.from_numpy(qmul(qa, qb))).numpy(), ra @ rb, atol=1e-12)
    ident = qmul(qa, qconj(qa))
    np.testing.assert_allclose(np.abs(ident), np.tile([0, 0, 0, 1.0], (16, 1)), atol=1e-12)
    np.testing.assert_array_equal(qconj(np.array([1.0, 2, 3, 4])), [-1, -2, -3, 4])
    assert qmul([0, 0, 0, 1], [0.0, 0, 1, 0]).tolist() == [0, 0, 1, 0]  # lists, broadcast shapes
    assert qmul(qa, np.array([0, 0, 0, 1.0])).shape == (16, 4)


def test_orthonormal_divides_out_each_columns_scale():
    r = _rotations(8, seed=4)
    scale = np.array([2.0, 0.5, 3.0])
    np.testing.assert_allclose(orthonormal(r * scale), r, atol=1e-12)  # columns scaled: r @ diag(scale)
    np.testing.assert_allclose(orthonormal(np.eye(3) * 7), np.eye(3))


def _fc(path: str) -> NS:
    return NS(data_path=path)


def test_animates_bones_with_the_older_api():
    action = NS(fcurves=[_fc('pose.bones["arm"].rotation_quaternion'), _fc("location")])
    assert animates_bones(action, {"arm", "leg"})
    assert not animates_bones(action, {"leg"})
    assert not animates_bones(NS(fcurves=[_fc("location"), _fc('["prop"]')]), {"arm"})  # an object's action
    assert not animates_bones(NS(fcurves=[]), {"arm"})


def test_animates_bones_with_slotted_actions():
    bag = NS(fcurves=[_fc('pose.bones["spine.001"].location')])
    action = NS(layers=[NS(strips=[NS(channelbags=[NS(fcurves=[]), bag])])], fcurves=[_fc('pose.bones["x"].scale')])
    assert animates_bones(action, {"spine.001"})
    assert not animates_bones(action, {"x"})  # the layers have curves: the older list is not read
    empty_layers = NS(layers=[NS(strips=[NS()])], fcurves=[_fc('pose.bones["x"].scale')])  # a strip without bags
    assert animates_bones(empty_layers, {"x"})  # no curves in the layers: the older list is read
    assert not animates_bones(NS(layers=[]), {"x"})


def test_animates_bones_matches_whole_names():
    action = NS(fcurves=[_fc('pose.bones["arm.L"].location')])
    assert not animates_bones(action, {"arm"}) and not animates_bones(action, {"arm.L.001"})
    assert animates_bones(action, {"arm.L"})


def _mesh(*vertex_groups: list[tuple[int, float]]) -> NS:
    return NS(vertices=[NS(groups=[NS(group=g, weight=w) for g, w in v]) for v in vertex_groups])


def test_vertex_weights_sorted_normalised_and_mapped_to_joints():
    me = _mesh([(0, 0.25), (2, 0.75)], [(1, 2.0)], [(0, 0.1), (1, 0.1), (2, 0.2)])
    wj, wv = vertex_weights(me, {0: 5, 1: 3, 2: 0}, Path("x.blend"), "Body")
    assert wj.dtype == np.int64 and wv.dtype == np.float64 and wj.shape == wv.shape == (3, 3)
    assert wj.tolist() == [[0, 5, 0], [3, 0, 0], [0, 5, 3]]  # ties keep the group order
    np.testing.assert_allclose(wv, [[0.75, 0.25, 0], [1, 0, 0], [0.5, 0.25, 0.25]])
    np.testing.assert_allclose(wv.sum(1), 1.0)
    assert (np.diff(wv, axis=1) <= 0).all()  # largest first


def test_vertex_weights_ignore_other_groups_and_zero_weights():
    me = _mesh([(0, 0.5), (9, 0.5), (1, 0.0)], [(0, 1.0)])  # group 9 is not a deforming bone's
    wj, wv = vertex_weights(me, {0: 2, 1: 1}, Path("x.blend"), "Body")
    assert wj.shape == (2, 1) and wj[:, 0].tolist() == [2, 2]
    np.testing.assert_allclose(wv, [[1.0], [1.0]])


def test_unweighted_vertices_get_the_root_and_a_warning_naming_them():
    me = _mesh([(0, 1.0)], [], [(7, 1.0)])
    with pytest.warns(UserWarning, match=r"x\.blend: mesh object 'Body': 2 of 3 vertices are in no deforming bone"):
        wj, wv = vertex_weights(me, {0: 1}, Path("x.blend"), "Body")
    assert wj.tolist() == [[1], [0], [0]] and wv.tolist() == [[1.0], [1.0], [1.0]]


def test_no_warning_when_every_vertex_is_weighted():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        vertex_weights(_mesh([(0, 1.0)]), {0: 0}, Path("x.blend"), "Body")


def test_a_mesh_without_vertices_gives_empty_weights_or_a_clear_error():
    try:
        wj, wv = vertex_weights(_mesh(), {0: 0}, Path("x.blend"), "Empty")
    except TorchrigError as e:
        assert "Empty" in str(e)
    else:
        assert wj.shape[0] == wv.shape[0] == 0
