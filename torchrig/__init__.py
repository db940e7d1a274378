"""torchrig: convert skeleton-driven character rigs into LBS + non-rigid helper bones.

``torchrig.convert(path_or_config, **overrides)`` converts from Python (:mod:`torchrig.api`); ``import torchrig``
itself imports nothing (the API is loaded on first use).
"""

__version__ = "0.1.0"
__all__ = ["convert"]


def __getattr__(name: str):
    if name == "convert":
        from torchrig.api import convert  # lazy: `import torchrig` imports nothing (torch comes with the API)

        return convert
    raise AttributeError(f"module 'torchrig' has no attribute {name!r}")
