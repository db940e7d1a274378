"""Extra evaluation sets from a file (``evaluate.poses: FILE.npz``): e.g. the clips of a baked source.

A baked source (``source.kind=npz``) cannot deform new poses, so its animation clips cannot be evaluated
the way a glTF's are; bake them in the other tool as well and hand them over in one ``.npz``:

| key | shape | |
|---|---|---|
| ``poses_<name>`` | ``(Q, J, 4)`` float | local joint rotations, xyzw, the source's joint order |
| ``vertices_<name>`` | ``(Q, V, 3)`` float | the source rig's vertices for those poses |

one pair per named set (``<name>``: letters, digits, ``_``, ``-``, ``.``); a file with just ``poses`` and
``vertices`` is one set named after the file's stem. Each set is evaluated as ``poses:<name>`` in
``metrics.json`` (and, for a clip-like set, plotted over its frames like a clip).
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

import numpy as np
import torch

from torchrig.errors import InputError
from torchrig.io.npz import NpzError

__all__ = ["load_pose_sets", "save_pose_sets"]

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


def save_pose_sets(path: str | Path, sets: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """Write ``{name: (poses (Q, J, 4), vertices (Q, V, 3))}`` in the format above."""
    arrays = {}
    for name, (p, v) in sets.items():
        if not _NAME.match(name):
            raise InputError(f"save_pose_sets: set name {name!r} must match {_NAME.pattern}")
        arrays[f"poses_{name}"] = np.asarray(p, dtype=np.float32)
        arrays[f"vertices_{name}"] = np.asarray(v, dtype=np.float32)
    np.savez_compressed(path, **arrays)


def load_pose_sets(path: str | Path | None, source) -> dict[str, tuple]:
    """``{"poses:<name>": (poses (Q, J, 4), vertices (Q, V, 3))}`` from ``path`` (None: ``{}``), checked against
    ``source`` (its ``J`` joints and ``V`` vertices) and in its dtype and device (its ``bind_vertices``').

    Raises:
        NpzError: missing file, unpaired keys, wrong shapes or non-finite values (naming file, key, shapes).
    """
    if not path:
        return {}
    num_joints, num_vertices, like = source.num_joints, source.num_vertices, source.bind_vertices
    path = Path(path)
    if not path.is_file():
        raise NpzError(f"evaluate.poses: file not found: {path}")
    try:
        data = np.load(path, allow_pickle=False)
        arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise NpzError(f"{path}: not a readable .npz file ({e})") from None
    if set(arrays) == {"poses", "vertices"}:
        arrays = {f"poses_{path.stem}": arrays["poses"], f"vertices_{path.stem}": arrays["vertices"]}
    names = sorted(k[len("poses_") :] for k in arrays if k.startswith("poses_") and f"vertices_{k[6:]}" in arrays)
    extra = sorted(set(arrays) - {f"{p}_{n}" for n in names for p in ("poses", "vertices")})
    if not names or extra:
        raise NpzError(
            f"{path}: expected keys poses_<name> and vertices_<name> (or just poses and vertices); "
            f"got {sorted(arrays)}" + (f", unpaired or unknown: {extra}" if extra else "")
        )
    out = {}
    for n in names:
        p, v = arrays[f"poses_{n}"], arrays[f"vertices_{n}"]
        if p.ndim != 3 or p.shape[1:] != (num_joints, 4):
            raise NpzError(f"{path}: 'poses_{n}' must have shape (Q, {num_joints}, 4), got {p.shape}")
        if v.shape != (p.shape[0], num_vertices, 3):
            raise NpzError(f"{path}: 'vertices_{n}' must have shape ({p.shape[0]}, {num_vertices}, 3), got {v.shape}")
        if not (np.isfinite(p).all() and np.isfinite(v).all()):
            raise NpzError(f"{path}: set {n!r} holds non-finite values")
        q = torch.from_numpy(p.astype(np.float64))
        norm = torch.linalg.norm(q, dim=-1, keepdim=True)
        if bool((norm < 1e-6).any()):
            raise NpzError(f"{path}: 'poses_{n}' holds a zero quaternion")
        out[f"poses:{n}"] = ((q / norm).to(like), torch.from_numpy(v.astype(np.float64)).to(like))
    return out
