"""Baked samples in ``.npz`` files: a rig from another tool as stored (pose, vertices) pairs.

Keys (docs/design.md section 3; ``V`` vertices, ``F`` faces, ``J`` joints, ``Q`` poses):

| key | shape | |
|---|---|---|
| ``rest_vertices`` | ``(V, 3)`` float | rest mesh |
| ``faces`` | ``(F, 3)`` int | triangles |
| ``joint_names`` | ``(J,)`` str | unique |
| ``parents`` | ``(J,)`` int | ``-1`` for a root, ``parents[j] < j`` |
| ``rest_translations`` | ``(J, 3)`` float | local rest TRS |
| ``rest_rotations`` | ``(J, 4)`` float | xyzw |
| ``rest_scales`` | ``(J, 3)`` float | optional (ones) |
| ``poses`` | ``(Q, J, 4)`` float | local rotations, xyzw |
| ``vertices`` | ``(Q, V, 3)`` float | same space as ``rest_vertices`` |
| ``weights`` | ``(V, J)`` float | optional skin weights to start from |
| ``root_transform`` | ``(4, 4)`` float | optional: transform above the skeleton roots, in the mesh's space (identity) |

Quaternions more than ``1e-3`` away from unit length are renormalised with a warning; a (near)
zero quaternion, a wrong shape, a non-finite value, a bad hierarchy, no vertex / joint / pose, a
zero rest scale or a singular ``root_transform`` raises :class:`NpzError` naming the file, the key,
and the expected and actual value. Object arrays (pickles) are never loaded.
"""

from __future__ import annotations

import os
import struct
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch

from torchrig.deformers.baked import BakedDeformer, sparse_from_dense
from torchrig.deformers.base import Deformer
from torchrig.errors import InputError, TorchrigError
from torchrig.skeleton import Skeleton
from torchrig.skinned_mesh import SkinnedMesh
from torchrig.skinning import sparse_to_dense

__all__ = ["NpzError", "load_baked", "save_baked", "REQUIRED_KEYS", "OPTIONAL_KEYS"]

REQUIRED_KEYS = (
    "rest_vertices",
    "faces",
    "joint_names",
    "parents",
    "rest_translations",
    "rest_rotations",
    "poses",
    "vertices",
)
OPTIONAL_KEYS = ("rest_scales", "weights", "root_transform")
_QUAT_TOL = 1e-3
#: what a corrupt archive raises from numpy / zipfile / zlib (a bit flip in a header, a truncated member, ...)
_ZIP_ERRORS = (OSError, ValueError, zipfile.BadZipFile, EOFError, NotImplementedError, zlib.error, struct.error)


class NpzError(TorchrigError, ValueError):
    """A baked-samples file that does not follow the format: names the file, key and problem."""


class _Reader:
    def __init__(self, path: Path, arrays: dict[str, np.ndarray]) -> None:
        self.path, self.arrays = path, arrays
        self.dims: dict[str, int] = {}

    def error(self, key: str, message: str) -> NpzError:
        return NpzError(f"{self.path}: {key}: {message}")

    def shaped(self, key: str, dims: tuple[int | str, ...], kinds: str) -> np.ndarray:
        """``arrays[key]`` checked for dtype kind and shape; letter dims are bound on first use."""
        a = self.arrays[key]
        if a.dtype.kind not in kinds:
            raise self.error(key, f"expected a {_kinds(kinds)} array, got dtype {a.dtype}")
        want = tuple(self.dims.get(d, d) if isinstance(d, str) else d for d in dims)
        ok = a.ndim == len(dims) and all(isinstance(w, str) or a.shape[i] == w for i, w in enumerate(want))
        if not ok:
            shown = ", ".join(f"{d}={self.dims[d]}" if isinstance(d, str) and d in self.dims else str(d) for d in dims)
            raise self.error(key, f"expected shape ({shown}), got {a.shape}")
        for d, n in zip(dims, a.shape, strict=True):
            if isinstance(d, str):
                self.dims.setdefault(d, n)
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            first = np.argwhere(~np.isfinite(a))[0]
            raise self.error(key, f"non-finite value at index {tuple(int(i) for i in first)}")
        return a

    def quaternions(self, key: str, q: np.ndarray) -> np.ndarray:
        norm = np.linalg.norm(q.astype(np.float64), axis=-1)
        if (norm < 1e-6).any():
            first = np.argwhere(norm < 1e-6)[0]
            raise self.error(key, f"zero quaternion at index {tuple(int(i) for i in first)} (not a rotation)")
        dev = float(np.abs(norm - 1.0).max())
        if dev > _QUAT_TOL:
            warnings.warn(
                f"{self.path}: {key}: quaternions up to {dev:.3g} away from unit length; renormalised",
                stacklevel=3,
            )
        return q / norm[..., None]

    def parents(self, names: list[str]) -> np.ndarray:
        parents = self.shaped("parents", ("J",), "iu").astype(np.int64)
        J = parents.shape[0]
        for j, p in enumerate(parents.tolist()):
            if not -1 <= p < J:
                raise self.error("parents", f"parents[{j}] = {p} is out of range [-1, {J})")
        for j, p in enumerate(parents.tolist()):
            if p >= j:
                chain = [j]
                while parents[chain[-1]] >= 0 and parents[chain[-1]] not in chain:
                    chain.append(int(parents[chain[-1]]))
                if parents[chain[-1]] >= 0:
                    cyc = [names[i] for i in chain[chain.index(int(parents[chain[-1]])) :]]
                    raise self.error("parents", f"cycle in the joint hierarchy: {' -> '.join(cyc)}")
                raise self.error(
                    "parents",
                    f"not in topological order: parents[{j}] = {p} (joint {names[j]!r}) must be < {j}; "
                    "list every parent before its children",
                )
        return parents


#: the arrays of a file may inflate to at most this many times its size (float data compresses ~1-3x), or to
#: MIN_INFLATED_CAP bytes, whichever is more; checked from the zip directory and each array header before inflating
INFLATE_RATIO = 20
MIN_INFLATED_CAP = 256 << 20


def _kinds(kinds: str) -> str:
    """What an array of these dtype kinds is, for messages."""
    if "U" in kinds or "S" in kinds:
        return "string"
    return "numeric" if "f" in kinds else "integer"


def _header(path: Path, z: zipfile.ZipFile, info: zipfile.ZipInfo, key: str) -> tuple[tuple[int, ...], np.dtype]:
    """The shape and dtype an ``.npy`` member declares (read from its header only)."""
    with z.open(info) as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise NpzError(f"{path}: {key}: unsupported .npy version {version}")
    return shape, dtype


def _open(path: Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` (a zip of ``.npy`` members), their sizes checked before any is inflated."""
    if not path.is_file():
        raise NpzError(f"{path}: no such file")
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            single = f.read(6) == b"\x93NUMPY"
        if single:
            raise NpzError(f"{path}: expected an .npz archive of named arrays, got a single array (.npy)")
        raise NpzError(f"{path}: cannot read as .npz: not a zip archive (an .npz is a zip file of .npy arrays)")
    cap = max(INFLATE_RATIO * path.stat().st_size, MIN_INFLATED_CAP)
    arrays = {}
    try:
        with zipfile.ZipFile(path) as z:
            members = [i for i in z.infolist() if not i.is_dir()]
            total = sum(i.file_size for i in members)
            if total > cap:
                raise NpzError(
                    f"{path}: its arrays would inflate to {total} bytes, more than the limit of {cap} "
                    f"({INFLATE_RATIO} x the file size, at least {MIN_INFLATED_CAP >> 20} MiB): refused"
                )
            for info in members:
                key = info.filename.removesuffix(".npy")
                shape, dtype = _header(path, z, info, key)
                if dtype.hasobject:
                    raise NpzError(f"{path}: {key}: cannot load without pickle (an object array is never "
                                   "unpickled); store strings as np.array(names, dtype=str)")  # fmt: skip
                if int(np.prod(shape, dtype=np.float64)) * dtype.itemsize > info.file_size:
                    raise NpzError(f"{path}: {key}: its header declares shape {shape} of {dtype}, more than the "
                                   f"{info.file_size} bytes the entry holds")  # fmt: skip
                with z.open(info) as f:
                    arrays[key] = np.lib.format.read_array(f, allow_pickle=False)
    except NpzError:
        raise
    except _ZIP_ERRORS as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise NpzError(f"{path}: cannot read as .npz: corrupt archive: {first}") from None
    return arrays


def load_baked(
    path: str | Path,
    dtype: torch.dtype = torch.float32,
    name: str | None = None,
    tolerance: float = 1e-5,
    max_influences: int = 8,
) -> BakedDeformer:
    """Load and validate baked samples as a :class:`~torchrig.deformers.baked.BakedDeformer`.

    Args:
        path: the ``.npz`` file (keys in the module docstring).
        dtype: floating dtype of the deformer.
        name: the deformer's name (default ``"<file stem>_baked"``).
        tolerance: pose-matching tolerance of the deformer.
        max_influences: dense ``weights (V, J)`` become sparse top-k with ``k`` = the largest
            non-zero count of a vertex, capped at this.

    Raises:
        NpzError: missing key, wrong shape or dtype, non-finite value, zero quaternion, bad hierarchy.
    """
    path = Path(path)
    arrays = _open(path)
    missing = [k for k in REQUIRED_KEYS if k not in arrays]
    if missing:
        raise NpzError(f"{path}: missing required keys {missing} (the file has {sorted(arrays)})")
    unknown = sorted(set(arrays) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        warnings.warn(f"{path}: unknown keys {unknown} ignored (known: {REQUIRED_KEYS + OPTIONAL_KEYS})", stacklevel=2)
    r = _Reader(path, arrays)
    rest_vertices = r.shaped("rest_vertices", ("V", 3), "fiu")
    if rest_vertices.shape[0] == 0:
        raise r.error("rest_vertices", "expected at least one vertex, got shape (0, 3)")
    faces = r.shaped("faces", ("F", 3), "iu").astype(np.int64)
    V = rest_vertices.shape[0]
    if faces.size and (faces.min() < 0 or faces.max() >= V):
        raise r.error("faces", f"vertex indices must lie in [0, {V}), got range [{faces.min()}, {faces.max()}]")
    names_arr = r.shaped("joint_names", ("J",), "US")
    if names_arr.shape[0] == 0:
        raise r.error("joint_names", "expected at least one joint, got shape (0,)")
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in names_arr.tolist()]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise r.error("joint_names", f"names must be unique, duplicated: {dup}")
    parents = r.parents(names)
    rest_t = r.shaped("rest_translations", ("J", 3), "fiu")
    rest_q = r.quaternions("rest_rotations", r.shaped("rest_rotations", ("J", 4), "fiu"))
    rest_s = r.shaped("rest_scales", ("J", 3), "fiu") if "rest_scales" in arrays else None
    if rest_s is not None and not (np.abs(rest_s) > 1e-12).all():
        first = tuple(int(i) for i in np.argwhere(~(np.abs(rest_s) > 1e-12))[0])
        raise r.error("rest_scales", f"zero scale at index {first} (a joint's local transform must be invertible)")
    poses = r.shaped("poses", ("Q", "J", 4), "fiu")
    if poses.shape[0] == 0:
        raise r.error("poses", f"expected at least one pose, got shape {poses.shape}")
    poses = r.quaternions("poses", poses)
    vertices = r.shaped("vertices", ("Q", "V", 3), "fiu")
    root = None
    if "root_transform" in arrays:
        root = r.shaped("root_transform", (4, 4), "fiu")
        if np.abs(root[3] - [0, 0, 0, 1]).max() > 1e-6:
            raise r.error("root_transform", f"last row must be (0, 0, 0, 1), got {root[3].tolist()}")
        det = float(np.linalg.det(root[:3, :3].astype(np.float64)))
        if not abs(det) > 1e-12:
            raise r.error("root_transform", f"singular matrix (det {det:.3g}): it must be invertible")
    wi = wv = None
    if "weights" in arrays:
        w = r.shaped("weights", ("V", "J"), "fiu").astype(np.float64)
        if (w < 0).any():
            raise r.error("weights", f"negative weight at index {tuple(int(i) for i in np.argwhere(w < 0)[0])}")
        if (w.sum(1) <= 0).any():
            raise r.error("weights", f"vertex {int(np.argmax(w.sum(1) <= 0))} has all weights zero")
        wi, wv = sparse_from_dense(torch.as_tensor(w, dtype=dtype), max_influences)

    def t(x: np.ndarray | None) -> torch.Tensor | None:
        return None if x is None else torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)

    skeleton = Skeleton(
        names=names,
        parents=torch.as_tensor(parents),
        rest_translations=t(rest_t),
        rest_rotations=t(rest_q),
        rest_scales=t(rest_s),
        root_transform=t(root),
    )
    mesh = SkinnedMesh(
        skeleton=skeleton,
        bind_vertices=t(rest_vertices),
        faces=torch.as_tensor(faces),
        weight_indices=wi,
        weight_values=wv,
    )
    deformer = BakedDeformer(
        mesh, poses=t(poses), vertices=t(vertices), tolerance=tolerance, name=name or f"{path.stem}_baked"
    )
    deformer.source_info = {"path": str(path), "kind": "baked"}
    return deformer


def save_baked(path: str | Path, deformer: Deformer, poses: torch.Tensor, compress: bool = False) -> Path:
    """Bake ``deformer`` at ``poses (Q, J, 4)`` into an ``.npz`` that :func:`load_baked` reads.

    Vertices are the deformer's output (the mesh node's space); the skeleton's root transform is
    expressed in that space (``inv(mesh_transform) @ root_transform``) so the baked rig's
    skinning matrices mean the same. Source weights are stored dense when the deformer has them.
    The file is written to a temporary name in the same folder and renamed into place.

    Returns:
        the written path.
    """
    path = Path(path)
    sk = deformer.skeleton
    dtype = deformer.bind_vertices.dtype
    poses = torch.as_tensor(poses).to(dtype)
    sk.check_pose(poses, "poses")
    if poses.dim() != 3:
        raise InputError(f"poses: expected shape (Q, J, 4), got {tuple(poses.shape)}")
    with torch.no_grad():
        vertices = deformer.deform(poses.to(deformer.bind_vertices.device))
        rest = deformer.rest_vertices()
        root = deformer.mesh_inverse @ sk.root_transform.to(deformer.mesh_inverse)

    def n(x: torch.Tensor) -> np.ndarray:
        return x.detach().cpu().numpy()

    arrays = {
        "rest_vertices": n(rest),
        "faces": n(deformer.faces),
        "joint_names": np.array(sk.names, dtype=str),
        "parents": n(sk.parents),
        "rest_translations": n(sk.rest_translations),
        "rest_rotations": n(sk.rest_rotations),
        "rest_scales": n(sk.rest_scales),
        "poses": n(poses),
        "vertices": n(vertices),
        "root_transform": n(root),
    }
    wi = deformer.weight_indices
    if wi is not None and (wi.numel() == 0 or int(wi.max()) < sk.num_joints):
        arrays["weights"] = n(sparse_to_dense(wi, deformer.weight_values, sk.num_joints))
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            (np.savez_compressed if compress else np.savez)(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
