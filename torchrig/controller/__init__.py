"""The controller stage: pose features, LASSO solvers, the estimator and its runtime module.

- :mod:`~torchrig.controller.features`: pose features ``(N, P)`` and helper targets ``(N, 9H)``;
- :mod:`~torchrig.controller.lasso` (+ :mod:`~torchrig.controller.lasso_newton`): the exact LASSO path and
  its K-fold cross-validation;
- :mod:`~torchrig.controller.estimator`: :class:`LassoController` (``fit`` / ``predict``);
- :mod:`~torchrig.controller.module`: :class:`ControllerModule`, the runtime form exported to ONNX;
- :mod:`~torchrig.controller.config`: :class:`ControllerConfig`, the ``controller`` section and its defaults.
"""

from torchrig.controller.config import ControllerConfig
from torchrig.controller.estimator import LassoController
from torchrig.controller.module import ControllerModule

__all__ = ["ControllerConfig", "ControllerModule", "LassoController"]
