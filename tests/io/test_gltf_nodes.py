"""torchrig.io._gltf_nodes: matrix decomposition, memoised globals, joint names, topological order, skeleton parents."""

import json

import numpy as np
import pytest
import torch

from torchrig.gltf.reader import GltfError, GltfFile
from torchrig.io._gltf_nodes import Hierarchy, joint_names, node_name, node_trs, skeleton_parents, topological_order
from torchrig.rotations import random_quat, trs_to_matrix


def _file(tmp_path, nodes, name="n.gltf"):
    path = tmp_path / name
    path.write_text(json.dumps({"asset": {"version": "2.0"}, "nodes": nodes}))
    return GltfFile(path)


def _column_major(m):
    return [float(x) for x in np.asarray(m).T.reshape(-1)]


def _trs(seed, reflect=False):
    g = torch.Generator().manual_seed(seed)
    t = torch.randn(3, generator=g, dtype=torch.float64)
    q = random_quat(generator=g, dtype=torch.float64)
    s = torch.rand(3, generator=g, dtype=torch.float64) + 0.5
    if reflect:
        s[0] = -s[0]
    return t.numpy(), q.numpy(), s.numpy(), trs_to_matrix(t, q, s).numpy()


def test_a_matrix_node_decomposes_into_its_trs(tmp_path):
    t, q, s, m = _trs(0)
    _, _, _, m_ref = _trs(1, reflect=True)
    f = _file(tmp_path, [{"matrix": _column_major(m)}, {"matrix": _column_major(m_ref)}, {"translation": [1, 2, 3]}])
    t2, q2, s2 = node_trs(f, 0)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    np.testing.assert_allclose(s2, s, atol=1e-12)
    np.testing.assert_allclose(abs(float(q2 @ q)), 1.0, atol=1e-12)  # q up to sign
    t3, q3, s3 = node_trs(f, 1)  # a reflection: one negative scale, and the product is the matrix again
    assert (s3 < 0).sum() == 1
    back = trs_to_matrix(*(torch.from_numpy(x) for x in (t3, q3, s3))).numpy()
    np.testing.assert_allclose(back, m_ref, atol=1e-10)
    assert node_trs(f, 2)[0].tolist() == [1, 2, 3]


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.diag([1.0, 0.0, 1.0, 1.0]), "matrix has a zero scale"),
        (
            np.array([[1.0, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
            r"matrix is not a translation-rotation-scale \(shear or projection\)",
        ),
        (
            np.array([[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]]),
            r"matrix is not a translation-rotation-scale \(shear or projection\)",
        ),
    ],
)
def test_matrices_that_are_not_trs_are_refused(tmp_path, matrix, message):
    f = _file(tmp_path, [{"matrix": _column_major(matrix)}])
    with pytest.raises(GltfError, match=f"node 0: {message}"):
        node_trs(f, 0)


def test_globals_are_the_product_of_the_locals_down_the_chain(tmp_path):
    mats = [_trs(i)[3] for i in range(4)]
    nodes = [{"matrix": _column_major(m)} for m in mats]
    for i in range(3):
        nodes[i]["children"] = [i + 1]
    h = Hierarchy(_file(tmp_path, nodes))
    np.testing.assert_allclose(h.globl(3), mats[0] @ mats[1] @ mats[2] @ mats[3], atol=1e-10)
    np.testing.assert_allclose(h.globl(1), mats[0] @ mats[1], atol=1e-12)
    assert set(h._global) == {0, 1, 2, 3}  # memoised along the way
    np.testing.assert_array_equal(h.globl(-1), np.eye(4))


def test_joint_names_are_unique_and_never_empty(tmp_path):
    f = _file(tmp_path, [{"name": "arm"}, {"name": "arm"}, {}, {"name": "leg"}, {"name": "arm_1"}, {"name": "joint_2"}])
    assert joint_names(f, [0, 1, 2, 3]) == ["arm_0", "arm_1", "joint_2", "leg"]
    names = joint_names(f, [4, 0, 1, 5, 2])
    assert len(set(names)) == 5 and names[0] == "arm_1" and names[3] == "joint_2"
    assert node_name(f, 2) == "node_2" and node_name(f, 3) == "leg"


def test_topological_order_is_stable_and_puts_parents_first():
    parents = [3, -1, 1, 1, -1, 4, 0]
    order = topological_order(parents)
    assert sorted(order) == list(range(7))
    pos = {j: k for k, j in enumerate(order)}
    assert all(p == -1 or pos[p] < pos[j] for j, p in enumerate(parents))
    assert order == [1, 2, 3, 0, 4, 5, 6]  # the smallest available index first
    assert topological_order([-1, 0, 1]) == [0, 1, 2]


def test_skeleton_parents_through_identity_nodes_and_roots(tmp_path):
    nodes = [{"children": [1]}, {"children": [2], "name": "hip"}, {"children": [3], "name": "group"},
             {"children": [4], "name": "knee"}, {"name": "foot", "translation": [0, 1, 0]}]  # fmt: skip
    f = _file(tmp_path, nodes)
    parents, above = skeleton_parents(f, Hierarchy(f), [1, 3, 4])
    assert parents == [-1, 0, 1]  # knee hangs below hip through the identity node 'group'
    assert above == [0, -2, -2]  # the root's node above it
    nodes[2]["translation"] = [0.0, 0.5, 0.0]
    f = _file(tmp_path, nodes, name="m.gltf")
    with pytest.raises(GltfError, match="joint 'knee' hangs below joint 'hip' through the non-joint node 'group'"):
        skeleton_parents(f, Hierarchy(f), [1, 3, 4])
