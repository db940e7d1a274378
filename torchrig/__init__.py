"""torchrig: convert skeleton-driven character rigs into LBS + non-rigid helper bones."""

__version__ = "0.1.0"
