"""The evaluate stage's parts: vertex-error metrics and their table, the error picture, the ``evaluate`` config.

- :mod:`~torchrig.evaluate.metrics`: :func:`vertex_errors`, :func:`error_metrics`, :func:`format_table`;
- :mod:`~torchrig.evaluate.render`: :func:`render_error_png`;
- :mod:`~torchrig.evaluate.config`: :class:`EvaluateConfig`.

The stage itself (the converted rig evaluated through its exported files on every pose set) is
:func:`torchrig.stages.evaluate`.
"""

from torchrig.evaluate.config import EvaluateConfig
from torchrig.evaluate.metrics import error_metrics, format_table, vertex_errors

__all__ = ["EvaluateConfig", "error_metrics", "format_table", "vertex_errors"]
