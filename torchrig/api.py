"""The Python API for pipeline tools: ``torchrig.convert(path_or_config, **overrides)`` -> :class:`ConvertedRun`.

The same conversion as ``torchrig convert`` (:mod:`torchrig.cli`), from Python::

    import torchrig

    run = torchrig.convert("rig.blend", fit={"max_helpers": 4}, **{"sampling.budget": 120})
    run.metrics["sets"]["test"]["rmse_pct"]     # metrics.json
    run.exports["rig.glb"], run.exports["controller.onnx"]
    run.runtime.deform(poses)                  # the exported rig (rig.glb + controller.onnx), (N, V, 3)

``path_or_config`` is an asset (``.glb``, ``.gltf``, ``.npz``, ``.blend``, ``.fbx``: ``source.kind`` from its
suffix, ``run.name`` its stem), a config file (``.yaml`` / ``.yml``) or a :class:`~torchrig.config.TrainConfig`.
Overrides are config keys: ``section={"key": value}`` or ``**{"section.key": value}`` (the ``key=value`` of the
command line); they win over the file. Errors are :class:`~torchrig.errors.TorchrigError` with the command line's
messages.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchrig.config import TrainConfig, load_config
from torchrig.configtools import ConfigError
from torchrig.convert_args import convert_config
from torchrig.pipeline import convert as convert_run
from torchrig.runtime import RuntimeRig

__all__ = ["ConvertedRun", "convert", "override_strings"]

_CONFIG_SUFFIXES = (".yaml", ".yml")


@dataclass
class ConvertedRun:
    """A finished conversion: its directory, ``metrics`` (metrics.json), ``exports`` (file name -> path of
    ``rig.glb``, ``controller.onnx``, ``rig.json``), the ``report`` page, the resolved ``config`` and the exported
    rig as a :class:`~torchrig.runtime.RuntimeRig` (``runtime.deform(rotations (N, J, 4)) -> (N, V, 3)``)."""

    run_dir: Path
    metrics: dict
    exports: dict[str, Path]
    report: Path
    config: TrainConfig = field(repr=False)
    runtime: RuntimeRig = field(repr=False)

    @property
    def test_rmse_pct(self) -> float:
        """Held-out RMSE, % of the rest mesh's bounding-box diagonal."""
        return float(self.metrics["sets"]["test"]["rmse_pct"])


def override_strings(overrides: dict[str, Any]) -> list[str]:
    """``key=value`` strings of keyword overrides: ``{"fit": {"max_helpers": 2}, "run.seed": 3}`` ->
    ``["fit.max_helpers=2", "run.seed=3"]`` (values written as JSON, which YAML reads back as the same value)."""
    out: list[str] = []

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        else:
            if "." not in prefix:
                raise ConfigError(
                    f"torchrig.convert: override {prefix}={value!r} names a whole section; give section={{'key': "
                    f"value}} or '{prefix}.key'=value"
                )
            out.append(f"{prefix}={json.dumps(value)}")

    for key, value in overrides.items():
        walk(key, value)
    return out


def convert(path_or_config: str | Path | TrainConfig, **overrides: Any) -> ConvertedRun:
    """Convert an asset or a config (module docstring) and return the finished run.

    Raises:
        TorchrigError: a bad config or file, a run that cannot start (the command line's messages).
    """
    strings = override_strings(overrides)
    if isinstance(path_or_config, TrainConfig):
        if strings:
            raise ConfigError("torchrig.convert: overrides apply to a path, not to a TrainConfig (set its fields)")
        cfg = path_or_config
    else:
        path = Path(path_or_config)
        if path.suffix.lower() in _CONFIG_SUFFIXES:
            cfg = convert_config(None, str(path), strings)
        else:
            cfg = convert_config(str(path), None, strings)
    run_dir = convert_run(cfg)
    export = run_dir / "export"
    return ConvertedRun(
        run_dir=run_dir,
        metrics=json.loads((run_dir / "metrics.json").read_text()),
        exports={name: export / name for name in ("rig.glb", "controller.onnx", "rig.json")},
        report=run_dir / "report" / "index.html",
        config=load_config(run_dir / "config.yaml"),
        runtime=RuntimeRig(export),
    )
