"""The ``evaluate`` section of a run's config."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EvaluateConfig"]


@dataclass
class EvaluateConfig:
    """Evaluation: baseline fits the LBS-only rig for comparison (default True); image writes a PNG.

    poses: an ``.npz`` of extra evaluation sets (poses + source vertices, e.g. a baked source's clips; format in
    :mod:`torchrig.report.posesets`), evaluated as ``poses:<name>``; relative to the config file's folder.
    """

    baseline: bool = True
    image: bool = True
    poses: str | None = None

    def validate(self, key: str = "evaluate") -> None:
        pass  # two booleans, typed on loading
