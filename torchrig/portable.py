"""Portable run directories: the source is recorded by file name and SHA-256, never by an absolute path.

A run directory moves between machines (and is handed to other people), so none of its files may name
a path of the machine that wrote it. The pipeline therefore

- copies the source file(s) into ``<run dir>/source/`` (a ``.gltf`` with the relative files its
  ``uri`` fields name, kept at the same relative place) and writes ``config.yaml`` with
  ``source.path: source/<file name>`` -- relative to the config file's folder, which
  :func:`torchrig.config.load_config` resolves as for any config -- and ``source.sha256``;
  ``evaluate.poses`` likewise;
- records the source in ``rig.json`` and ``metrics.json`` as ``{"file": <name>, "sha256": ...}``
  (:func:`portable_source_info`), never a path.

Loading a source whose config gives ``source.sha256`` checks the file against it
(:func:`check_sha256`): a rerun or a re-evaluation never silently uses another file.
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import urllib.parse
from pathlib import Path

from torchrig.config import dump_config
from torchrig.errors import TorchrigError
from torchrig.safepath import inside

__all__ = ["SourceMismatchError", "file_sha256", "portable_source_info", "check_sha256", "portable_config"]

SOURCE_DIR = "source"


class SourceMismatchError(TorchrigError, ValueError):
    """A source file is not the one the run recorded (its SHA-256 differs)."""


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def portable_source_info(info: dict) -> dict:
    """``info`` with its ``"path"`` replaced by ``"file"`` (the file name) and ``"sha256"``."""
    out = dict(info)
    path = out.pop("path", None)
    if path:
        out["file"] = Path(path).name
        if Path(path).is_file():
            out["sha256"] = file_sha256(path)
    return out


def check_sha256(path: str | Path, expected: str | None, key: str = "source.path") -> None:
    """Raise :class:`SourceMismatchError` when ``expected`` is set and the file's SHA-256 differs."""
    if expected and Path(path).is_file():
        got = file_sha256(path)
        if got != expected.lower():
            raise SourceMismatchError(f"{key}: {path} has SHA-256 {got}, but the run recorded {expected}")


def _gltf_resources(path: Path) -> list[tuple[str, Path, bool]]:
    """``(relative name, resolved file, is a buffer)`` of each file URI (buffer or image) a ``.gltf`` names.

    Data URIs are skipped. Raises :class:`~torchrig.gltf.reader.GltfError` (one line, naming the file) for a
    file that is not a glTF JSON object, a ``buffers`` / ``images`` that is not an array, and a URI the reader
    refuses (a scheme, an absolute path, ``..``) or that resolves through a link outside the asset's folder:
    nothing outside the folder is copied into the run.
    """
    from torchrig.gltf.reader import GltfError, refuse_outside  # lazy: pygltflib only where a glTF is read

    if path.suffix.lower() != ".gltf":
        return []
    try:
        doc = json.loads(path.read_bytes())
    except RecursionError:
        raise GltfError(f"{path}: cannot parse as glTF JSON: nested too deeply") from None
    except (OSError, ValueError) as e:
        raise GltfError(f"{path}: cannot parse as glTF JSON: {e}") from None
    if not isinstance(doc, dict):
        raise GltfError(f"{path}: the JSON is not a glTF object (got {type(doc).__name__})")
    out = []
    for key in ("buffers", "images"):
        items = doc.get(key, [])
        if not isinstance(items, list):
            raise GltfError(f"{path}: {key!r} must be an array of objects, got {type(items).__name__}")
        for i, x in enumerate(items):
            uri = x.get("uri") if isinstance(x, dict) else None
            if not isinstance(uri, str) or not uri or uri.startswith("data:"):
                continue
            what = f"{path}: {key[:-1]} {i}: URI"
            why = refuse_outside(uri)
            if why:
                raise GltfError(f"{what} {uri!r} refused: it {why}")
            rel = urllib.parse.unquote(uri)  # "my%20buf.bin" is the file "my buf.bin"
            out.append((rel, inside(path.parent, rel, what, GltfError), key == "buffers"))
    return out


def _stage(path: Path, folder: Path) -> Path:
    """Copy ``path`` (and a .gltf's relative resources) into ``folder``; returns the copy."""
    resources = _gltf_resources(path)  # checked before anything is copied
    folder.mkdir(parents=True, exist_ok=True)
    dest = folder / path.name
    if not dest.exists() or file_sha256(dest) != file_sha256(path):
        shutil.copyfile(path, dest)
    for rel, src, _ in resources:
        if src.is_file():  # a missing buffer is the reader's error; a missing image is not needed
            target = inside(folder, rel, f"{path}: resource")
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, target)
    return dest


def portable_config(cfg, run_dir: str | Path) -> str:
    """``config.yaml`` text for ``run_dir``: source files copied into ``run_dir/source/``, paths relative, hashes.

    ``cfg`` (a :class:`~torchrig.config.TrainConfig`) is not modified; ``load_config`` of the written file
    finds the copies (relative paths resolve against the config file's folder).
    """
    run_dir = Path(run_dir)
    out = copy.deepcopy(cfg)
    out.run.dir = None  # where the run was written is a path of this machine; run.name stays
    if cfg.source.path and Path(cfg.source.path).is_file():
        src = Path(cfg.source.path)
        out.source.sha256 = file_sha256(src)
        out.source.path = (_stage(src, run_dir / SOURCE_DIR)).relative_to(run_dir).as_posix()
    if cfg.evaluate.poses and Path(cfg.evaluate.poses).is_file():
        out.evaluate.poses = _stage(Path(cfg.evaluate.poses), run_dir / SOURCE_DIR).relative_to(run_dir).as_posix()
    return dump_config(out)
