"""The conversion benchmark (issue 5): accuracy, fit cost and runtime cost of torchrig against its peers.

One module per concern:

- :mod:`torchrig.bench.cases`: the benchmark cases (five demo rigs, the shared assets as DQS and Delta
  Mush sources) and their pose sets (two-step and random training poses, held-out poses, clips).
- :mod:`torchrig.bench.methods`: the methods compared (LBS only, rigid helpers, non-rigid helpers
  before and after refine, Dem Bones + LASSO), each evaluated through its controller.
- :mod:`torchrig.bench.timing`: runtime cost per frame (source rig vs converted rig, torch and
  onnxruntime paths), medians of repeats.
- :mod:`torchrig.bench.worker`: one benchmark job in a fresh process (peak memory = its max RSS).
- :mod:`torchrig.bench.runner`: the job list, running jobs one at a time, collecting results.
- :mod:`torchrig.bench.report`: Markdown tables and the error-vs-helpers plot.

``scripts/bench.py`` is the command-line entry point.
"""

from torchrig.bench.cases import CASES, Case, get_case
from torchrig.bench.methods import METHODS

__all__ = ["CASES", "Case", "get_case", "METHODS"]
