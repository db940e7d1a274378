"""The ``export`` section of a run's config."""

from __future__ import annotations

from dataclasses import dataclass

from torchrig.configtools import check_fields, is_number

__all__ = ["ExportConfig"]


@dataclass
class ExportConfig:
    """Export: bake_animations writes the source's clips into rig.glb (default True); fps (default 30, > 0)."""

    bake_animations: bool = True
    fps: float = 30.0

    def validate(self, key: str = "export") -> None:
        check_fields(key, self, [("fps", is_number(self.fps, 0, 10_000, lo_open=True), "a number in (0, 10000]")])
