"""torchrig.report.viewer.write_viewer: the files it writes, the binary clip layout and the index.

(The page playing a real run's clip in a browser: tests/report/test_viewer.py.)
"""

import json

import numpy as np
import pytest

from torchrig.report.viewer import VENDOR_FILES, write_viewer


def _clip(T, V, seed):
    g = np.random.default_rng(seed)
    return g.normal(size=(T, V, 3)), np.abs(g.normal(size=(T, V)))


def test_the_viewer_files_and_the_clip_layout(tmp_path):
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    rest = np.array([[0.123456789, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    clips = {"walk": _clip(3, 4, 0), "idle": (np.zeros((2, 4, 3)), np.zeros((2, 4)))}
    page = write_viewer(tmp_path / "report", clips, faces, rest, bbox_diagonal=1.5, fps=24)
    assert page == tmp_path / "report" / "viewer.html" and page.is_file()
    for f in VENDOR_FILES:
        assert (tmp_path / "report" / "vendor" / f).stat().st_size > 0
    index = json.loads((tmp_path / "report" / "viewer" / "index.json").read_text())
    assert index["rig"] == "../export/rig.glb" and index["num_vertices"] == 4 and index["bbox_diagonal"] == 1.5
    assert index["faces"] == faces.tolist() and index["rest_vertices"][0][0] == 0.1234568  # 7 decimals
    walk, idle = index["clips"]
    assert (walk["name"], walk["frames"], walk["fps"], walk["file"]) == ("walk", 3, 24.0, "viewer/clip_0.bin")
    assert idle["max_error"] == 1e-12  # an all-zero clip still has a positive colour scale
    data = np.fromfile(tmp_path / "report" / walk["file"], dtype="<f4")
    verts, err = clips["walk"]
    np.testing.assert_array_equal(data[: 3 * 4 * 3].reshape(3, 4, 3), verts.astype("<f4"))
    np.testing.assert_array_equal(data[3 * 4 * 3 :].reshape(3, 4), err.astype("<f4"))
    assert walk["max_error"] == pytest.approx(float(err.astype(np.float32).max()))


def test_no_clip_writes_nothing_and_bad_shapes_are_refused(tmp_path):
    assert write_viewer(tmp_path / "r", {}, np.zeros((0, 3)), np.zeros((4, 3)), 1.0, 30) is None
    assert not (tmp_path / "r").exists()
    verts, err = _clip(3, 4, 1)
    with pytest.raises(ValueError, match=r"clip 'c': expected \(T, 5, 3\) and \(T, 5\), got \(3, 4, 3\), \(3, 4\)"):
        write_viewer(tmp_path / "r", {"c": (verts, err)}, np.zeros((1, 3)), np.zeros((5, 3)), 1.0, 30)
    with pytest.raises(ValueError, match="clip 'd'"):
        write_viewer(tmp_path / "r", {"d": (verts, err[:2])}, np.zeros((1, 3)), np.zeros((4, 3)), 1.0, 30)
