"""torchrig.rig_glb: what the runtime's reader of rig.glb refuses, its node globals, and baked clips it reads.

(A written rig read back field by field: tests/export/test_export_gltf.py; truncated files: tests/test_runtime.py.)
"""

import json
import logging

import numpy as np
import pytest
from rig_factory import make_clip, make_rig

from torchrig.export.gltf import write_rig_glb
from torchrig.gltf.reader import split_glb
from torchrig.gltf.writer import glb_bytes
from torchrig.rig_glb import RigFile, RigFileError, read_rig_glb


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A K = 4, H = 2 rig.glb with one baked clip: ``(path, json document, binary chunk)``."""
    rig = make_rig(K=4, H=2)
    path = tmp_path_factory.mktemp("rig") / "rig.glb"
    write_rig_glb(path, rig, animations={"wave": make_clip(rig)})
    text, blob = split_glb(path.read_bytes())
    return path, json.loads(text), blob


def _edited(tmp_path, written, edit, name="e.glb"):
    _, doc, blob = written
    doc = json.loads(json.dumps(doc))  # a deep copy
    edit(doc)
    path = tmp_path / name
    path.write_bytes(glb_bytes(json.dumps(doc).encode(), blob))
    return path


def test_the_joint_count_comes_from_the_skin_or_the_caller(tmp_path, written):
    path, doc, _ = written
    g = RigFile(path)
    assert (g.num_joints, g.num_helpers) == (4, 2) and g.names[4:] == ["helper_0", "helper_1"]
    with pytest.raises(RigFileError, match=r"the skin has 4 skeleton joints, not num_joints=5"):
        RigFile(path, num_joints=5)
    plain = _edited(tmp_path, written, lambda d: d["skins"][0].pop("extras"))
    with pytest.raises(RigFileError, match="cannot tell skeleton joints from helpers"):
        RigFile(plain)
    assert RigFile(plain, num_joints=4).num_helpers == 2
    with pytest.raises(RigFileError, match=r"num_joints=7 but the skin has 6 joints"):
        RigFile(plain, num_joints=7)
    key = next(iter(doc["skins"][0]["extras"]))
    bad = _edited(tmp_path, written, lambda d: d["skins"][0]["extras"][key].update(num_joints="4"), "b.glb")
    with pytest.raises(RigFileError, match=f"skin extras.{key}.num_joints must be an integer, got '4'"):
        RigFile(bad)


def _helper_under_helper(d):
    skin = d["skins"][0]["joints"]
    h0, h1 = skin[4], skin[5]
    for n in d["nodes"]:
        if h1 in n.get("children", []):
            n["children"].remove(h1)
    d["nodes"][h0].setdefault("children", []).append(h1)


IDENTITY = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["skins"].append(dict(d["skins"][0])), "expected exactly one skin, found 2"),
        (lambda d: d["skins"][0]["joints"].append(d["skins"][0]["joints"][0]), "a node is listed twice"),
        (lambda d: d["skins"][0].update(joints=[]), "skin joints must be node indices"),
        (_helper_under_helper, "every helper bone must be a child node of a skeleton joint"),
        (lambda d: d["nodes"][d["skins"][0]["joints"][1]].update(matrix=IDENTITY),
         r"skin joint node \d+ uses a matrix; animated nodes must use TRS"),
        (lambda d: d["scenes"][0].update(nodes=[]),
         "every skin joint and every skinned mesh node must be in the scene"),
        (lambda d: [n.pop("skin", None) for n in d["nodes"]],
         r"expected skinned mesh nodes all with skin 0, found nodes \[\]"),
    ],
)  # fmt: skip
def test_files_that_are_not_a_torchrig_rig_are_refused(tmp_path, written, edit, message):
    with pytest.raises(RigFileError, match=message):
        RigFile(_edited(tmp_path, written, edit))


def test_a_gltf_without_a_glb_container_is_refused(tmp_path, written):
    _, doc, _ = written
    (tmp_path / "r.gltf").write_text(json.dumps(doc))
    with pytest.raises(RigFileError, match="expected a GLB with one embedded binary buffer"):
        RigFile(tmp_path / "r.gltf")


def test_globals_are_parent_globals_times_locals(written):
    g = RigFile(written[0])
    rng = np.random.default_rng(0)
    local = np.broadcast_to(g.base_local, (2,) + g.base_local.shape).copy()
    local[:, :, :3, 3] += rng.normal(size=local[:, :, :3, 3].shape)
    glob = g.globals(local)

    def chain(i, k):
        return local[k, i] if g.node_parent[i] < 0 else chain(g.node_parent[i], k) @ local[k, i]

    for k in range(2):
        for i in range(len(g.node_parent)):
            np.testing.assert_allclose(glob[k, i], chain(i, k), atol=1e-12)
    np.testing.assert_allclose(g.rest_globals(), g.globals(g.base_local[None])[0])


def test_baked_clips_fill_missing_tracks_with_the_rest_and_skip_other_grids(tmp_path, written, caplog):
    _, doc, _ = written
    helper_nodes = set(doc["skins"][0]["joints"][4:])

    def drop_helper_scale(d):
        a = d["animations"][0]
        a["channels"] = [c for c in a["channels"] if not (c["target"]["node"] in helper_nodes
                                                          and c["target"]["path"] == "scale")]  # fmt: skip

    g = RigFile(_edited(tmp_path, written, drop_helper_scale))
    clip = g.animations()["wave"]
    np.testing.assert_allclose(clip["helper_scale"], np.broadcast_to(g.rest_s[4:], clip["helper_scale"].shape))
    assert clip["rotations"].shape == (5, 4, 4) and clip["times"].shape == (5,)

    def step(d):
        d["animations"][0]["samplers"][0]["interpolation"] = "STEP"

    with caplog.at_level(logging.WARNING, logger="torchrig.rig_glb"):
        assert RigFile(_edited(tmp_path, written, step, "s.glb")).animations() == {}
    assert "is not LINEAR on one time grid; not read" in caplog.text

    def bad_target(d):
        d["animations"][0]["channels"][0]["target"]["path"] = "weights"

    with pytest.raises(RigFileError, match=r"channel 0: target \d+\.'weights' is not a node's T, R or S"):
        RigFile(_edited(tmp_path, written, bad_target, "t.glb")).animations()


def test_read_rig_glb_root_transform_and_mesh_fields(written):
    d = read_rig_glb(written[0])
    g = RigFile(written[0])
    roots = [int(g.skin_nodes[j]) for j in range(4) if g.bone_parent[j] < 0]
    p = int(g.node_parent[roots[0]])
    np.testing.assert_allclose(d["root_transform"], np.eye(4) if p < 0 else g.rest_globals()[p])
    np.testing.assert_allclose(d["mesh_transform"], g.rest_globals()[g.mesh_node])
    assert d["meshes"][0]["vertex_count"] == d["bind_vertices"].shape[0] == 32
    assert d["weight_indices"].shape == d["weight_values"].shape == (32, 4)
    np.testing.assert_allclose(d["weight_values"].sum(1), 1.0, atol=1e-6)
