"""Metrics and the error picture."""

import numpy as np
import pytest
import torch

from torchrig.evaluate import error_metrics, format_table, vertex_errors
from torchrig.evaluate.render import render_error_png


def test_metrics_known_values():
    y = np.zeros((2, 3, 3))
    p = y.copy()
    p[0, 0] = [3.0, 4.0, 0.0]  # error 5 on one vertex of pose 0
    p[1, 2] = [0.0, 0.0, 1.0]  # error 1 on one vertex of pose 1
    m = error_metrics(p, y, bbox_diagonal=10.0)
    assert m["poses"] == 2
    assert m["max"] == pytest.approx(5.0)
    assert m["mean"] == pytest.approx(6.0 / 6)
    assert m["rmse"] == pytest.approx(np.sqrt(26.0 / 6))
    assert m["max_pct"] == pytest.approx(50.0)
    assert m["worst_pose"] == 0
    assert error_metrics(torch.tensor(p), torch.tensor(y), 10.0)["rmse"] == pytest.approx(m["rmse"])
    assert "RMSE" in format_table({"test": m})


def test_vertex_errors_shape_error():
    with pytest.raises(ValueError, match=r"\(Q, V, 3\)"):
        vertex_errors(np.zeros((2, 3, 3)), np.zeros((2, 4, 3)))


def test_render_png(tmp_path):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(mesh.vertices)
    out = render_error_png(tmp_path / "e.png", v, v * 1.05, mesh.faces, v, title="sphere")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert not list(tmp_path.glob("*.tmp.png"))
