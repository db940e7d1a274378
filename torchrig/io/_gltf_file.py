"""Low-level glTF access: open a ``.glb`` / ``.gltf``, resolve buffers, decode accessors safely.

Every accessor is checked (type, componentType, count, byte ranges) *before* it is decoded,
so malformed input raises :class:`GltfError` naming the file and the problem, never a raw
numpy error. Decoded values are float64 (or int64 for indices) numpy arrays.
"""

from __future__ import annotations

import base64
import binascii
import urllib.parse
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np
import pygltflib

from torchrig.errors import TorchrigError

__all__ = ["GltfError", "GltfFile", "FLOAT", "UBYTE", "USHORT", "UINT", "BYTE", "SHORT"]

BYTE, UBYTE, SHORT, USHORT, UINT, FLOAT = 5120, 5121, 5122, 5123, 5125, 5126
_COMPONENTS = {
    BYTE: ("<i1", "BYTE"),
    UBYTE: ("<u1", "UNSIGNED_BYTE"),
    SHORT: ("<i2", "SHORT"),
    USHORT: ("<u2", "UNSIGNED_SHORT"),
    UINT: ("<u4", "UNSIGNED_INT"),
    FLOAT: ("<f4", "FLOAT"),
}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
#: divisor of a normalized integer component (glTF 2.0 spec, "Animations" / "Accessors")
_NORM = {BYTE: 127.0, UBYTE: 255.0, SHORT: 32767.0, USHORT: 65535.0}
_DATA_URI_TYPES = ("application/octet-stream", "application/gltf-buffer")


class GltfError(TorchrigError, ValueError):
    """A glTF file that torchrig cannot read: the message names the file and what is wrong."""


def get(obj: Any, key: str, default: Any = None) -> Any:
    """Field ``key`` of a pygltflib object or of a plain dict (pygltflib leaves some as dicts)."""
    if obj is None:
        return default
    value = obj.get(key, default) if isinstance(obj, dict) else getattr(obj, key, default)
    return default if value is None else value


def attributes(obj: Any) -> dict[str, int]:
    """A primitive's / morph target's attribute map ``name -> accessor index`` (set ones only)."""
    items = obj.items() if isinstance(obj, dict) else vars(obj).items()
    return {k: v for k, v in items if v is not None and not k.startswith("_")}


class GltfFile:
    """An opened glTF document with lazily resolved buffers and checked accessor decoding."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise GltfError(f"{self.path}: no such file")
        data = self.path.read_bytes()
        self.is_glb = data[:4] == b"glTF"
        try:
            if self.is_glb:
                self.doc = pygltflib.GLTF2.load_from_bytes(data)
            else:
                self.doc = pygltflib.GLTF2.gltf_from_json(data.decode("utf-8"))
        except Exception as e:  # pygltflib raises JSON, struct, IO and dataclass errors
            kind = "binary glTF (.glb)" if self.is_glb else "glTF JSON"
            raise GltfError(f"{self.path}: cannot parse as {kind}: {type(e).__name__}: {e}") from None
        if self.doc is None:
            raise GltfError(f"{self.path}: no JSON chunk in the binary glTF")
        self._buffers: dict[int, bytes] = {}

    def error(self, message: str) -> GltfError:
        return GltfError(f"{self.path}: {message}")

    # --- buffers ------------------------------------------------------------------------------------
    def buffer(self, index: int) -> bytes:
        """The bytes of buffer ``index`` (GLB BIN chunk, data URI, or external file), length-checked."""
        if index in self._buffers:
            return self._buffers[index]
        buffers = self.doc.buffers or []
        if not isinstance(index, int) or not 0 <= index < len(buffers):
            raise self.error(f"buffer {index} does not exist (the file has {len(buffers)} buffers)")
        buf = buffers[index]
        uri = get(buf, "uri")
        declared = get(buf, "byteLength")
        if not isinstance(declared, int) or declared < 0:
            raise self.error(f"buffer {index}: missing or invalid byteLength {declared!r}")
        if uri is None:
            blob = self.doc.binary_blob() if self.is_glb else None
            if index != 0 or blob is None:
                raise self.error(f"buffer {index} has no uri and is not the BIN chunk of a .glb: its data is missing")
            data, where = bytes(blob), "GLB BIN chunk"
        elif uri.startswith("data:"):
            data, where = self._data_uri(index, uri), "data URI"
        else:
            data, where = self._external(index, uri), f"file {uri!r}"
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
        if mime not in _DATA_URI_TYPES:
            raise self.error(f"buffer {index}: data URI MIME type {mime!r}, expected one of {_DATA_URI_TYPES}")
        try:
            return base64.b64decode(payload, validate=True)
        except (binascii.Error, ValueError) as e:
            raise self.error(f"buffer {index}: invalid base64 in data URI: {e}") from None

    def _external(self, index: int, uri: str) -> bytes:
        if urllib.parse.urlparse(uri).scheme not in ("", "file"):
            raise self.error(f"buffer {index}: remote URI {uri!r} is not supported (only files next to the glTF)")
        rel = urllib.parse.unquote(urllib.parse.urlparse(uri).path if uri.startswith("file:") else uri)
        file = (self.path.parent / rel).resolve()
        if not file.is_file():
            raise self.error(f"buffer {index}: external file {uri!r} not found (looked for {file})")
        return file.read_bytes()

    # --- accessors ----------------------------------------------------------------------------------
    def _view_bytes(self, view_index: int, what: str) -> tuple[bytes, int, int, int | None]:
        """(buffer data, view byteOffset, view byteLength, byteStride) with the view checked."""
        views = self.doc.bufferViews or []
        if not isinstance(view_index, int) or not 0 <= view_index < len(views):
            raise self.error(f"{what}: bufferView {view_index} does not exist ({len(views)} bufferViews)")
        view = views[view_index]
        data = self.buffer(get(view, "buffer"))
        offset, length = get(view, "byteOffset", 0), get(view, "byteLength")
        if not isinstance(length, int) or length < 0 or offset < 0:
            raise self.error(f"{what}: bufferView {view_index} has invalid byteOffset/byteLength")
        if offset + length > len(data):
            raise self.error(
                f"{what}: bufferView {view_index} spans bytes [{offset}, {offset + length}) but buffer "
                f"{get(view, 'buffer')} holds {len(data)} bytes (truncated buffer)"
            )
        return data, offset, length, get(view, "byteStride")

    def _read(
        self, what: str, view_index: int, byte_offset: int, count: int, ctype: int, ncomp: int, strided: bool
    ) -> np.ndarray:
        dtype = np.dtype(_COMPONENTS[ctype][0])
        elem = dtype.itemsize * ncomp
        data, voff, vlen, stride = self._view_bytes(view_index, what)
        stride = stride if (strided and stride) else elem
        if stride < elem:
            raise self.error(f"{what}: byteStride {stride} is smaller than the element size {elem}")
        need = byte_offset + (count - 1) * stride + elem if count else 0
        if byte_offset < 0 or need > vlen:
            raise self.error(
                f"{what}: {count} elements of {elem} bytes (stride {stride}) from byteOffset {byte_offset} "
                f"need {need} bytes but bufferView {view_index} has {vlen}"
            )
        arr = np.ndarray(
            shape=(count, ncomp),
            dtype=dtype,
            buffer=data,
            offset=voff + byte_offset,
            strides=(stride, dtype.itemsize),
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
        accessors = self.doc.accessors or []
        if not isinstance(index, int) or not 0 <= index < len(accessors):
            raise self.error(f"{what}: accessor {index} does not exist ({len(accessors)} accessors)")
        acc = accessors[index]
        what = f"{what} (accessor {index})"
        atype, ctype, n = get(acc, "type"), get(acc, "componentType"), get(acc, "count")
        if atype not in types:
            raise self.error(f"{what}: type {atype!r}, expected {' or '.join(sorted(types))}")
        if ctype not in ctypes or ctype not in _COMPONENTS:
            names = [_COMPONENTS[c][1] for c in sorted(ctypes)]
            got = _COMPONENTS.get(ctype, (None, repr(ctype)))[1]
            raise self.error(f"{what}: componentType {got}, expected {' or '.join(names)}")
        if not isinstance(n, int) or n < 1:
            raise self.error(f"{what}: invalid count {n!r}")
        if count is not None and n != count:
            raise self.error(f"{what}: count {n}, expected {count}")
        if min_count is not None and n < min_count:
            raise self.error(f"{what}: count {n}, expected at least {min_count}")
        ncomp = _NCOMP[atype]
        if atype.startswith("MAT") and ctype != FLOAT:
            raise self.error(f"{what}: non-float {atype} accessors (column padding) are not supported")
        view = get(acc, "bufferView")
        if view is None:
            values = np.zeros((n, ncomp), dtype=_COMPONENTS[ctype][0])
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
            return np.maximum(values.astype(np.float64) / _NORM[ctype], -1.0)
        return values.astype(np.int64)

    def _apply_sparse(self, what: str, sparse: Any, values: np.ndarray, ctype: int, ncomp: int) -> None:
        k = get(sparse, "count")
        ind, val = get(sparse, "indices"), get(sparse, "values")
        ictype = get(ind, "componentType")
        if not isinstance(k, int) or k < 1 or ind is None or val is None:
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
