"""Training monitor: a progress bar per stage and TensorBoard logging at the fitter's round ends."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tqdm.auto import tqdm

__all__ = ["TrainMonitor", "error_colors"]


def error_colors(errors: np.ndarray) -> np.ndarray:
    """``(V, 3)`` uint8 RGB of per-vertex errors ``(V,)`` (black = 0 through red/yellow = max)."""
    from matplotlib import cm  # lazy: matplotlib (~1 s) only for the TensorBoard error mesh

    e = np.asarray(errors, dtype=np.float64)
    e = e / max(float(e.max()), 1e-30)
    return (cm.inferno(e)[:, :3] * 255).astype(np.uint8)


class TrainMonitor:
    """Callback for :class:`torchrig.fit.ssds.SSDSFitter`: ``monitor.on_round(fitter, info)``.

    Logs every numeric entry of ``info`` as ``fit/<key>`` (loss, RMSE, helpers, learning rates ...),
    a histogram of the non-zero skin weights, and the rest mesh coloured by per-vertex RMS error
    (``add_mesh``) whenever a helper is inserted and at the end.

    Args:
        tb: a ``torch.utils.tensorboard.SummaryWriter``.
        bbox_diagonal: for the error unit.
        faces: ``(F, 3)`` mesh faces.
        progress: show a tqdm bar of rounds.
        on_round: an extra callback receiving ``info``.
    """

    def __init__(
        self,
        tb,
        bbox_diagonal: float,
        faces: torch.Tensor,
        progress: bool = True,
        on_round: Callable[[dict], None] | None = None,
    ) -> None:
        self.tb = tb
        self.diag = bbox_diagonal
        self.faces = faces.detach().cpu()
        self.on_round_extra = on_round
        self.bar = None
        if progress:
            self.bar = tqdm(desc="fit", unit="round", leave=True)
        self._helpers = 0

    def on_round(self, fitter, info: dict) -> None:
        step = int(info.get("round", 0))
        for key, value in info.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                self.tb.add_scalar(f"fit/{key}", value, step)
        rig = getattr(fitter, "rig_", None)
        if rig is not None:
            w = rig.weight_values.detach().cpu()
            self.tb.add_histogram("weights/nonzero", w[w > 0], step)
            if rig.num_helpers:
                helper_w = w * (rig.weight_indices.cpu() >= rig.skeleton.num_joints)
                self.tb.add_histogram("weights/helpers", helper_w.sum(1), step)
        helpers = int(info.get("helpers", 0))
        if helpers != self._helpers or info.get("final"):
            self._helpers = helpers
            self.log_error_mesh(fitter, step)
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(helpers=helpers, rmse_pct=f"{info.get('rmse_pct_bbox', float('nan')):.4f}")
        if self.on_round_extra is not None:
            self.on_round_extra(info)

    def log_error_mesh(self, fitter, step: int) -> None:
        per_vertex = getattr(fitter, "vertex_rmse", None)
        rig = getattr(fitter, "rig_", None)
        if per_vertex is None or rig is None:
            return
        e = per_vertex().detach().cpu().numpy()
        with torch.no_grad():
            rest = rig.deform(rig.skeleton.rest_pose(1))[0].cpu()
        self.tb.add_mesh(
            "error_mesh",
            vertices=rest[None].float(),
            colors=torch.from_numpy(error_colors(e))[None],
            faces=self.faces[None].int(),
            global_step=step,
        )
        self.tb.add_scalar("fit/max_vertex_rmse_pct", 100.0 * float(e.max()) / self.diag, step)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
