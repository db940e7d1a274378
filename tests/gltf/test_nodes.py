"""torchrig.gltf.nodes: node rotations against torchrig.rotations, tree checks, scene levels, node vectors."""

import json

import numpy as np
import pytest
import torch

from torchrig.gltf.nodes import (
    node_levels,
    node_local,
    node_parents,
    node_trs_vectors,
    node_vector,
    quat_to_matrix_np,
    trs_np,
)
from torchrig.gltf.reader import GltfError, GltfFile
from torchrig.rotations import quat_to_matrix, trs_to_matrix


def _file(tmp_path, nodes, **doc):
    path = tmp_path / "n.gltf"
    path.write_text(json.dumps({"asset": {"version": "2.0"}, "nodes": nodes, **doc}))
    return GltfFile(path)


def test_numpy_rotations_equal_the_torch_ones():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(6, 4)) * 3.0  # not unit: normalised first
    np.testing.assert_allclose(quat_to_matrix_np(q), quat_to_matrix(torch.from_numpy(q / np.linalg.norm(q, axis=1,
                               keepdims=True))).numpy(), atol=1e-12)  # fmt: skip
    t, s = rng.normal(size=(6, 3)), rng.uniform(0.5, 2, size=(6, 3))
    qn = q / np.linalg.norm(q, axis=1, keepdims=True)
    ref = trs_to_matrix(*(torch.from_numpy(x) for x in (t, qn, s))).numpy()
    np.testing.assert_allclose(trs_np(t, q, s), ref, atol=1e-12)
    # broadcasting: one rotation for several translations
    m = trs_np(t, q[0], s[0])
    assert m.shape == (6, 4, 4)
    np.testing.assert_allclose(m[:, :3, 3], t)
    np.testing.assert_allclose(m[:, 3], np.broadcast_to([0.0, 0, 0, 1], (6, 4)))


@pytest.mark.parametrize(
    ("nodes", "message"),
    [
        ([{"children": [2]}, {}], r"node 0: child 2 does not exist \(2 nodes\)"),
        ([{"children": [True]}, {}], "node 0: child True does not exist"),
        ([{"children": [0]}], r"node 0 has several parents"),
        ([{"children": [2]}, {"children": [2]}, {}], r"node 2 has several parents \(0 and 1\): not a tree"),
        (
            [{"children": [1]}, {"children": [2]}, {"children": [0]}],
            r"cycle in the node hierarchy: nodes \[0, 2, 1, 0\]",
        ),
    ],
)
def test_node_parents_refuses_what_is_not_a_forest(tmp_path, nodes, message):
    with pytest.raises(GltfError, match=message):
        node_parents(_file(tmp_path, nodes))


def test_children_that_are_not_an_array_are_refused(tmp_path):
    f = _file(tmp_path, [{}, {}])
    f.doc.nodes[0].children = 1  # (pygltflib refuses it in the JSON already; a dict-built document may hold it)
    with pytest.raises(GltfError, match="node 0: children must be an array of node indices, got 1"):
        node_parents(f)


def test_node_levels_follow_the_default_scene(tmp_path):
    nodes = [{"children": [1]}, {"children": [2, 3]}, {}, {}, {"children": [5]}, {}]
    f = _file(tmp_path, nodes, scenes=[{"nodes": [4]}, {"nodes": [0]}], scene=1)
    parent = node_parents(f)
    assert parent == [-1, 0, 1, 1, -1, 4]
    levels, depth = node_levels(f, parent)
    assert [x.tolist() for x in levels] == [[0], [1], [2, 3]]
    assert depth.tolist() == [0, 1, 2, 2, -1, -1]  # nodes 4 and 5 are not in scene 1
    no_scene = _file(tmp_path, nodes)  # without scenes: every root
    levels, depth = node_levels(no_scene, node_parents(no_scene))
    assert [x.tolist() for x in levels] == [[0, 4], [1, 5], [2, 3]]


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"scenes": [{"nodes": [0]}], "scene": 2}, r"scene 2 does not exist \(1 scenes\)"),
        ({"scenes": [{"nodes": [0, 7]}]}, r"scene 0: nodes must be indices in \[0, 2\)"),
        ({"scenes": [{"nodes": [1]}]}, r"scene 0: a root node \[1\] has a parent"),
    ],
)
def test_node_levels_refuse_bad_scenes(tmp_path, doc, message):
    f = _file(tmp_path, [{"children": [1]}, {}], **doc)
    with pytest.raises(GltfError, match=message):
        node_levels(f, node_parents(f))


def test_node_vectors_defaults_checks_and_normalisation(tmp_path):
    nodes = [
        {},
        {"translation": [1, 2, 3], "rotation": [0, 0, 0, 2.0], "scale": [1, 2, 3]},
        {"translation": [1, 2]},
        {"rotation": [0, 0, 0, 0]},
        {"scale": [1, 1, 1]},
        {"matrix": [2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 2, 0, 1, 2, 3, 1]},
    ]
    f = _file(tmp_path, nodes)
    t, q, s = node_trs_vectors(f, 0)
    assert t.tolist() == [0, 0, 0] and q.tolist() == [0, 0, 0, 1] and s.tolist() == [1, 1, 1]
    t, q, s = node_trs_vectors(f, 1)
    assert q.tolist() == [0, 0, 0, 1.0] and t.dtype == np.float64
    np.testing.assert_allclose(node_local(f, 1), np.diag([1.0, 2, 3, 1]) + np.pad(np.c_[[1, 2, 3]], ((0, 1), (3, 0))))
    with pytest.raises(GltfError, match=r"node 2: translation must be 3 finite numbers, got \[1.0, 2.0\]"):
        node_trs_vectors(f, 2)
    with pytest.raises(GltfError, match="node 3: rotation .* is not a unit quaternion"):
        node_trs_vectors(f, 3)
    f.doc.nodes[4].scale = ["a", 1, 1]
    with pytest.raises(GltfError, match="node 4: scale must be 3 finite numbers"):
        node_vector(f, 4, "scale", 3, [1.0, 1.0, 1.0])
    f.doc.nodes[4].scale = [1.0, float("inf"), 1.0]
    with pytest.raises(GltfError, match="node 4: scale must be 3 finite numbers"):
        node_vector(f, 4, "scale", 3, [1.0, 1.0, 1.0])
    m = node_local(f, 5)  # the file's column-major matrix
    np.testing.assert_allclose(m[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(np.diag(m), [2, 2, 2, 1])
