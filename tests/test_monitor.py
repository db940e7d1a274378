"""torchrig.monitor: error colours, and what TrainMonitor logs at each round end (a recording writer)."""

from types import SimpleNamespace

import numpy as np
import torch

from torchrig.monitor import TrainMonitor, error_colors
from torchrig.rotations import quat_identity
from torchrig.skeleton import Skeleton


class _Writer:
    """Records SummaryWriter calls."""

    def __init__(self):
        self.calls = []

    def add_scalar(self, tag, value, step):
        self.calls.append(("scalar", tag, value, step))

    def add_histogram(self, tag, values, step):
        self.calls.append(("histogram", tag, values, step))

    def add_mesh(self, tag, vertices, colors, faces, global_step):
        self.calls.append(("mesh", tag, (vertices, colors, faces), global_step))

    def tags(self, kind):
        return [c[1] for c in self.calls if c[0] == kind]


def _fitter(helpers=1):
    """A fitter-like object: a 2-joint rig with ``helpers`` helper slots and per-vertex RMS errors."""
    sk = Skeleton(["a", "b"], [-1, 0], torch.tensor([[0.0, 0, 0], [1, 0, 0]]), quat_identity(2))
    v = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    idx = torch.tensor([[0, 2], [1, 0], [2, 1]])
    w = torch.tensor([[0.5, 0.5], [1.0, 0.0], [0.25, 0.75]])

    class _Rig:
        skeleton, weight_indices, weight_values, num_helpers = sk, idx, w, helpers

        def deform(self, rotations):
            return v.expand(rotations.shape[0], -1, -1)

    return SimpleNamespace(rig_=_Rig(), vertex_rmse=lambda: torch.tensor([0.0, 0.5, 2.0]))


def test_error_colors_go_from_black_to_bright():
    c = error_colors(np.array([0.0, 1.0, 2.0, 4.0]))
    assert c.shape == (4, 3) and c.dtype == np.uint8
    assert int(c[0].max()) < 10  # zero error: (nearly) black
    brightness = c.astype(int).sum(1)
    assert (np.diff(brightness) > 0).all()  # brighter with the error
    assert np.array_equal(error_colors(np.array([0.0, 2.0, 4.0, 8.0])), c)  # relative to the maximum
    assert error_colors(np.zeros(3)).shape == (3, 3)  # all zero: no division by zero


def test_numeric_info_is_logged_and_the_error_mesh_when_helpers_change():
    tb, extra = _Writer(), []
    mon = TrainMonitor(tb, bbox_diagonal=4.0, faces=torch.tensor([[0, 1, 2]]), progress=False, on_round=extra.append)
    fitter = _fitter()
    mon.on_round(fitter, {"round": 3, "loss": 0.5, "helpers": 0, "converged": True, "stop": "tol", "lr": 1})
    assert sorted(mon_tags := tb.tags("scalar")) == ["fit/helpers", "fit/loss", "fit/lr", "fit/round"]
    assert all(c[3] == 3 for c in tb.calls)  # every entry at the round's step
    assert "fit/converged" not in mon_tags  # booleans and strings are not scalars
    assert tb.tags("histogram") == ["weights/nonzero", "weights/helpers"] and tb.tags("mesh") == []
    nonzero = tb.calls[[c[1] for c in tb.calls].index("weights/nonzero")][2]
    assert sorted(nonzero.tolist()) == [0.25, 0.5, 0.5, 0.75, 1.0]
    helper_share = tb.calls[[c[1] for c in tb.calls].index("weights/helpers")][2]
    assert helper_share.tolist() == [0.5, 0.0, 0.25]  # weight on bone index >= J = 2, per vertex
    assert extra == [{"round": 3, "loss": 0.5, "helpers": 0, "converged": True, "stop": "tol", "lr": 1}]
    tb.calls.clear()
    mon.on_round(fitter, {"round": 4, "helpers": 1})  # a helper was inserted: the error mesh
    assert tb.tags("mesh") == ["error_mesh"] and "fit/max_vertex_rmse_pct" in tb.tags("scalar")
    (vertices, colors, faces), step = next((c[2], c[3]) for c in tb.calls if c[0] == "mesh")
    assert vertices.shape == (1, 3, 3) and colors.shape == (1, 3, 3) and faces.dtype == torch.int32 and step == 4
    assert next(c[2] for c in tb.calls if c[1] == "fit/max_vertex_rmse_pct") == 50.0  # 100 * 2.0 / 4.0
    tb.calls.clear()
    mon.on_round(fitter, {"round": 5, "helpers": 1})
    assert tb.tags("mesh") == []
    mon.on_round(fitter, {"round": 6, "helpers": 1, "final": True})
    assert tb.tags("mesh") == ["error_mesh"]


def test_without_a_rig_nothing_but_scalars_and_the_bar_counts_rounds():
    tb = _Writer()
    mon = TrainMonitor(tb, 1.0, torch.zeros(0, 3, dtype=torch.long), progress=True)
    bare = SimpleNamespace()
    for r in range(3):
        mon.on_round(bare, {"round": r, "helpers": r, "rmse_pct_bbox": 0.1})
    assert {c[0] for c in tb.calls} == {"scalar"}
    assert mon.bar.n == 3 and "helpers=2" in str(mon.bar.postfix)
    mon.close()
    assert mon.bar is None
    mon.close()  # twice is fine
