"""torchrig.evaluate.metrics: the metric definitions, invariances, the worst pose and the table layout."""

import numpy as np
import pytest
import torch

from torchrig.evaluate.metrics import error_metrics, format_table, vertex_errors


def test_vertex_errors_are_euclidean_distances_in_float64():
    g = np.random.default_rng(0)
    p, y = g.normal(size=(3, 5, 3)).astype(np.float32), g.normal(size=(3, 5, 3)).astype(np.float32)
    e = vertex_errors(p, y)
    assert e.shape == (3, 5) and e.dtype == np.float64
    np.testing.assert_allclose(e, np.sqrt(((p.astype(np.float64) - y) ** 2).sum(-1)))
    t = torch.tensor(p, requires_grad=True)  # a tensor that needs grad is detached
    np.testing.assert_allclose(vertex_errors(t, torch.tensor(y)), e)
    for bad in ((np.zeros((3, 5)), np.zeros((3, 5))), (np.zeros((3, 5, 2)), np.zeros((3, 5, 2)))):
        with pytest.raises(ValueError, match=r"expected two \(Q, V, 3\) arrays of one shape"):
            vertex_errors(*bad)


def test_metrics_are_invariant_to_a_common_translation_and_scale_with_the_units():
    g = np.random.default_rng(1)
    y = g.normal(size=(4, 6, 3))
    p = y + 0.1 * g.normal(size=(4, 6, 3))
    m = error_metrics(p, y, 2.0)
    shifted = error_metrics(p + [5.0, -1, 2], y + [5.0, -1, 2], 2.0)
    scaled = error_metrics(3 * p, 3 * y, 6.0)
    for k in ("rmse", "max", "mean"):
        assert shifted[k] == pytest.approx(m[k], rel=1e-9)
        assert scaled[k] == pytest.approx(3 * m[k], rel=1e-12)
        assert scaled[f"{k}_pct"] == pytest.approx(m[f"{k}_pct"], rel=1e-12)  # the percentage is unit-free
    assert m["mean"] <= m["rmse"] <= m["max"]


def test_the_worst_pose_is_the_one_of_largest_rmse_not_of_largest_max():
    y = np.zeros((2, 4, 3))
    p = y.copy()
    p[0, 0, 0] = 1.5  # pose 0: one vertex 1.5 off (RMSE 0.75)
    p[1, :, 1] = 1.0  # pose 1: every vertex 1.0 off (RMSE 1.0)
    m = error_metrics(p, y, 1.0)
    assert m["worst_pose"] == 1 and m["max"] == 1.5


def test_format_table_layout():
    m = {"poses": 12, "rmse": 0.0123, "max": 0.5, "mean": 0.01, "rmse_pct": 1.23456, "max_pct": 50.0}
    text = format_table({"test": m, "animation walk": m}, title="Results")
    lines = text.splitlines()
    assert lines[0] == "Results" and lines[1].split() == [
        "set",
        "poses",
        "RMSE",
        "max",
        "mean",
        "RMSE",
        "%",
        "max",
        "%",
    ]
    assert set(lines[2]) == {"-"} and len(lines[2]) == len(lines[1])
    assert lines[3].split() == ["test", "12", "1.230e-02", "5.000e-01", "1.000e-02", "1.235", "50.000"]
    assert lines[4].startswith("animation walk") and all(len(s) == len(lines[1]) for s in lines[3:])
    assert format_table({}).splitlines()[0].startswith("set")  # no title line without a title
