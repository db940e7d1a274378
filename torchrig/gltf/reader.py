"""Open a ``.glb`` / ``.gltf``, resolve its buffers safely and decode checked accessors (torch-free).

Every accessor is checked (type, componentType, count, byte ranges) *before* it is decoded, so
malformed input raises the reader's error class (:class:`GltfError` by default; the runtime passes
:class:`~torchrig.rig_glb.RigFileError`) naming the file and the problem, never a raw numpy error.
Decoded values are float64 (or int64 for integer components) numpy arrays ``(count, components)``.

Buffers (docs/security.md): a GLB's BIN chunk, a base64 data URI, or a file given by a *relative*
URI that resolves (symlinks followed) inside the asset's folder. Absolute paths, ``..`` segments,
URIs with a scheme (``file:``, ``http:``, ...) and symlinks leading out of the folder are refused
before anything is read, and only ``byteLength`` bytes of an external file are read: an error never
reveals anything about a file outside the folder.
"""

from __future__ import annotations

import base64
import binascii
import struct
import urllib.parse
from collections.abc import Collection
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np
import pygltflib

from torchrig.errors import TorchrigError
from torchrig.gltf.components import COMPONENTS, FLOAT, NORMALIZED_DIVISOR, NUM_COMPONENTS, UBYTE, UINT, USHORT
from torchrig.safepath import inside

__all__ = ["GltfError", "GltfFile", "split_glb", "get", "attributes", "is_int", "MAX_ZERO_ACCESSOR", "refuse_outside"]

_DATA_URI_TYPES = ("application/octet-stream", "application/gltf-buffer")
_GLB_MAGIC, _JSON, _BIN = b"glTF", 0x4E4F534A, 0x004E4942
#: largest element count of an accessor without a bufferView (all zeros): bounds memory on hostile input; it is
#: also held to ZERO_ACCESSOR_RATIO values per byte of the file (a real one shadows data the file stores)
MAX_ZERO_ACCESSOR = 1 << 24
ZERO_ACCESSOR_RATIO = 4


class GltfError(TorchrigError, ValueError):
    """A glTF file that torchrig cannot read: the message names the file and what is wrong."""


def is_int(x: object) -> bool:
    """A JSON integer (``true``/``false`` are not counts or indices)."""
    return isinstance(x, int) and not isinstance(x, bool)


def get(obj: Any, key: str, default: Any = None) -> Any:
    """Field ``key`` of a pygltflib object or of a plain dict (pygltflib leaves some as dicts)."""
    if obj is None:
        return default
    value = obj.get(key, default) if isinstance(obj, dict) else getattr(obj, key, default)
    return default if value is None else value


def attributes(obj: Any) -> dict[str, int]:
    """A primitive's / morph target's attribute map ``name -> accessor index`` (set ones only; ``{}`` when
    ``obj`` is not an object, so that the caller reports the attribute it needs as missing)."""
    if obj is None or not (isinstance(obj, dict) or hasattr(obj, "__dict__")):
        return {}
    items = obj.items() if isinstance(obj, dict) else vars(obj).items()
    return {k: v for k, v in items if v is not None and not k.startswith("_")}


def split_glb(data: bytes, error: type[TorchrigError] = GltfError, where: str = "") -> tuple[bytes, bytes | None]:
    """The JSON chunk and the BIN chunk (or None) of a GLB container (spec section 4.4 "GLB File Format").

    The 12-byte header's length must equal the file size (a truncated or padded file is refused);
    every chunk must lie inside it; the first chunk is JSON, a BIN chunk may follow, unknown chunks
    are skipped.
    """
    if len(data) < 12:
        raise error(f"{where}truncated GLB: {len(data)} bytes, the header alone is 12")
    magic, version, length = struct.unpack_from("<4sII", data)
    if magic != _GLB_MAGIC or version != 2:
        raise error(f"{where}not a glTF 2.0 binary: magic {magic!r}, version {version} (expected b'glTF', 2)")
    if length != len(data):
        raise error(f"{where}GLB header says {length} bytes but the file has {len(data)} (truncated or corrupt)")
    chunks: list[tuple[int, bytes]] = []
    offset = 12
    while offset < length:
        if offset + 8 > length:
            raise error(f"{where}truncated GLB chunk header at byte {offset}")
        size, kind = struct.unpack_from("<II", data, offset)
        offset += 8
        if offset + size > length:
            raise error(f"{where}GLB chunk {len(chunks)} of {size} bytes runs past the end of the file ({length})")
        chunks.append((kind, data[offset : offset + size]))
        offset += size
    if not chunks or chunks[0][0] != _JSON:
        raise error(f"{where}the first GLB chunk is not JSON")
    binary = chunks[1][1] if len(chunks) > 1 and chunks[1][0] == _BIN else None
    return chunks[0][1], binary


def refuse_outside(uri: str) -> str | None:
    """Why a buffer URI may not be read (None when it is a plain relative path inside the folder)."""
    if urllib.parse.urlparse(uri).scheme:
        return "has a scheme (only relative paths inside the asset's folder are read)"
    rel = urllib.parse.unquote(uri)
    if "\0" in rel:
        return "contains a NUL byte"
    if rel.startswith(("/", "\\")) or PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).is_absolute():
        return "is an absolute path (only relative paths inside the asset's folder are read)"
    if ".." in PurePosixPath(rel.replace("\\", "/")).parts:
        return "leaves the asset's folder ('..')"
    return None


class GltfFile:
    """An opened glTF document with lazily resolved buffers and checked accessor decoding.

    Args:
        path: the ``.glb`` / ``.gltf`` file.
        error: the exception class raised on bad input (a :class:`TorchrigError` subclass taking a message).
    """

    def __init__(self, path: str | Path, error: type[TorchrigError] = GltfError) -> None:
        self.path = Path(path)
        self._error = error
        if not self.path.is_file():
            raise self.error("no such file")
        data = self.path.read_bytes()
        self.size = len(data)
        self.is_glb = data[:4] == _GLB_MAGIC or self.path.suffix.lower() == ".glb"  # a .glb must be one
        self.binary: bytes | None = None
        if self.is_glb:
            text, self.binary = split_glb(data, error, f"{self.path}: ")
        else:
            text = data
        if not text.lstrip()[:1] == b"{":  # also spares the JSON parser a hostile nesting depth
            kind = "binary glTF (.glb) JSON chunk" if self.is_glb else "glTF JSON"
            raise self.error(f"the {kind} is not a JSON object (a glTF document is one)")
        try:
            self.doc = pygltflib.GLTF2.gltf_from_json(text.decode("utf-8"))
        except Exception as e:  # pygltflib raises JSON, unicode and dataclass errors of every kind
            kind = "binary glTF (.glb) JSON chunk" if self.is_glb else "glTF JSON"
            raise self.error(f"cannot parse as {kind}: {type(e).__name__}: {e}") from None
        if not isinstance(self.doc, pygltflib.GLTF2):
            raise self.error("the JSON is not a glTF object")
        self._buffers: dict[int, bytes] = {}
        self._items: dict[str, list] = {}

    def error(self, message: str) -> TorchrigError:
        return self._error(f"{self.path}: {message}")

    def items(self, key: str) -> list:
        """Top-level array ``key`` (``nodes``, ``accessors``, ...) checked to be a list of objects (once)."""
        if key in self._items:
            return self._items[key]
        value = get(self.doc, key, [])
        if not isinstance(value, list) or not all(x is not None and not isinstance(x, list | str | int | float)
                                                  for x in value):  # fmt: skip
            raise self.error(f"{key!r} must be an array of objects")
        self._items[key] = value
        return value

    # --- buffers ------------------------------------------------------------------------------------
    def buffer(self, index: int) -> bytes:
        """The bytes of buffer ``index`` (GLB BIN chunk, data URI, or external file), length-checked."""
        if index in self._buffers:
            return self._buffers[index]
        buffers = self.items("buffers")
        if not is_int(index) or not 0 <= index < len(buffers):
            raise self.error(f"buffer {index!r} does not exist (the file has {len(buffers)} buffers)")
        buf = buffers[index]
        uri = get(buf, "uri")
        declared = get(buf, "byteLength")
        if not is_int(declared) or declared < 0:
            raise self.error(f"buffer {index}: missing or invalid byteLength {declared!r}")
        if uri is None:
            if index != 0 or self.binary is None:
                raise self.error(f"buffer {index} has no uri and is not the BIN chunk of a .glb: its data is missing")
            data, where = self.binary, "GLB BIN chunk"
        elif not isinstance(uri, str):
            raise self.error(f"buffer {index}: uri must be a string, got {uri!r}")
        elif uri.startswith("data:"):
            data, where = self._data_uri(index, uri), "data URI"
        else:
            data, where = self._external(index, uri, declared), f"file {uri!r}"
        if len(data) < declared:
            raise self.error(
                f"buffer {index} is truncated: its {where} holds {len(data)} bytes, byteLength says {declared}"
            )
        self._buffers[index] = data
        return data

    def _data_uri(self, index: int, uri: str) -> bytes:
        header, sep, payload = uri[5:].partition(",")
        parts = header.split(";")
        mime = parts[0]
        if not sep or "base64" not in parts[1:]:
            raise self.error(f"buffer {index}: data URI is not base64-encoded (header {header!r})")
        declared = get(self.items("buffers")[index], "byteLength")
        if len(payload) > 4 * ((declared + 5) // 3):  # byteLength, up to 3 bytes of padding, base64-encoded
            raise self.error(
                f"buffer {index}: data URI holds {len(payload)} base64 characters, more than byteLength {declared} "
                "needs: refused before decoding"
            )
        if mime not in _DATA_URI_TYPES:
            raise self.error(f"buffer {index}: data URI MIME type {mime!r}, expected one of {_DATA_URI_TYPES}")
        try:
            return base64.b64decode(payload, validate=True)
        except (binascii.Error, ValueError) as e:
            raise self.error(f"buffer {index}: invalid base64 in data URI: {e}") from None

    def _external(self, index: int, uri: str, declared: int) -> bytes:
        """At most ``declared`` bytes of the file named by a relative ``uri`` inside the asset's folder."""
        why = refuse_outside(uri)
        if why:
            raise self.error(f"buffer {index}: URI {uri!r} refused: it {why}")
        file = inside(self.path.parent, urllib.parse.unquote(uri), f"{self.path}: buffer {index}: URI", self._error)
        if not file.is_file():
            raise self.error(f"buffer {index}: external file {uri!r} not found next to the asset")
        with open(file, "rb") as fh:
            return fh.read(declared)

    # --- accessors ----------------------------------------------------------------------------------
    def _view_bytes(self, view_index: int, what: str) -> tuple[bytes, int, int, int | None]:
        """(buffer data, view byteOffset, view byteLength, byteStride) with the view checked."""
        views = self.items("bufferViews")
        if not is_int(view_index) or not 0 <= view_index < len(views):
            raise self.error(f"{what}: bufferView {view_index!r} does not exist ({len(views)} bufferViews)")
        view = views[view_index]
        data = self.buffer(get(view, "buffer"))
        offset, length, stride = get(view, "byteOffset", 0), get(view, "byteLength"), get(view, "byteStride")
        if not is_int(length) or not is_int(offset) or length < 0 or offset < 0:
            raise self.error(f"{what}: bufferView {view_index} has invalid byteOffset/byteLength")
        if stride is not None and (not is_int(stride) or stride < 1):
            raise self.error(f"{what}: bufferView {view_index} has invalid byteStride {stride!r}")
        if offset + length > len(data):
            raise self.error(
                f"{what}: bufferView {view_index} spans bytes [{offset}, {offset + length}) but buffer "
                f"{get(view, 'buffer')} holds {len(data)} bytes (truncated buffer)"
            )
        return data, offset, length, stride

    def _read(
        self, what: str, view_index: int, byte_offset: int, count: int, ctype: int, ncomp: int, strided: bool
    ) -> np.ndarray:
        dtype = np.dtype(COMPONENTS[ctype][0])
        elem = dtype.itemsize * ncomp
        data, voff, vlen, stride = self._view_bytes(view_index, what)
        stride = stride if (strided and stride) else elem
        if stride < elem:
            raise self.error(f"{what}: byteStride {stride} is smaller than the element size {elem}")
        if not is_int(byte_offset) or byte_offset < 0:
            raise self.error(f"{what}: invalid byteOffset {byte_offset!r}")
        need = byte_offset + (count - 1) * stride + elem if count else 0
        if need > vlen:
            raise self.error(
                f"{what}: {count} elements of {elem} bytes (stride {stride}) from byteOffset {byte_offset} "
                f"need {need} bytes but bufferView {view_index} has {vlen}"
            )
        arr = np.ndarray(
            shape=(count, ncomp), dtype=dtype, buffer=data, offset=voff + byte_offset, strides=(stride, dtype.itemsize)
        )
        return np.array(arr)  # copy: detach from the buffer, aligned

    def accessor(
        self,
        index: int | None,
        what: str,
        types: Collection[str],
        ctypes: Collection[int],
        count: int | None = None,
        min_count: int | None = None,
        normalize: bool = False,
    ) -> np.ndarray:
        """Decode accessor ``index`` as ``(count, components)`` after checking it.

        Args:
            index: accessor index.
            what: what the accessor is, for error messages (e.g. ``"primitive 0 POSITION"``).
            types: allowed accessor ``type`` values (``"VEC3"``, ...).
            ctypes: allowed ``componentType`` values.
            count: required element count (exact), if any.
            min_count: required minimum element count, if any.
            normalize: decode integer components as normalized values (spec divisors), float64.

        Returns:
            ``(count, C)`` float64 array (or int64 for integer components without ``normalize``).
        """
        accessors = self.items("accessors")
        if not is_int(index) or not 0 <= index < len(accessors):
            raise self.error(f"{what}: accessor {index!r} does not exist ({len(accessors)} accessors)")
        acc = accessors[index]
        what = f"{what} (accessor {index})"
        atype, ctype, n = get(acc, "type"), get(acc, "componentType"), get(acc, "count")
        if not isinstance(atype, str) or atype not in types:
            raise self.error(f"{what}: type {atype!r}, expected {' or '.join(sorted(types))}")
        if not is_int(ctype) or ctype not in ctypes or ctype not in COMPONENTS:
            names = [COMPONENTS[c][1] for c in sorted(ctypes)]
            got = COMPONENTS[ctype][1] if is_int(ctype) and ctype in COMPONENTS else repr(ctype)
            raise self.error(f"{what}: componentType {got}, expected {' or '.join(names)}")
        if not is_int(n) or n < 1:
            raise self.error(f"{what}: invalid count {n!r}")
        if count is not None and n != count:
            raise self.error(f"{what}: count {n}, expected {count}")
        if min_count is not None and n < min_count:
            raise self.error(f"{what}: count {n}, expected at least {min_count}")
        ncomp = NUM_COMPONENTS[atype]
        if atype.startswith("MAT") and ctype != FLOAT:
            raise self.error(f"{what}: non-float {atype} accessors (column padding) are not supported")
        view = get(acc, "bufferView")
        if view is None:
            cap = min(MAX_ZERO_ACCESSOR, max(1 << 16, ZERO_ACCESSOR_RATIO * self.size // ncomp))
            if n > cap:
                raise self.error(
                    f"{what}: count {n} without a bufferView exceeds {cap} (at most {MAX_ZERO_ACCESSOR}, and "
                    f"{ZERO_ACCESSOR_RATIO} values per byte of the file)"
                )
            values = np.zeros((n, ncomp), dtype=COMPONENTS[ctype][0])
        else:
            values = self._read(what, view, get(acc, "byteOffset", 0), n, ctype, ncomp, strided=True)
        sparse = get(acc, "sparse")
        if sparse is not None:
            self._apply_sparse(what, sparse, values, ctype, ncomp)
        if ctype == FLOAT:
            values = values.astype(np.float64)
            if not np.isfinite(values).all():
                bad = int(np.nonzero(~np.isfinite(values).all(1))[0][0])
                raise self.error(f"{what}: non-finite value (NaN or inf), first at element {bad}")
            return values
        if normalize:
            return np.maximum(values.astype(np.float64) / NORMALIZED_DIVISOR[ctype], -1.0)
        return values.astype(np.int64)

    def _apply_sparse(self, what: str, sparse: Any, values: np.ndarray, ctype: int, ncomp: int) -> None:
        k = get(sparse, "count")
        ind, val = get(sparse, "indices"), get(sparse, "values")
        ictype = get(ind, "componentType")
        if not is_int(k) or k < 1 or ind is None or val is None:
            raise self.error(f"{what}: malformed sparse accessor")
        if ictype not in (UBYTE, USHORT, UINT):
            raise self.error(f"{what}: sparse indices componentType {ictype!r}, expected an unsigned integer")
        idx = self._read(
            f"{what} sparse indices", get(ind, "bufferView"), get(ind, "byteOffset", 0), k, ictype, 1, False
        )
        idx = idx[:, 0].astype(np.int64)
        if idx.min() < 0 or idx.max() >= values.shape[0]:
            raise self.error(f"{what}: sparse index {int(idx.max())} out of range [0, {values.shape[0]})")
        sub = self._read(
            f"{what} sparse values", get(val, "bufferView"), get(val, "byteOffset", 0), k, ctype, ncomp, False
        )
        values[idx] = sub
