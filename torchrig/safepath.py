"""Paths inside a folder someone else may have made: a run directory, its ``.partial``, an asset's folder.

Such a folder is untrusted (docs/security.md): a symbolic link in it could send a read, a write or a delete
anywhere on the machine. The rules, in one place:

- a run directory (and its ``.partial``) holds no symbolic link at all: :func:`refuse_links` walks it
  (links are never followed) before a run is resumed, re-evaluated or served, and refuses naming the first;
- a file an asset names (a glTF buffer or image URI) is resolved, links followed, and must stay inside the
  asset's folder (:func:`inside`): a link inside the folder is fine, one that leads out of it is refused;
- a single file torchrig opens in a run directory is opened with ``O_NOFOLLOW`` (:func:`open_nofollow`) and
  read with a size cap (:func:`read_text`, :func:`read_json`).

Every refusal is a :class:`UnsafePathError` (or the caller's error class) naming the link.
"""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Any

from torchrig.errors import TorchrigError

__all__ = [
    "UnsafePathError",
    "MAX_RUN_FILE",
    "find_link",
    "refuse_links",
    "inside",
    "open_nofollow",
    "read_text",
    "read_json",
    "printable",
    "printable_lines",
]

#: largest JSON / YAML / text file of a run directory read whole (metrics.json, config.yaml, ...)
MAX_RUN_FILE = 64 << 20


class UnsafePathError(TorchrigError, ValueError):
    """A path that would leave its folder (a symbolic link, ``..``) or is not a regular file."""


def find_link(root: str | Path) -> Path | None:
    """The first symbolic link at or below ``root`` (``root`` itself excluded: the caller named it), or None."""
    root = Path(root)
    for folder, dirs, files in os.walk(root, followlinks=False):
        for name in sorted(dirs + files):
            p = Path(folder) / name
            if p.is_symlink():
                return p
    return None


def refuse_links(root: str | Path, what: str = "run directory", error: type[TorchrigError] = UnsafePathError) -> None:
    """Raise ``error`` naming the first symbolic link inside ``root`` (a run directory holds none)."""
    link = find_link(root)
    if link is not None:
        raise error(
            f"{link}: refused: a symbolic link inside the {what} {root} (a {what} holds none; torchrig never "
            "follows one out of it); remove the link"
        )


def inside(folder: str | Path, rel: str, what: str, error: type[TorchrigError] = UnsafePathError) -> Path:
    """``folder / rel`` resolved (links followed), refused unless it stays inside ``folder`` (resolved too)."""
    base = Path(folder).resolve()
    path = (base / rel).resolve()
    if not path.is_relative_to(base):
        raise error(f"{what} {rel!r} refused: it resolves (through a link or '..') outside the folder {base}")
    return path


def open_nofollow(path: str | Path, flags: int = os.O_RDONLY, mode: int = 0o644) -> int:
    """``os.open`` that refuses a symbolic link as the last component (``O_NOFOLLOW``); returns the descriptor."""
    try:
        return os.open(path, flags | getattr(os, "O_NOFOLLOW", 0), mode)
    except OSError:
        if Path(path).is_symlink():
            raise UnsafePathError(f"{path}: refused: it is a symbolic link") from None
        raise


def read_text(
    path: str | Path, error: type[TorchrigError] = UnsafePathError, limit: int = MAX_RUN_FILE, follow: bool = False
) -> str:
    """A regular file's UTF-8 text, at most ``limit`` bytes, not through a link (unless ``follow``: a file the
    user named); ``error`` when it cannot be read."""
    path = Path(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)  # a FIFO must not block
    try:
        fd = os.open(path, flags) if follow else open_nofollow(path, flags)
    except UnsafePathError as e:
        raise error(str(e)) from None
    except OSError as e:
        raise error(f"{path}: cannot be read: {e.strerror or type(e).__name__}") from None
    if not stat.S_ISREG(os.fstat(fd).st_mode):  # before fdopen: a folder cannot be opened as a file object
        os.close(fd)
        raise error(f"{path}: refused: not a regular file")
    with os.fdopen(fd, "rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise error(f"{path}: larger than {limit >> 20} MiB, refused")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text (byte {e.start})") from None


def read_json(path: str | Path, error: type[TorchrigError] = UnsafePathError, expect: type = dict) -> Any:
    """:func:`read_text` parsed as JSON and checked to be an ``expect`` (a dict by default); ``error`` otherwise."""
    text = read_text(path, error)
    try:
        value = json.loads(text)
    except RecursionError:
        raise error(f"{path}: invalid JSON: nested too deeply") from None
    except ValueError as e:
        raise error(f"{path}: invalid JSON: {e}") from None
    if not isinstance(value, expect):
        raise error(f"{path}: expected a JSON {'object' if expect is dict else expect.__name__}, "
                    f"got {type(value).__name__}")  # fmt: skip
    return value


def printable(text: object, limit: int | None = 200) -> str:
    """``text`` for a terminal or a log: control characters escaped (``\\x1b`` ...), cut at ``limit`` characters."""
    s = str(text)
    out = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in s)
    return out if limit is None or len(out) <= limit else out[: limit - 3] + "..."


def printable_lines(text: str) -> str:
    """Each ``\\n``-separated line of ``text`` through :func:`printable` (a table of names from a file)."""
    return "\n".join(printable(line, None) for line in text.split("\n"))
