"""What a user looks at after a conversion: ``<run dir>/report/`` (plots, HTML page, viewer).

:mod:`~torchrig.report.plots` (error over time, range of motion), :mod:`~torchrig.report.html` (the
self-contained page), :mod:`~torchrig.report.viewer` (the three.js viewer and its baked data),
:mod:`~torchrig.report.posesets` (``evaluate.poses`` sets), :mod:`~torchrig.report.build` (all of it for a run;
:func:`torchrig.pipeline.report_from_run` rebuilds it from a finished run's files).
"""

from torchrig.report.build import write_report

__all__ = ["write_report"]
