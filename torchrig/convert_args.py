"""The config of one conversion from the command line's words: ``ASSET``, ``--config FILE`` and ``key=value``.

Used by ``torchrig convert`` (:mod:`torchrig.cli`), ``torchrig batch`` (:mod:`torchrig.batch`) and
``torchrig.convert`` (:mod:`torchrig.api`). Imports neither torch nor numpy (the config is loaded lazily).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from torchrig.configtools import ConfigError, load_yaml

__all__ = ["convert_config"]

_KINDS = {".glb": "gltf", ".gltf": "gltf", ".npz": "npz", ".blend": "blender", ".fbx": "blender"}


def convert_config(asset: str | None, config: str | None, overrides: Sequence[str]):
    """The :class:`~torchrig.config.TrainConfig` of ``torchrig convert``.

    With an ``asset``: ``source.kind`` from its suffix (``.glb``/``.gltf`` -> gltf, ``.npz`` -> npz, ``.blend``/``.fbx``
    -> blender; the override ``source.kind=blender`` imports a ``.glb`` into Blender instead),
    ``source.path`` the asset (relative to the working directory), ``run.name`` its stem (unless the config
    file or an override names the run). Precedence: the config file (if any) < the asset < the overrides.
    """
    from torchrig.config import load_config  # lazy: `torchrig --help` must not import torch (config does)

    pre: list[str] = []
    if asset is not None:
        path = Path(asset)
        kind = _KINDS.get(path.suffix.lower())
        if kind is None:
            raise ConfigError(
                f"ASSET {asset!r}: expected a .glb, .gltf, .npz, .blend or .fbx file, got suffix {path.suffix!r}"
            )
        if not path.is_file():
            raise ConfigError(f"ASSET {asset!r}: file not found")
        # quoted YAML scalars: a path or name is a string whatever it looks like
        pre = [f"source.kind={kind}", f"source.path={json.dumps(str(path.resolve()))}"]
        if not any(o.split("=", 1)[0].strip() == "run.name" for o in overrides):
            pre.append(f"run.name={json.dumps(path.stem)}")
    elif config is None:
        raise ConfigError("torchrig convert: give an ASSET (.glb, .gltf, .npz) or --config FILE")
    if config is not None and asset is not None and "run.name" in _explicit_keys(config):
        pre = [o for o in pre if not o.startswith("run.name=")]  # the config file names its run
    return load_config(config, [*pre, *overrides])


def _explicit_keys(config: str) -> set[str]:
    """Dotted keys a config file sets (``{"run": {"name": x}}`` -> ``{"run", "run.name"}``)."""
    out: set[str] = set()

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            out.add(f"{prefix}{k}")
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")

    walk(load_yaml(config), "")
    return out
