"""torchrig.io._gltf_skins: mesh node selection, skin checks, the reference skin, bind matrices and offsets."""

import base64
import json

import numpy as np
import pytest
import torch

from torchrig.gltf.reader import GltfError, GltfFile
from torchrig.io._gltf_skins import (
    bind_offset,
    check_ibm,
    part_names,
    read_ibm,
    reference_skin,
    select_mesh_nodes,
    skin_joints,
)
from torchrig.rotations import random_quat, trs_to_matrix


def _file(tmp_path, nodes, skins, meshes=None, ibm=None, name="s.gltf"):
    meshes = meshes or [{"name": f"mesh{i}", "primitives": [{"attributes": {}}]} for i in range(3)]
    doc = {"asset": {"version": "2.0"}, "nodes": nodes, "skins": skins, "meshes": meshes}
    if ibm is not None:
        blob = np.ascontiguousarray(ibm.transpose(0, 2, 1), dtype="<f4").tobytes()  # column-major
        doc["buffers"] = [{"uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode(),
                           "byteLength": len(blob)}]  # fmt: skip
        doc["bufferViews"] = [{"buffer": 0, "byteLength": len(blob)}]
        doc["accessors"] = [{"bufferView": 0, "componentType": 5126, "count": ibm.shape[0], "type": "MAT4"}]
        for s in skins:
            s["inverseBindMatrices"] = 0
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return GltfFile(path)


def _character(tmp_path, **kw):
    nodes = [{"name": "root", "children": [1]}, {"name": "arm", "children": [2]}, {"name": "hand"},
             {"name": "body", "mesh": 0, "skin": 0}, {"name": "glove", "mesh": 1, "skin": 1},
             {"name": "hat", "mesh": 2, "skin": 2}, {"name": "prop", "mesh": 2}]  # fmt: skip
    skins = [{"joints": [0, 1, 2], "name": "full"}, {"joints": [2, 1]}, {"joints": [1, 0, 2]}]
    return _file(tmp_path, nodes, skins, **kw)


def test_select_mesh_nodes_by_node_or_mesh_name(tmp_path):
    f = _character(tmp_path)
    assert select_mesh_nodes(f, None) == [3, 4, 5]  # skinned nodes only, file order
    assert select_mesh_nodes(f, "glove") == [4]
    assert select_mesh_nodes(f, ["hat", "body"]) == [3, 5]  # file order, not the list's
    assert select_mesh_nodes(f, "mesh1") == [4]  # no node of that name: the mesh's own name
    with pytest.raises(
        GltfError, match=r"mesh='cape': no skinned mesh node of that name; .*\['body', 'glove', 'hat'\]"
    ):
        select_mesh_nodes(f, "cape")
    with pytest.raises(GltfError, match="expected a name or a list of distinct names"):
        select_mesh_nodes(f, ["hat", "hat"])
    with pytest.raises(GltfError, match="expected a name or a list of distinct names"):
        select_mesh_nodes(f, [])


def test_files_without_skins_or_skinned_meshes_are_refused(tmp_path):
    with pytest.raises(GltfError, match="no skin: this is not a skinned asset"):
        select_mesh_nodes(_file(tmp_path, [{"mesh": 0}], []), None)
    with pytest.raises(GltfError, match="no skinned mesh: no node has both a mesh and a skin"):
        select_mesh_nodes(_file(tmp_path, [{"mesh": 0}, {}], [{"joints": [1]}], name="b.gltf"), None)
    with pytest.raises(GltfError, match="node 0: skin 4 does not exist"):
        select_mesh_nodes(_file(tmp_path, [{"mesh": 0, "skin": 4}], [{"joints": [0]}], name="c.gltf"), None)


def test_skin_joints_are_checked(tmp_path):
    f = _file(tmp_path, [{}, {}], [{"joints": [1, 0]}, {"joints": []}, {"joints": [0, 5]}, {"joints": [1, 1]}])
    assert skin_joints(f, 0) == [1, 0]
    with pytest.raises(GltfError, match="skin 1 has no joints"):
        skin_joints(f, 1)
    with pytest.raises(GltfError, match=r"skin 2: joint node 5 does not exist \(2 nodes\)"):
        skin_joints(f, 2)
    with pytest.raises(GltfError, match=r"skin 3: a node is listed twice in joints \[1, 1\]"):
        skin_joints(f, 3)


def test_the_reference_skin_holds_every_meshs_joints(tmp_path):
    f = _character(tmp_path)
    assert reference_skin(f, [4]) == 1
    assert reference_skin(f, [4, 3, 5]) == 0  # the most joints, the first on ties (skins 0 and 2)
    assert reference_skin(f, [5, 3]) == 2
    f.doc.skins[1].joints = [2, 6]  # a joint outside the other skins: another skeleton
    message = (r"different skeletons: .*meshes \['glove'\] use skin 1 \(2 joints, 1 of them not joints of "
               r"skin 0 'full' \(first: 'prop'\)\).*source.mesh='glove'")  # fmt: skip
    with pytest.raises(GltfError, match=message):
        reference_skin(f, [3, 4])


def _affine(n, seed):
    g = torch.Generator().manual_seed(seed)
    D = torch.float64
    m = trs_to_matrix(torch.randn(n, 3, generator=g, dtype=D), random_quat(n, generator=g, dtype=D),
                      torch.rand(n, 3, generator=g, dtype=D) + 0.5)  # fmt: skip
    return m.numpy()


def test_inverse_bind_matrices_are_read_column_major_and_default_to_identity(tmp_path):
    ibm = _affine(4, 0)
    f = _character(tmp_path, ibm=ibm.astype(np.float32).astype(np.float64))
    got = read_ibm(f, 0, 3)
    np.testing.assert_array_equal(got, ibm[:3].astype(np.float32).astype(np.float64))  # the first `count`
    with pytest.raises(GltfError, match="count 4, expected at least 5"):
        read_ibm(f, 0, 5)
    g = _character(tmp_path)
    np.testing.assert_array_equal(read_ibm(g, 1, 2), np.broadcast_to(np.eye(4), (2, 4, 4)))


def test_check_ibm_refuses_singular_and_projective_matrices(tmp_path):
    f = _character(tmp_path)
    good = _affine(3, 1)
    check_ibm(f, 0, good, ["[0]", "[1]", "[2]"])
    bad = good.copy()
    bad[1, :3, :3] = 0.0
    with pytest.raises(GltfError, match=r"skin 0 inverseBindMatrices\[1\] of joint 'arm' is singular \(det 0\)"):
        check_ibm(f, 0, bad, ["[0]", "[1] of joint 'arm'", "[2]"])
    bad = good.copy()
    bad[2, 3, 0] = 0.1
    with pytest.raises(GltfError, match=r"inverseBindMatrices\[2\] is not affine"):
        check_ibm(f, 0, bad, ["[0]", "[1]", "[2]"])


def test_bind_offset_recovers_the_common_map_or_refuses(tmp_path):
    f = _character(tmp_path)
    ref = _affine(3, 2)
    D = _affine(1, 3)[0]
    own = ref @ D
    np.testing.assert_allclose(bind_offset(f, "glove", ref, own, ["a", "b", "c"]), D, atol=1e-10)
    own[2] = ref[2] @ _affine(1, 4)[0]  # joint c bound in another pose
    with pytest.raises(GltfError, match="glove: its skin binds joints 'a' and 'c' in another pose"):
        bind_offset(f, "glove", ref, own, ["a", "b", "c"])


def test_part_names_are_unique(tmp_path):
    nodes = [{"name": "body", "mesh": 0, "skin": 0}, {"name": "body", "mesh": 1, "skin": 0}, {"mesh": 2, "skin": 0},
             {"name": "body_1", "mesh": 0, "skin": 0}]  # fmt: skip
    f = _file(tmp_path, nodes, [{"joints": [0]}])
    names = part_names(f, [0, 1, 2, 3])
    assert names[:3] == ["body", "body_1", "node_2"] and len(set(names)) == 4
