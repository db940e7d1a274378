"""The conversion benchmark: accuracy, fit cost and runtime cost of torchrig against its peers.

One module per concern:

- :mod:`torchrig.bench.cases`: the benchmark cases (five demo rigs, the shared assets and the built-in
  characters as DQS and Delta Mush sources) and their pose sets (two-step and random training poses, held-out
  poses, clips).
- :mod:`torchrig.bench.methods`: the methods compared (LBS only, rigid helpers, non-rigid helpers before and
  after refine through the conversion's chain, Dem Bones + LASSO), each evaluated through its controller.
- :mod:`torchrig.bench.worker`: one job in a fresh process (peak memory = its max RSS): a case's pose sets, one
  method, or the whole ``torchrig convert`` command.
- :mod:`torchrig.bench.runner`: the job list, the scheduler (one job at a time per case, a few cases at a
  time), the collected results.
- :mod:`torchrig.bench.report`: the report (the main tables, the splice into a document), with
  :mod:`torchrig.bench.versus` (the side-by-side comparison's tables) and :mod:`torchrig.bench.common`;
  :mod:`torchrig.bench.plots`: the error-vs-helpers plots; :mod:`torchrig.bench.machine`: the machine, the commit,
  the load.
- :mod:`torchrig.bench.timing`: runtime cost per frame (source rig vs converted rig, torch and onnxruntime
  paths), medians of repeats.
- Single measurements, each a ``python -m`` command or a script: :mod:`~torchrig.bench.scaling` (fit time
  against V, Q, J, H; ``scripts/bench_scaling.py``), :mod:`~torchrig.bench.controller_timing`,
  :mod:`~torchrig.bench.controller_features`, :mod:`~torchrig.bench.lbs_timing`.

``scripts/bench.py`` is the command-line entry point.
"""

from torchrig.bench.cases import CASES, Case, get_case
from torchrig.bench.methods import METHODS

__all__ = ["CASES", "Case", "get_case", "METHODS"]
