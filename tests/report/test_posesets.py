"""torchrig.report.posesets: the evaluation-set file format, round trip and every refusal."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from torchrig.io.npz import NpzError
from torchrig.report.posesets import load_pose_sets, save_pose_sets

J, V = 3, 5


def _source(dtype=torch.float64):
    return SimpleNamespace(num_joints=J, num_vertices=V, bind_vertices=torch.zeros(V, 3, dtype=dtype))


def _set(Q, seed):
    g = np.random.default_rng(seed)
    q = g.normal(size=(Q, J, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True), g.normal(size=(Q, V, 3))


def test_round_trip_of_several_sets_in_the_sources_dtype(tmp_path):
    a, b = _set(4, 0), _set(2, 1)
    save_pose_sets(tmp_path / "s.npz", {"walk.1": a, "run-fast_2": b})
    got = load_pose_sets(tmp_path / "s.npz", _source())
    assert list(got) == ["poses:run-fast_2", "poses:walk.1"]  # sorted by name
    p, v = got["poses:walk.1"]
    assert p.dtype == v.dtype == torch.float64 and p.shape == (4, J, 4) and v.shape == (4, V, 3)
    np.testing.assert_allclose(p.numpy(), a[0], atol=1e-6)  # stored as float32
    np.testing.assert_allclose(v.numpy(), a[1].astype(np.float32))
    assert load_pose_sets(tmp_path / "s.npz", _source(torch.float32))["poses:walk.1"][0].dtype == torch.float32
    assert load_pose_sets(None, _source()) == {} and load_pose_sets("", _source()) == {}


def test_quaternions_are_renormalised_and_zero_ones_refused(tmp_path):
    q, v = _set(2, 2)
    np.savez(tmp_path / "a.npz", poses_x=3.0 * q, vertices_x=v)
    p, _ = load_pose_sets(tmp_path / "a.npz", _source())["poses:x"]
    torch.testing.assert_close(p.norm(dim=-1), torch.ones(2, J, dtype=torch.float64))
    q[1, 2] = 0.0
    np.savez(tmp_path / "b.npz", poses_x=q, vertices_x=v)
    with pytest.raises(NpzError, match="'poses_x' holds a zero quaternion"):
        load_pose_sets(tmp_path / "b.npz", _source())


@pytest.mark.parametrize(
    ("arrays", "message"),
    [
        ({"poses_x": np.zeros((2, J + 1, 4)), "vertices_x": np.zeros((2, V, 3))},
         r"'poses_x' must have shape \(Q, 3, 4\)"),
        ({"poses_x": np.ones((2, J, 4)), "vertices_x": np.full((2, V, 3), np.nan)}, "set 'x' holds non-finite values"),
        ({"poses_x": np.ones((2, J, 4)), "vertices_x": np.zeros((2, V, 3)), "extra": np.zeros(1)},
         r"unpaired or unknown: \['extra'\]"),
        ({"vertices_x": np.zeros((2, V, 3))}, "expected keys poses_<name> and vertices_<name>"),
    ],
)  # fmt: skip
def test_bad_files_name_the_key_and_the_problem(tmp_path, arrays, message):
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(NpzError, match=message):
        load_pose_sets(tmp_path / "bad.npz", _source())


def test_unreadable_files_and_bad_names(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a zip file at all")
    with pytest.raises(NpzError, match="junk.npz: not a readable .npz file"):
        load_pose_sets(tmp_path / "junk.npz", _source())
    with pytest.raises(ValueError, match="set name 'a b' must match"):
        save_pose_sets(tmp_path / "x.npz", {"a b": _set(1, 0)})
    assert not (tmp_path / "x.npz").exists()
