"""Baselines the benchmark compares torchrig against (optional extras, imported lazily).

- :mod:`torchrig.baselines.dembones`: Dem Bones (Le & Deng 2012, 2014) with the skeleton locked and
  rigid helper bones, through the ``py-dem-bones`` package (``pip install .[bench]``).
"""

from torchrig.baselines.dembones import DemBonesResult, fit_dembones, to_converted_rig

__all__ = ["DemBonesResult", "fit_dembones", "to_converted_rig"]
