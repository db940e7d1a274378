"""The refine stage: weights, helper binds and controller trained end to end, through the controller.

- :mod:`~torchrig.refine.stage`: :func:`refine`, the stage (re-solve, method, re-solve);
- :mod:`~torchrig.refine.end_to_end`: ``method="joint"`` (supports re-selected, helper binds, L1 proximal step,
  :mod:`~torchrig.refine.prox`);
- :mod:`~torchrig.refine.masked`: ``method="masked"`` (fixed supports, coefficients inside the LASSO pattern);
- :mod:`~torchrig.refine.resolve` and :mod:`~torchrig.refine.weight_solve`: the exact top-K NNLS re-solve of
  every vertex's weights against the controller's predicted helper transforms;
- :mod:`~torchrig.refine.config`: :class:`RefineConfig`, the ``refine`` section and its defaults.
"""

from torchrig.refine.config import RefineConfig
from torchrig.refine.stage import refine

__all__ = ["RefineConfig", "refine"]
