"""The run directory: where a run writes, how it is created, locked, resumed, finished and replaced.

A run writes into ``<run dir>.partial`` and renames it to ``<run dir>`` only when every stage has succeeded
(docs/design.md section 4). This module owns every file-system decision around that:

- :func:`resolve_run_dir`: ``run.dir`` or ``runs/<run.name>``; an empty name, ``.``, ``..`` or a name with a
  path separator is refused (``run.name=''`` would otherwise be ``runs/`` itself).
- :class:`RunDirectory` (``open_run``): creates the ``.partial`` work directory with a marker file
  ``.torchrig-run`` (JSON: torchrig version, creation time, SHA-256 of the result-relevant config and of the
  source file), holds an exclusive ``flock`` on ``.partial/.lock`` for the whole run (a second process on the
  same run directory is refused), and on ``resume=true`` refuses a config that differs from the one the run was
  created with (naming the keys). ``run.overwrite=true`` replaces only a directory that carries the marker;
  nothing else is ever deleted. A failing resume keeps the ``.partial`` directory and its checkpoint.
  A ``.partial`` that is a symbolic link, or holds one, is refused (:mod:`torchrig.safepath`), as is a
  symbolic link in place of the run directory under ``run.overwrite``.
- :class:`Checkpoints`: ``checkpoints/state.pt``, a plain dict saved atomically (fsync'ed, then renamed) and
  loaded with
  ``torch.load(..., weights_only=True)``: a checkpoint never executes code (:func:`load_checkpoint`).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import logging
import os
import re
import shutil
import tempfile
from pathlib import Path

import torch
import yaml

import torchrig
from torchrig.config import dump_config
from torchrig.configtools import parse_yaml
from torchrig.errors import RunError
from torchrig.portable import portable_config
from torchrig.safepath import UnsafePathError, open_nofollow, read_json, read_text, refuse_links

try:  # POSIX; elsewhere runs are not locked
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None

__all__ = [
    "RunError",
    "MARKER",
    "resolve_run_dir",
    "is_run_dir",
    "config_differences",
    "RunDirectory",
    "open_run",
    "Checkpoints",
    "load_checkpoint",
    "check_sets",
]

log = logging.getLogger("torchrig")

MARKER = ".torchrig-run"  # JSON marker written when a run is created; only such a directory is ever deleted
LOCK = ".lock"  # in the .partial directory, flock'ed for the whole run
PARTIAL = ".partial"
# leftovers of a killed export (torchrig.export.bundle.write_export's temporary and trash folders)
EXPORT_LEFTOVERS = (".export.tmp-*", ".export.old-*")
# config keys that only say where/how the run is written; every other key can change the results
BOOKKEEPING_KEYS = frozenset(
    {"run.name", "run.dir", "run.overwrite", "run.progress", "run.checkpoint_every", "run.checkpoint_seconds", "resume"}
)
# where the source files lie (config.yaml names the run's copies in source/); the source itself is compared by
# its SHA-256 in the marker
LOCATION_KEYS = frozenset({"source.path", "source.sha256", "evaluate.poses"})


def resolve_run_dir(cfg) -> Path:
    """``run.dir`` if set, else ``runs/<run.name>`` (relative to the working directory).

    Raises:
        RunError: ``run.name`` empty, ``.``, ``..``, with a path separator, or ending in ``.partial``;
            ``run.dir`` naming no folder (``/``, ``.``, ``..``) or ending in ``.partial``.
    """
    if cfg.run.dir:
        path = Path(cfg.run.dir)
        if path.name in ("", ".", ".."):
            raise RunError(f"run.dir must name a run folder (e.g. runs/my_run), got {cfg.run.dir!r}")
        key, name = "run.dir", path.name
    else:
        name = cfg.run.name
        seps = {"/", "\\", os.sep, os.altsep} - {None}
        if name in ("", ".", "..") or any(s in name for s in seps) or "\0" in name:
            raise RunError(
                f"run.name must be a plain folder name (not empty, '.', '..' or with a path separator), got {name!r}; "
                "use run.dir=PATH for another location"
            )
        key, path = "run.name", Path("runs") / name
    if name.endswith(PARTIAL):
        raise RunError(f"{key} must not end in {PARTIAL!r} (that is a run's work folder), got {name!r}")
    return path


def is_run_dir(path: str | Path) -> bool:
    """True when ``path`` is a directory torchrig created (it holds a readable ``.torchrig-run`` marker)."""
    try:
        data = read_json(Path(path) / MARKER)
    except (OSError, UnsafePathError):
        return False
    return isinstance(data, dict) and "torchrig" in data


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _result_config(cfg) -> dict:
    """The resolved config as flat ``{"section.key": value}``, bookkeeping keys left out."""
    flat = _flat(yaml.safe_load(dump_config(cfg)))
    return {k: v for k, v in flat.items() if k not in BOOKKEEPING_KEYS | LOCATION_KEYS}


def config_differences(stored: dict, cfg) -> list[str]:
    """Keys (``section.key``) whose value in ``cfg`` differs from the stored config mapping (a ``config.yaml``);
    the bookkeeping keys (run name/dir/overwrite/progress/checkpoint_every/checkpoint_seconds, resume) are ignored."""
    old = {k: v for k, v in _flat(stored).items() if k not in BOOKKEEPING_KEYS | LOCATION_KEYS}
    new = _result_config(cfg)
    return sorted(k for k in old.keys() | new.keys() if old.get(k, "<missing>") != new.get(k, "<missing>"))


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _source_sha256(cfg) -> str | None:
    p = cfg.source.path
    if cfg.source.kind == "demo" or not p or not Path(p).is_file():
        return None
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _marker_data(cfg) -> dict:
    config = json.dumps(_result_config(cfg), sort_keys=True)
    return {
        "torchrig": torchrig.__version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "config_sha256": _sha256(config.encode()),
        "source_sha256": _source_sha256(cfg),
    }


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink()


def _os_reason(e: OSError) -> str:
    return e.strerror or type(e).__name__


def _entries(folder: Path) -> set[str]:
    """Names in ``folder``; a RunError when it cannot be listed."""
    try:
        return {p.name for p in folder.iterdir()}
    except OSError as e:
        raise RunError(f"run directory: cannot list {folder}: {_os_reason(e)}") from None


class RunDirectory:
    """One run's directories: ``final`` (the finished run) and ``work`` (``<final>.partial``, locked while open).

    Use :func:`open_run`; then :meth:`finish` (rename ``work`` to ``final``), :meth:`fail` (an error: a fresh
    run's ``work`` is removed, a resumed one is kept) or :meth:`release` (an interruption: ``work`` is kept).
    """

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.final = resolve_run_dir(cfg)
        self.work = self.final.with_name(self.final.name + PARTIAL)
        self.resume = bool(cfg.resume)
        self._lock_fd: int | None = None
        self._created_work = False

    # --- opening ------------------------------------------------------------------------------------
    def open(self) -> RunDirectory:
        """Check, lock and prepare ``work``; raises :class:`RunError` (leaving nothing new behind) if it cannot."""
        self._check_parent()
        self._check_final()
        self._check_work_is_ours()
        try:
            if not self.work.exists():
                self.work.mkdir()
                self._created_work = True
        except FileExistsError:
            pass  # another process made it first: the lock below decides
        except OSError as e:
            raise RunError(f"run directory: cannot create {self.work}: {_os_reason(e)}") from None
        try:
            self._lock()
            self._check_final()  # again, under the lock: another process may have finished meanwhile
            if self.resume:
                self._prepare_resume()
            else:
                self._prepare_fresh()
        except BaseException:
            self._abandon_open()
            raise
        return self

    def _check_parent(self) -> None:
        parent = self.final.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise RunError(f"run directory: cannot create the folder {parent}: {_os_reason(e)}") from None
        if not os.access(parent, os.W_OK | os.X_OK):
            raise RunError(f"run directory: the folder {parent} is not writable")

    def _check_final(self) -> None:
        final = self.final
        if not final.exists() and not final.is_symlink():
            return
        if not final.is_dir():
            raise RunError(f"run directory {final} exists and is not a directory; choose another run.dir")
        if not self.cfg.run.overwrite:
            raise RunError(f"run directory {final} exists; choose another run.name or set run.overwrite=true")
        if final.is_symlink():
            raise RunError(f"run.overwrite=true refused: {final} is a symbolic link; it is not replaced")
        if not is_run_dir(final) and _entries(final):
            raise RunError(
                f"run.overwrite=true refused: {final} is not a torchrig run directory (no {MARKER} marker), so it "
                "is not deleted; choose another run.dir, or move that folder away yourself"
            )

    def _check_work_is_ours(self) -> None:
        work = self.work
        if not work.exists() and not work.is_symlink():
            if self.resume:
                raise RunError(f"resume=true but there is nothing to resume in {work}")
            return
        if work.is_symlink():
            raise RunError(f"{work} is a symbolic link, not a run's work folder; it is left untouched: remove it")
        if not work.is_dir():
            raise RunError(f"{work} exists and is not a directory; move it away (it is not a torchrig run)")
        refuse_links(work, "run's work folder", RunError)
        if not is_run_dir(work) and not _entries(work) <= {LOCK}:
            raise RunError(
                f"{work} exists and is not a torchrig run directory (no {MARKER} marker); it is left untouched: "
                "move it away or choose another run.name / run.dir"
            )

    def _lock(self) -> None:
        if fcntl is None:  # pragma: no cover
            return
        path = self.work / LOCK
        try:
            fd = open_nofollow(path, os.O_RDWR | os.O_CREAT, 0o644)
        except UnsafePathError as e:
            raise RunError(str(e)) from None
        except OSError as e:
            raise RunError(f"run directory: cannot create the lock file {path}: {_os_reason(e)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise RunError(
                f"run directory {self.final} is in use by another torchrig process (pid {other} holds {path}); "
                "wait for it to finish, or choose another run.name / run.dir"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._lock_fd = fd

    def _prepare_fresh(self) -> None:
        stale = [p for p in self.work.iterdir() if p.name != LOCK]  # an interrupted run's (it carries the marker)
        if stale:
            log.warning("discarding the interrupted run in %s (resume=true would have continued it)", self.work)
        for p in stale:
            _remove(p)
        (self.work / MARKER).write_text(json.dumps(_marker_data(self.cfg), indent=2) + "\n")
        # file names and SHA-256 only, the source copied into source/ (torchrig.portable)
        (self.work / "config.yaml").write_text(portable_config(self.cfg, self.work))

    def _prepare_resume(self) -> None:
        work = self.work
        if not is_run_dir(work):  # only a lock file: killed before the run was set up
            raise RunError(f"resume=true but there is nothing to resume in {work} (no {MARKER}); rerun without it")
        stored_path = work / "config.yaml"
        stored = parse_yaml(read_text(stored_path, RunError), stored_path, RunError)
        if not isinstance(stored, dict):
            raise RunError(f"resume=true: {stored_path} is not a config mapping")
        diff = config_differences(stored, self.cfg)
        if diff:
            raise RunError(
                f"resume=true refused: the config differs from the one {work} was created with in "
                f"{', '.join(diff)} (see {stored_path}); resume with the same config, or start a new run "
                "without resume=true"
            )
        marker = read_json(work / MARKER, RunError)
        src = _source_sha256(self.cfg)
        if marker.get("source_sha256") != src:
            raise RunError(
                f"resume=true refused: the source file {self.cfg.source.path} changed since {work} was created "
                f"(SHA-256 {marker.get('source_sha256')} -> {src}); start a new run without resume=true"
            )
        if not (work / "checkpoints" / "state.pt").is_file():
            log.info("resume: %s has no checkpoint yet (killed during sampling); starting from the beginning", work)
        self._drop_leftovers()

    def _drop_leftovers(self) -> None:
        """Remove what a killed process leaves half-written: export temporaries and checkpoint temporaries."""
        for pattern in EXPORT_LEFTOVERS:
            for p in self.work.glob(pattern):
                log.info("removing %s (left by an interrupted export)", p)
                _remove(p)
        for p in (self.work / "checkpoints").glob("*.tmp"):
            p.unlink()

    # --- closing ------------------------------------------------------------------------------------
    def finish(self) -> Path:
        """Rename ``work`` to ``final`` (replacing a previous run under ``run.overwrite``); returns ``final``."""
        self._drop_leftovers()
        final = self.final
        try:
            self._check_final()
            if final.exists() or final.is_symlink():  # run.overwrite: swap in the new directory, drop the old
                trash = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
                final.rename(trash / final.name)
                self.work.rename(final)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                self.work.rename(final)
            (final / LOCK).unlink(missing_ok=True)
        finally:
            self._unlock()
        return final

    def fail(self) -> None:
        """After an error: a fresh run's ``work`` is removed; a resumed run's is kept for another resume."""
        if self.resume:
            log.error("the run failed; its state is kept in %s (fix the cause, then resume=true)", self.work)
            self._unlock()
        else:
            shutil.rmtree(self.work, ignore_errors=True)
            self._unlock()

    def release(self) -> None:
        """After an interruption: keep ``work`` (for ``resume=true``) and drop the lock."""
        self._unlock()

    def _abandon_open(self) -> None:
        if self._created_work:
            shutil.rmtree(self.work, ignore_errors=True)
        self._unlock()

    def _unlock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor drops the flock
            self._lock_fd = None


def open_run(cfg) -> RunDirectory:
    """:class:`RunDirectory` of ``cfg``, checked, locked and prepared (see the module docstring)."""
    return RunDirectory(cfg).open()


def _load_failure(e: Exception) -> str:
    """Why ``torch.load(weights_only=True)`` refused a file, without torch's advice (to load it unrestricted, or
    to allowlist what it asks for): both would run the file's code."""
    text = str(e)
    found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
    if found:
        return f"it asks for the Python object {found.group(1)}, which is not plain data"
    if "weights_only" in text or "pickle" in text.lower():
        return "it holds more than tensors, numbers, strings, lists and dicts"
    first = text.strip().splitlines()[0] if text.strip() else ""
    return f"{type(e).__name__}: {first}" if first else type(e).__name__


def load_checkpoint(path: str | Path) -> dict:
    """``torch.load(path, weights_only=True)``: tensors, numbers, strings, lists and dicts only, never code.

    The file is opened without following a symbolic link.

    Raises:
        RunError: the file is not a plain-data checkpoint (a crafted pickle, a truncated or corrupt file, a link).
    """
    path = Path(path)
    try:
        fd = open_nofollow(path)
    except (OSError, UnsafePathError) as e:
        raise RunError(f"{path}: cannot be read: {getattr(e, 'strerror', None) or e}") from None
    try:
        with os.fdopen(fd, "rb") as f:
            state = torch.load(f, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure to unpickle plain data means: not a checkpoint of ours
        raise RunError(
            f"{path}: refused to load: not a plain-data torchrig checkpoint ({_load_failure(e)}); checkpoints are "
            "loaded with weights_only=True (plain data only) and never execute code"
        ) from None
    if not isinstance(state, dict):
        raise RunError(f"{path}: not a torchrig checkpoint (expected a dict, got {type(state).__name__})")
    return state


def check_sets(state: dict, path: str | Path, num_joints: int, num_vertices: int) -> dict:
    """The checkpoint's ``sets`` (:meth:`torchrig.stages.PoseSets.to_state`) checked: every entry present, the
    poses ``(Q, J, 4)`` and vertices ``(Q, V, 3)`` finite float tensors of this source; RunError naming the key."""
    sets = state.get("sets")
    if not isinstance(sets, dict):
        raise RunError(f"{path}: no 'sets' (pose sets) in this checkpoint")
    shapes = {"train_poses": (num_joints, 4), "train_vertices": (num_vertices, 3),
              "test_poses": (num_joints, 4), "test_vertices": (num_vertices, 3)}  # fmt: skip
    count = {}
    for key, tail in shapes.items():
        t = sets.get(key)
        if not isinstance(t, torch.Tensor) or not t.is_floating_point() or t.dim() != 3 or tuple(t.shape[1:]) != tail:
            got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            raise RunError(f"{path}: sets.{key}: expected a float tensor (Q, {tail[0]}, {tail[1]}), got {got}")
        if not bool(torch.isfinite(t).all()):
            raise RunError(f"{path}: sets.{key}: non-finite values")
        count.setdefault(key.split("_")[0], set()).add(t.shape[0])
    if any(len(n) != 1 for n in count.values()):
        raise RunError(f"{path}: sets: poses and vertices differ in their number of poses")
    dep = sets.get("dependency")
    if dep is not None and (not isinstance(dep, torch.Tensor) or tuple(dep.shape) != (num_vertices, num_joints)):
        raise RunError(f"{path}: sets.dependency: expected None or a ({num_vertices}, {num_joints}) tensor")
    if not isinstance(sets.get("kind"), str):
        raise RunError(f"{path}: sets.kind: expected a string")
    return sets


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Checkpoints:
    """``checkpoints/state.pt``: a plain dict, one key per finished stage, written to ``state.tmp``, fsync'ed and
    renamed over ``state.pt`` (then the folder fsync'ed), so a crash leaves the old or the new file, whole."""

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / "state.pt"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.state: dict = load_checkpoint(self.path) if self.path.exists() else {}

    def save(self, **items) -> None:
        self.state.update(items)
        tmp = self.path.with_suffix(".tmp")
        fd = open_nofollow(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        with os.fdopen(fd, "wb") as f:
            torch.save(self.state, f)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(self.path)
        _fsync_dir(self.path.parent)
