"""The SSDS trainer: sparse skin weights + per-pose helper-bone transforms (Mukai 2018)."""

from torchrig.fit.ssds import FitDivergedError, SSDSFitter
from torchrig.fit.ssds_config import SSDSConfig
from torchrig.fit.umeyama import similarity_transform

__all__ = ["SSDSConfig", "SSDSFitter", "FitDivergedError", "similarity_transform"]
