"""The package's error base class.

Every error torchrig raises on purpose (bad config, bad input file, a run that cannot start or go on, a
diverging fit, a broken exported rig) derives from :class:`TorchrigError`. Command-line entry points catch
this class only, so a real bug still shows its traceback. This module imports nothing heavy.
"""

from __future__ import annotations

__all__ = ["TorchrigError", "RunError", "InputError"]


class TorchrigError(Exception):
    """Base of every error torchrig raises on purpose; the message names the file or key, expected and actual."""


class RunError(TorchrigError, RuntimeError):
    """The run cannot start or cannot go on; the message says why and what to do (``torchrig.pipeline.RunError``)."""


class InputError(TorchrigError, ValueError):
    """A function of the package got an argument of the wrong shape, type or range; the message
    names the function, the argument, the expected and the actual value."""
